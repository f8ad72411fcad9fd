"""Atomic checkpoints of the voxel map and the mission state, and resuming from them.

One checkpoint is one file, ``<dir>/<vehicle-id>.ckpt.npz`` (numpy's zip container):

* ``format_version`` (int64): :data:`FORMAT_VERSION`;
* ``state`` (nx, ny, nz) uint8: the voxel states (0 unknown, 1 free, 2 occupied);
* ``bounds_min_m``, ``bounds_max_m`` (3,) float64 and ``voxel_size_m``: the map volume, so a
  checkpoint of another map is recognised and refused;
* ``mission`` (a UTF-8 JSON string): :class:`MissionCheckpoint` (phase, home point, events,
  sequence number, wall time written, counters).

Writing is atomic: the file is written beside its destination under a temporary name,
flushed and fsync'ed, then renamed over the old one (``os.replace``) and the directory is
fsync'ed, so a crash at any moment leaves either the old checkpoint or the new one, never a
torn file. Pure: numpy and the standard library, no clocks (the caller passes the time).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
"""Version of the checkpoint file this module writes and reads."""


@dataclass(frozen=True)
class MissionCheckpoint:
    """The mission state saved beside the map.

    ``phase``: the guidance phase name (``tacflight.guidance.Phase`` value). ``mission``:
    the daemon's mission state name. ``home_enu_m`` (3,): the hover point above the take-off
    spot, local ENU [m]. ``events``: guidance milestone times [s, vehicle clock].
    ``sequence``: the checkpoint counter. ``written_unix_s``: wall time of the write [s].
    ``counters``: health counters at the time.
    """

    phase: str
    mission: str
    home_enu_m: tuple[float, float, float]
    events: dict[str, float] = field(default_factory=dict)
    sequence: int = 0
    written_unix_s: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the voxel ``state`` grid, the map volume and the mission."""

    state: np.ndarray
    bounds_min_m: tuple[float, float, float]
    bounds_max_m: tuple[float, float, float]
    voxel_size_m: float
    mission: MissionCheckpoint


def checkpoint_path(directory: str | Path, vehicle_id: str) -> Path:
    """Where the checkpoint of ``vehicle_id`` lives in ``directory``."""
    return Path(directory) / f"{vehicle_id}.ckpt.npz"


def map_file_path(directory: str | Path, vehicle_id: str) -> Path:
    """Where the daemon saves the map of ``vehicle_id``'s last mission in ``directory``, as an
    OctoMap tree for ``octovis`` (:mod:`tacflight.mapping.octomap_bt`)."""
    return Path(directory) / f"{vehicle_id}.bt"


def encode_checkpoint(state: np.ndarray, bounds_min_m: Any, bounds_max_m: Any,
                      voxel_size_m: float, mission: MissionCheckpoint) -> bytes:
    """The bytes of a checkpoint file (module docstring)."""
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        format_version=np.int64(FORMAT_VERSION),
        state=np.ascontiguousarray(state, dtype=np.uint8),
        bounds_min_m=np.asarray(bounds_min_m, dtype=float),
        bounds_max_m=np.asarray(bounds_max_m, dtype=float),
        voxel_size_m=np.float64(voxel_size_m),
        mission=np.array(json.dumps(asdict(mission))),
    )
    return buf.getvalue()


def write_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, rename, fsync of the
    directory). Creates the directory (mode 0700) if needed. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def save_checkpoint(path: str | Path, state: np.ndarray, bounds_min_m: Any, bounds_max_m: Any,
                    voxel_size_m: float, mission: MissionCheckpoint) -> Path:
    """Encode and write a checkpoint atomically; returns the path."""
    return write_atomic(path, encode_checkpoint(state, bounds_min_m, bounds_max_m,
                                                voxel_size_m, mission))


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint. Raises ``FileNotFoundError`` if there is none and ``ValueError``
    naming what is wrong for a file that is not a valid checkpoint of this version."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            version = int(data["format_version"])
            if version != FORMAT_VERSION:
                raise ValueError(f"{path}: checkpoint format version {version} is not "
                                 f"supported (expected {FORMAT_VERSION})")
            state = np.array(data["state"], dtype=np.uint8)
            lo = tuple(float(v) for v in data["bounds_min_m"])
            hi = tuple(float(v) for v in data["bounds_max_m"])
            voxel = float(data["voxel_size_m"])
            mission_raw = json.loads(str(data["mission"]))
    except FileNotFoundError:
        raise
    except ValueError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise ValueError(f"{path}: not a valid checkpoint: {exc}") from None
    except (OSError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a valid checkpoint: {exc}") from None
    if state.ndim != 3 or len(lo) != 3 or len(hi) != 3:
        raise ValueError(f"{path}: checkpoint arrays have the wrong shapes")
    if state.size and int(state.max()) > 2:
        raise ValueError(f"{path}: checkpoint voxel states must be 0, 1 or 2")
    try:
        home = tuple(float(v) for v in mission_raw["home_enu_m"])
        if len(home) != 3:
            raise ValueError("home_enu_m must have 3 entries")
        mission = MissionCheckpoint(
            phase=str(mission_raw["phase"]), mission=str(mission_raw["mission"]),
            home_enu_m=home,  # type: ignore[arg-type]
            events={str(k): float(v) for k, v in dict(mission_raw.get("events", {})).items()},
            sequence=int(mission_raw.get("sequence", 0)),
            written_unix_s=float(mission_raw.get("written_unix_s", 0.0)),
            counters={str(k): int(v) for k, v in dict(mission_raw.get("counters", {})).items()},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: checkpoint mission record is invalid: {exc}") from None
    return Checkpoint(state=state, bounds_min_m=lo, bounds_max_m=hi,  # type: ignore[arg-type]
                      voxel_size_m=voxel, mission=mission)
