"""Closed-loop missions in the lockstep simulation."""

from __future__ import annotations

import json

import pytest

from sitl.mission import WALL_KEYS, run_mission
from sitl.world import load_world
from tacflight.params import load_config


@pytest.mark.slow
def test_test_room_mission_covers_without_collision_and_lands() -> None:
    world = load_world("test_room")
    result = run_mission(world, load_config("tactical-greedy"), max_sim_time_s=300.0)
    f = result.figures
    assert f["terminated"] == "covered", f
    assert f["collisions"] == 0
    assert f["landed"]
    assert f["landing_error_m"] < 0.5
    assert f["coverage"] >= 0.97
    assert 0 < f["mission_time_s"] < f["total_time_s"]
    assert f["min_clearance_m"] > 0.25
    json.dumps(f)  # the figures are JSON


@pytest.mark.slow
def test_same_seed_same_figures() -> None:
    world = load_world("test_room")
    cfg = load_config("reckless-systematic")
    runs = [run_mission(world, cfg, seed=3, max_sim_time_s=14.0).figures for _ in range(2)]
    for f in runs:
        for key in WALL_KEYS:
            f.pop(key)
    assert json.dumps(runs[0], sort_keys=True) == json.dumps(runs[1], sort_keys=True)


def test_unknown_planner_is_an_error() -> None:
    with pytest.raises(ValueError, match="planner"):
        run_mission(load_world("test_room"), load_config(None), planner="nope")
