"""Soak: fly whole missions over randomly generated indoor worlds with each preset.

``tacflight bench soak [--worlds N] [--presets A,B] [--seed S] [--size any|small|medium|large]
[--max-sim-time S] [--min-coverage C] [--save-failures DIR] [--set TABLE.FIELD=VALUE ...]
[--jobs N] [--json PATH]`` (or
``python -m sitl.bench.soak ...``) generates ``N`` worlds (:func:`sitl.worldgen.generate_world`
with seeds ``S, S + 1, ...``), flies :func:`sitl.mission.run_mission` on each with every
preset, prints a markdown table of coverage, collisions and how each mission ended, and
returns the figures. A mission passes when it ends ``covered`` with coverage of at least
``--min-coverage`` (0.97, the issue's bar) and no collision; a failing world is written to
``--save-failures`` (default ``soak-failures/``) as a world file that
``tacflight sim --world FILE --preset PRESET`` replays.

Figures: ``missions``, ``passed``, ``failed``, ``min_coverage``, ``mean_coverage``,
``collisions`` (total), ``lowest_clearance_m`` (the least ``min_clearance_m`` of the runs;
``planning.vehicle_radius_m`` is 0.25 m by default), ``sim_time_s`` and ``wall_s`` (totals),
``runs`` (one row per mission, with ``min_clearance_time_s``, ``tracking_error_m`` and the
guidance's ``counters`` of the mission JSON: MPC failures, re-entries, goals, …, for telling
which missions a change touched) and ``failures`` (world seed, preset, reason, file).

Bad input (``--bad-inputs N``, default 2000 of each kind, 0 skips): seeded mutations (flipped
bytes, truncations, extensions, random bytes) of valid depth frames (the daemon's decoder), of
valid MAVLink 2 datagrams (the daemon's parser and the SITL's decoder) and of a valid config
file (the loader), each counted as ``rejected`` (a ``ValueError`` naming the problem, a BAD_DATA
or a dropped packet), ``intact`` (what came out equals what went in: the mutation hit nothing
the reader reads), ``altered`` (accepted but different; for MAVLink a packet whose CRC still
matched) or ``crashed`` (any other exception: a bug). Figures: ``bad_inputs``, per kind.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

DEFAULT_PRESETS = ("tactical-greedy", "reckless-systematic")
"""Both of the paper's presets."""

MIN_COVERAGE = 0.97
"""The coverage every soak mission must reach (issue 8, item 5)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The soak's flags."""
    parser.add_argument("--worlds", type=int, default=20, help="worlds to generate (20)")
    parser.add_argument("--presets", default=",".join(DEFAULT_PRESETS),
                        help=f"comma-separated presets ({','.join(DEFAULT_PRESETS)})")
    parser.add_argument("--seed", type=int, default=0,
                        help="first world seed; world i has seed SEED + i (0)")
    parser.add_argument("--size", default="any", help="world size class: any, small, medium, "
                        "large (any)")
    parser.add_argument("--max-sim-time", type=float, default=1800.0,
                        help="give a mission up after this much sim time [s] (1800)")
    parser.add_argument("--min-coverage", type=float, default=MIN_COVERAGE,
                        help=f"coverage a mission must reach ({MIN_COVERAGE})")
    parser.add_argument("--save-failures", metavar="DIR", default="soak-failures",
                        help="write the worlds of failed missions here (soak-failures)")
    parser.add_argument("--bad-inputs", type=int, default=2000,
                        help="mutated inputs fed to each reader (2000; 0 skips)")
    parser.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                        help="override a parameter of every preset, repeatable (e.g. --set "
                             "exploration.min_unexplored_voxels=20)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="missions flown at once, each in its own process (1); the "
                             "figures are the same, the wall times those of a shared machine")


BAD_INPUT_KINDS = ("depth_frame", "mavlink_daemon", "mavlink_sitl", "config")
"""The readers :func:`bad_input_sweep` feeds."""


def _mutate(data: bytes, rng: Any) -> bytes:
    """One random mutation of ``data``: flip 1-4 bytes, truncate, extend, or replace it."""
    kind = int(rng.integers(4))
    buf = bytearray(data)
    if kind == 0 and buf:
        for i in rng.integers(0, len(buf), size=int(rng.integers(1, 5))):
            buf[int(i)] ^= int(rng.integers(1, 256))
        return bytes(buf)
    if kind == 1 and buf:
        return bytes(buf[: int(rng.integers(0, len(buf)))])
    if kind == 2:
        return bytes(buf) + bytes(rng.integers(0, 256, size=int(rng.integers(1, 64)),
                                               dtype=np.uint8))
    return bytes(rng.integers(0, 256, size=int(rng.integers(0, 2 * len(buf) + 2)),
                              dtype=np.uint8))


def _count(tally: dict[str, int], read: Callable[[], Any],
           equal: Callable[[Any], bool]) -> None:
    """Count one ``read()`` of a mutated input in ``tally``: ``rejected`` (ValueError),
    ``crashed`` (any other exception), else ``intact`` or ``altered`` by ``equal``."""
    tally["tried"] += 1
    try:
        got = read()
    except ValueError:
        tally["rejected"] += 1
        return
    except Exception:  # counted: a crash is the figure
        tally["crashed"] += 1
        return
    tally["intact" if equal(got) else "altered"] += 1


def bad_input_sweep(n_each: int, seed: int = 0) -> dict[str, dict[str, int]]:
    """Feed ``n_each`` mutated inputs to each reader of :data:`BAD_INPUT_KINDS` (module
    docstring); returns {kind: {tried, rejected, intact, altered, crashed}}."""
    import tempfile

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from tacflight import wire
    from tacflight.params import load_config
    from tacflight.service.mavlink.codec import BAD_DATA_ID, PacketParser

    rng = np.random.default_rng(seed)
    out = {k: {"tried": 0, "rejected": 0, "intact": 0, "altered": 0, "crashed": 0}
           for k in BAD_INPUT_KINDS}

    depth = rng.uniform(0.5, 6.0, size=(12, 16)).astype(np.float32)
    frame = wire.DepthFrameMessage(depth, 123_456, 7, wire.CameraIntrinsics(
        16, 12, 8.0, 8.0, 7.5, 5.5, 0.1, 8.0), np.array([0.1, 0.0, 0.0]),
        np.array([1.0, 0.0, 0.0, 0.0]))
    good = wire.encode_depth_frame(frame)
    reference = wire.decode_depth_frame(good)

    def same(a: Any, b: Any) -> bool:
        return bool(np.array_equal(a.depth_m, b.depth_m, equal_nan=True)
                    and a.stamp_us == b.stamp_us and a.sequence == b.sequence
                    and a.intrinsics == b.intrinsics
                    and np.array_equal(a.camera_to_body_translation_m,
                                       b.camera_to_body_translation_m)
                    and np.array_equal(a.camera_to_body_quat_wxyz, b.camera_to_body_quat_wxyz))

    for _ in range(n_each):
        _count(out["depth_frame"], partial(wire.decode_depth_frame, _mutate(good, rng)),
               partial(same, reference))

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    packets = [bytes(m.pack(mav)) for m in (
        mavlink2.MAVLink_heartbeat_message(2, 12, 157, 393216, 4, 3),
        mavlink2.MAVLink_local_position_ned_message(1234, 1.0, -2.0, -1.5, 0.3, 0.1, 0.0),
        mavlink2.MAVLink_attitude_quaternion_message(1234, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                     0.1, [0.0] * 4),
        mavlink2.MAVLink_timesync_message(0, 987654321))]
    originals = {p: mavlink2.MAVLink(None).parse_buffer(bytearray(p))[0] for p in packets}
    for kind in ("mavlink_daemon", "mavlink_sitl"):
        tally = out[kind]
        for _ in range(n_each):
            good_packet = packets[int(rng.integers(len(packets)))]
            data = _mutate(good_packet, rng)
            tally["tried"] += 1
            try:
                if kind == "mavlink_daemon":
                    parser = PacketParser(datagram=True)
                    msgs = parser.feed(data)
                else:  # the SITL decodes with parse_buffer, as MavlinkLink.datagram_received
                    decoder = mavlink2.MAVLink(None)
                    decoder.robust_parsing = True
                    msgs = decoder.parse_buffer(bytearray(data)) or []
            except Exception:  # the SITL counts these as parse errors
                tally["crashed" if kind == "mavlink_daemon" else "rejected"] += 1
                continue
            valid = [m for m in msgs if m.get_msgId() not in (BAD_DATA_ID,
                                                               mavlink2.MAVLINK_MSG_ID_UNKNOWN)]
            if not valid:
                tally["rejected"] += 1
            elif all(m.to_dict() == originals[good_packet].to_dict() for m in valid):
                tally["intact"] += 1
            else:
                tally["altered"] += 1

    preset = Path(__file__).resolve().parents[2] / "config" / "trajectory" / "reckless.toml"
    text = preset.read_bytes()
    with tempfile.TemporaryDirectory() as tmp:
        bad = Path(tmp) / "trajectory" / "bad.toml"
        bad.parent.mkdir()
        (Path(tmp) / "vehicle").mkdir()
        (Path(tmp) / "vehicle" / "default.toml").write_bytes(
            (preset.parents[1] / "vehicle" / "default.toml").read_bytes())
        reference_cfg = load_config(preset)
        for _ in range(max(1, n_each // 10)):  # a load reads files: a tenth as many
            bad.write_bytes(_mutate(text, rng))
            _count(out["config"], partial(load_config, bad), reference_cfg.__eq__)
    return out


def failure_reason(figures: dict[str, Any], min_coverage: float = MIN_COVERAGE) -> str | None:
    """Why a mission's figures fail the soak (ended other than ``covered``, coverage below
    ``min_coverage``, any collision), or None if it passes."""
    reasons = []
    if figures.get("terminated") != "covered":
        reasons.append(f"terminated {figures.get('terminated')}")
    coverage = float(figures.get("coverage", 0.0))
    if coverage < min_coverage:
        reasons.append(f"coverage {coverage:.3f} < {min_coverage}")
    if figures.get("collisions", 0):
        reasons.append(f"{figures['collisions']} collision(s)")
    return "; ".join(reasons) or None


def _soak_row(job: tuple[int, str, str, float, float, tuple[str, ...]]) -> dict[str, Any]:
    """One soak mission, ``(world seed, size, preset, max sim time, min coverage, overrides)``:
    its row (module docstring). A top-level function: ``--jobs`` runs it in worker processes."""
    from sitl.mission import run_mission
    from sitl.worldgen import generate_world
    from tacflight.params import load_config

    world_seed, size, preset, max_sim_time_s, min_coverage, overrides = job
    world = generate_world(world_seed, size=size)
    result = run_mission(world, load_config(preset, overrides), world_name=world.name,
                         preset_name=preset, seed=world_seed, max_sim_time_s=max_sim_time_s)
    f = result.figures
    reason = failure_reason(f, min_coverage)
    return {
        "world": world.name, "world_seed": world_seed, "size": size,
        "extent_m": [round(float(v), 3) for v in world.extent_m],
        "boxes": len(world.boxes), "preset": preset,
        "terminated": f["terminated"], "coverage": f["coverage"],
        "coverage_at_mission_end": f["coverage_at_mission_end"],
        "collisions": f["collisions"], "min_clearance_m": f["min_clearance_m"],
        "min_clearance_time_s": f["min_clearance_time_s"],
        "tracking_error_m": f["tracking_error_m"],
        "mission_time_s": f["mission_time_s"], "sim_time_s": f["sim_time_s"],
        "landed": f["landed"], "wall_s": f["wall_s"],
        "passed": reason is None, "reason": reason,
        "coverage_times_s": f["coverage_times_s"],
        "views_from_s": f["views_from_s"], "coverage_at_views": f["coverage_at_views"],
        "counters": f["counters"], "goal_selection": f["goal_selection"],
    }


def run_soak(n_worlds: int, presets: Sequence[str] = DEFAULT_PRESETS, seed: int = 0, *,
             size: str = "any", max_sim_time_s: float = 1800.0,
             min_coverage: float = MIN_COVERAGE, save_dir: str | Path | None = None,
             on_run: Callable[[dict[str, Any]], None] | None = None,
             jobs: int = 1, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Fly every preset on ``n_worlds`` generated worlds (module docstring); returns the
    figures. ``on_run(row)`` is called after each mission (progress; with ``jobs`` > 1 in the
    order they end). ``save_dir``: where failing worlds are written (None: nowhere).
    ``jobs``: missions flown at once, each in its own process; the runs, the failures and
    their order are the same whatever the count (lockstep, seeded), the wall times those of
    missions sharing the machine. ``overrides``: ``TABLE.FIELD=VALUE`` parameters set over
    every preset (:func:`tacflight.params.parse_override`). Raises ``ValueError`` for
    ``n_worlds < 1``, ``jobs < 1``, no presets, a bad seed or size, or a preset (with the
    overrides) that does not load.
    """
    from sitl.worldgen import generate_world, generated_comment, save_world
    from tacflight.params import load_config

    if isinstance(n_worlds, bool) or not isinstance(n_worlds, int) or n_worlds < 1:
        raise ValueError(f"n_worlds must be an integer >= 1, got {n_worlds!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    if not presets:
        raise ValueError("presets must name at least one preset")
    overrides = tuple(overrides)
    for name in presets:  # a preset that does not load fails here, before any flight
        load_config(name, overrides)
    generate_world(seed, size=size)  # likewise a bad seed or size (the rest are seed + i)
    todo = [(seed + i, size, preset, float(max_sim_time_s), float(min_coverage), overrides)
            for i in range(n_worlds) for preset in presets]
    rows: list[dict[str, Any] | None] = [None] * len(todo)
    saved: dict[int, str | None] = {}  # world seed -> the failing world's file
    wall0 = time.perf_counter()

    def finished(k: int, row: dict[str, Any]) -> None:
        rows[k] = row
        world_seed, reason = row["world_seed"], row["reason"]
        if reason is not None:
            if world_seed not in saved:
                saved[world_seed] = None if save_dir is None else str(save_world(
                    generate_world(world_seed, size=size),
                    Path(save_dir) / f"{row['world']}.toml",
                    comment=generated_comment(world_seed, size)))
            log.warning("soak: %s with %s failed: %s (replay: tacflight sim --world %s "
                        "--preset %s)", row["world"], row["preset"], reason,
                        saved[world_seed] or f"<generate_world({world_seed}, size={size!r})>",
                        row["preset"])
        if on_run is not None:
            on_run(row)

    if jobs == 1 or len(todo) == 1:
        for k, job in enumerate(todo):
            finished(k, _soak_row(job))
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=min(jobs, len(todo))) as pool:
            futures = {pool.submit(_soak_row, job): k for k, job in enumerate(todo)}
            for future in as_completed(futures):
                finished(futures[future], future.result())
    runs = [row for row in rows if row is not None]
    failures = [{"world_seed": r["world_seed"], "world": r["world"], "preset": r["preset"],
                 "reason": r["reason"], "file": saved.get(r["world_seed"])}
                for r in runs if r["reason"] is not None]
    coverages = [r["coverage"] for r in runs]
    return {
        "worlds": n_worlds, "presets": list(presets), "overrides": list(overrides),
        "seed": seed, "size": size,
        "min_coverage_required": min_coverage,
        "missions": len(runs), "passed": sum(r["passed"] for r in runs),
        "failed": len(failures),
        "min_coverage": min(coverages), "mean_coverage": sum(coverages) / len(coverages),
        "collisions": sum(r["collisions"] for r in runs),
        "lowest_clearance_m": min(r["min_clearance_m"] for r in runs),
        "sim_time_s": sum(r["sim_time_s"] for r in runs),
        "wall_s": time.perf_counter() - wall0,
        "failures": failures, "runs": runs,
    }


_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("world", "world", "{}"), ("seed", "world_seed", "{}"), ("size [m]", "extent_m", ""),
    ("boxes", "boxes", "{}"), ("preset", "preset", "{}"), ("ended", "terminated", "{}"),
    ("coverage", "coverage", "{:.3f}"), ("collisions", "collisions", "{}"),
    ("min clearance [m]", "min_clearance_m", "{:.3f}"),
    ("at [s]", "min_clearance_time_s", "{:.1f}"), ("track. err. p99 [m]", "tracking_error_m", ""),
    ("mission [s]", "mission_time_s", "{:.1f}"), ("sim [s]", "sim_time_s", "{:.1f}"),
    ("wall [s]", "wall_s", "{:.1f}"), ("pass", "passed", ""),
)


def soak_markdown(result: dict[str, Any]) -> str:
    """The soak's runs as a markdown table, a summary line and the failures."""
    lines = ["| " + " | ".join(c[0] for c in _COLUMNS) + " |",
             "|" + "---|" * len(_COLUMNS)]
    for row in result["runs"]:
        cells = []
        for _, key, fmt in _COLUMNS:
            value = row[key]
            if key == "extent_m":
                cells.append(" x ".join(f"{v:g}" for v in value))
            elif key == "tracking_error_m":
                p99 = value["p99"]
                cells.append("–" if p99 is None else f"{p99:.3f}")
            elif key == "passed":
                cells.append("yes" if value else f"**no**: {row['reason']}")
            else:
                cells.append(fmt.format(value) if value is not None else "–")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"{result['passed']}/{result['missions']} missions passed (coverage >= "
                 f"{result['min_coverage_required']}, no collision); min coverage "
                 f"{result['min_coverage']:.3f}, mean {result['mean_coverage']:.3f}; "
                 f"{result['collisions']} collision(s); lowest clearance "
                 f"{result['lowest_clearance_m']:.3f} m; {result['sim_time_s']:.0f} s sim in "
                 f"{result['wall_s']:.0f} s wall.")
    if "bad_inputs" in result:
        lines += ["", "| bad input | tried | rejected | intact | altered | crashed |",
                  "|---|---|---|---|---|---|"]
        for kind, c in result["bad_inputs"].items():
            lines.append(f"| {kind} | {c['tried']} | {c['rejected']} | {c['intact']} | "
                         f"{c['altered']} | {c['crashed']} |")
    for f in result["failures"]:
        lines.append(f"- FAIL world seed {f['world_seed']} ({f['world']}), {f['preset']}: "
                     f"{f['reason']}" + (f"; replay: tacflight sim --world {f['file']} "
                                         f"--preset {f['preset']}" if f["file"] else ""))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the soak from parsed flags; prints the markdown table, returns the figures."""
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]

    def progress(row: dict[str, Any]) -> None:
        log.info("soak: %s %s: %s, coverage %.3f, %d collision(s), %.0f s wall",
                 row["world"], row["preset"], row["terminated"], row["coverage"],
                 row["collisions"], row["wall_s"])

    result = run_soak(args.worlds, presets, args.seed, size=args.size,
                      max_sim_time_s=args.max_sim_time, min_coverage=args.min_coverage,
                      save_dir=args.save_failures or None, on_run=progress,
                      jobs=args.jobs, overrides=args.set)
    if args.bad_inputs > 0:
        result["bad_inputs"] = bad_input_sweep(args.bad_inputs, args.seed)
        crashed = sum(v["crashed"] for v in result["bad_inputs"].values())
        result["failed"] += crashed
    print(soak_markdown(result))
    print()
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sitl.bench.soak``: the soak without the ``tacflight`` command; exit 1 if
    a mission failed."""
    parser = argparse.ArgumentParser(prog="python -m sitl.bench.soak",
                                     description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        result = run(args)
    except ValueError as exc:
        parser.error(str(exc))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["failed"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
