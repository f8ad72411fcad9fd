"""Checkpoints: round trip, atomic replacement, refusal of damaged files."""

from __future__ import annotations

import os

import numpy as np
import pytest

from tacflight.service import checkpoint as ck
from tacflight.service.checkpoint import MissionCheckpoint


def _mission(seq: int = 3) -> MissionCheckpoint:
    return MissionCheckpoint(phase="explore", mission="explore", home_enu_m=(0.0, 0.0, 1.2),
                             events={"takeoff": 1.5, "explore": 9.0}, sequence=seq,
                             written_unix_s=1.0e9, counters={"frames": 40})


def _state(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 3, size=(12, 9, 5), dtype=np.uint8)


def test_round_trip(tmp_path):
    path = ck.checkpoint_path(tmp_path, "uav1")
    state = _state()
    ck.save_checkpoint(path, state, (-1.0, -1.0, -0.4), (1.4, 0.8, 0.6), 0.2, _mission())
    got = ck.load_checkpoint(path)
    np.testing.assert_array_equal(got.state, state)
    assert got.bounds_min_m == (-1.0, -1.0, -0.4)
    assert got.bounds_max_m == (1.4, 0.8, 0.6)
    assert got.voxel_size_m == 0.2
    assert got.mission == _mission()


def test_replace_is_atomic_and_leaves_no_temporaries(tmp_path):
    path = ck.checkpoint_path(tmp_path, "uav1")
    ck.save_checkpoint(path, _state(0), (0, 0, 0), (1, 1, 1), 0.2, _mission(1))
    ck.save_checkpoint(path, _state(1), (0, 0, 0), (1, 1, 1), 0.2, _mission(2))
    assert ck.load_checkpoint(path).mission.sequence == 2
    np.testing.assert_array_equal(ck.load_checkpoint(path).state, _state(1))
    assert sorted(os.listdir(tmp_path)) == [path.name]


def test_failed_write_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    path = ck.checkpoint_path(tmp_path, "uav1")
    ck.save_checkpoint(path, _state(0), (0, 0, 0), (1, 1, 1), 0.2, _mission(1))

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(ck.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(path, _state(1), (0, 0, 0), (1, 1, 1), 0.2, _mission(2))
    monkeypatch.undo()
    assert ck.load_checkpoint(path).mission.sequence == 1
    assert sorted(os.listdir(tmp_path)) == [path.name]


def test_truncated_or_garbage_file_is_refused_by_name(tmp_path):
    path = ck.checkpoint_path(tmp_path, "uav1")
    data = ck.encode_checkpoint(_state(), (0, 0, 0), (1, 1, 1), 0.2, _mission())
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a valid checkpoint"):
        ck.load_checkpoint(path)
    path.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match=str(path.name)):
        ck.load_checkpoint(path)
    with pytest.raises(FileNotFoundError):
        ck.load_checkpoint(tmp_path / "missing.ckpt.npz")


def test_bad_voxel_states_are_refused(tmp_path):
    path = ck.checkpoint_path(tmp_path, "uav1")
    bad = _state()
    bad[0, 0, 0] = 7
    ck.save_checkpoint(path, bad, (0, 0, 0), (1, 1, 1), 0.2, _mission())
    with pytest.raises(ValueError, match="0, 1 or 2"):
        ck.load_checkpoint(path)
