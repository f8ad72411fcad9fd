"""Closed-loop missions in the lockstep simulation."""

from __future__ import annotations

import json

import numpy as np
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
    # On the take-off spot: the path home ends on the home point and landing waits for rest
    # there (3 cm measured; 0.39 m when tactical's pull to cover held it off the path's end).
    assert f["landing_error_m"] < 0.15
    assert f["coverage"] >= 0.97
    assert 0 < f["mission_time_s"] < f["total_time_s"]
    assert f["min_clearance_m"] > 0.25
    assert 0.0 <= f["min_clearance_time_s"] <= f["sim_time_s"]
    # The vehicle follows its setpoints closely: 1.4 cm typically here, 9 cm at worst (without
    # the tracker's horizontal acceleration feed-forward: 3.9 cm, and it collides).
    err = f["tracking_error_m"]
    assert 0.0 < err["p50"] <= err["p99"] <= err["max"] < 0.2, err
    assert err["p50"] < 0.03, err
    # The coverage marks, in order, each reached no later than the next and than coverage.
    marks = f["coverage_times_s"]
    assert list(marks) == ["0.50", "0.90", "0.95", "0.97"][:len(marks)]
    assert f["coverage_at_mission_end"] < 0.97 or "0.97" in marks
    times = list(marks.values())
    assert times == sorted(times) and times[0] > 0 and times[-1] <= f["mission_time_s"] + 1e-6
    # Every stage is timed once a call: the counts agree with the counters, and the stages
    # of the loop fit in the mission's wall time.
    timing, counters = f["timing"], f["counters"]
    assert timing["map"]["calls"] == counters["frames"] + counters["bad_frames"]
    assert timing["replan"]["calls"] == counters["replans"]
    assert timing["mpc"]["calls"] == counters["mpc_solves"] + counters["mpc_infeasible"]
    infeasible = timing.get("mpc_infeasible", {"calls": 0})
    assert infeasible["calls"] == counters["mpc_infeasible"]
    assert timing["goal_selection"]["calls"] >= counters["goals"]
    assert timing["osqp"]["calls"] >= timing["mpc"]["calls"] - counters["mpc_infeasible"]
    assert timing["osqp"]["total_s"] <= timing["mpc"]["total_s"]
    loop = sum(timing[k]["total_s"] for k in ("map", "guidance_step", "sim_camera",
                                               "sim_physics"))
    assert loop <= f["wall_s"]
    assert f["cpu_s"] > 0
    assert f["realtime_factor_cpu"] == pytest.approx(f["sim_time_s"] / f["cpu_s"])
    for stage in timing.values():
        assert 0 <= stage["p50_ms"] <= stage["p99_ms"] <= stage["max_ms"]
    json.dumps(f)  # the figures are JSON


@pytest.mark.slow
def test_a_noisy_camera_the_map_models_still_covers_without_collision() -> None:
    # Depth noise of 0.01 m at 1 m (a RealSense D435's specification: 4 cm at 2 m), simulated
    # by the camera and modelled by the map (the bundled tactical-greedy-noisy preset, which
    # adds config/camera/d435-noise.toml, far hits included): the mission still covers,
    # lands at the start, and keeps its distance (measured 0.991 in 92 s, 0.63 m; without
    # far hits 0.985 in 169 s, 0.66 m; reckless without them 0.990, 0.54 m). (This room
    # is seen from close by, and covers without the model too, 0.975 / 0.990; where the model
    # is needed, and the unit tests of what it does: the README's "The voxel map",
    # test_voxel_map.py.)
    cfg = load_config("tactical-greedy-noisy")
    assert cfg.camera.noise_std_m == cfg.map.depth_noise_std_m == 0.01
    assert cfg.map.far_hit_noise_voxels == 0.75
    assert cfg.trajectory == load_config("tactical-greedy").trajectory
    f = run_mission(load_world("test_room"), cfg, seed=0, max_sim_time_s=400.0).figures
    assert f["terminated"] == "covered", f["terminated"]
    assert f["coverage"] >= 0.97
    assert f["collisions"] == 0 and f["min_clearance_m"] > 0.4
    assert f["landed"] and f["landing_error_m"] < 0.15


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


def test_sim_saves_the_map_for_octovis_and_as_npz(tmp_path, capsys) -> None:
    # `tacflight sim --save-map` writes OctoMap's .bt for a .bt path, tacflight's .npz else;
    # the same (deterministic) flight gives the same voxel states in both. A mission cut
    # short by --max-sim-time (exit status 1) still saves what it mapped.
    from tacflight.cli import main
    from tacflight.guidance import load_map
    from tacflight.mapping import OCCUPIED
    from tests.mapping.test_octomap_bt import _read_states

    args = ["sim", "--world", "test_room", "--max-sim-time", "8"]
    assert main([*args, "--save-map", str(tmp_path / "map.bt")]) == 1
    assert main([*args, "--save-map", str(tmp_path / "map")]) == 1
    printed = capsys.readouterr().out
    assert f"map: {tmp_path / 'map.bt'}" in printed and f"map: {tmp_path / 'map.npz'}" in printed
    npz = load_map(tmp_path / "map.npz")
    assert np.count_nonzero(npz.state == OCCUPIED) > 100
    states = _read_states(tmp_path / "map.bt", npz.grid.origin, npz.state.shape)
    np.testing.assert_array_equal(states, npz.state)


def test_sim_flies_the_preset_with_the_overrides_it_is_given(tmp_path, capsys) -> None:
    # `tacflight sim --set`: the override reaches the flight (a faster take-off scan: the
    # mission is exploring by 8 s, where the preset's is still turning), the JSON records it,
    # and a bad one stops the command before it flies.
    from tacflight.cli import main

    args = ["sim", "--world", "test_room", "--max-sim-time", "8"]
    assert main([*args, "--json", str(tmp_path / "a.json")]) == 1
    assert main([*args, "--set", "guidance.scan_yaw_rate_rad_s=2.5", "--json",
                 str(tmp_path / "b.json")]) == 1
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in "ab")
    assert "overrides" not in a and b["overrides"] == ["guidance.scan_yaw_rate_rad_s=2.5"]
    assert list(b).index("overrides") == list(b).index("preset") + 1
    assert a["counters"]["replans"] == 0 < b["counters"]["replans"]
    capsys.readouterr()
    assert main([*args, "--set", "trajectory.max_speed_m_s=fast"]) == 2
    assert "trajectory.max_speed_m_s must be a number" in capsys.readouterr().err


def tall_room():
    """An 8 x 6 m room with a 6 m ceiling, 3.8 m above the flight band (home 1.2 m, band up to
    2.2 m), and a cupboard against one wall. (A 4.2 m or 5 m ceiling is seen from the band
    well enough for Algorithm 1 alone: 0.998 and 0.990.)"""
    from sitl.world import Box, World

    return World(name="tall-room", bounds_min_m=(0.0, 0.0, 0.0), bounds_max_m=(8.0, 6.0, 6.0),
                 start_m=(1.5, 3.0, 1.2), boxes=(Box((5.0, 0.0, 0.0), (6.0, 1.0, 2.0)),))


@pytest.mark.slow
def test_a_ceiling_above_the_flight_band_is_covered_from_viewpoints() -> None:
    import dataclasses

    cfg = load_config("tactical-greedy")
    with_views = run_mission(tall_room(), cfg, max_sim_time_s=600.0)
    f = with_views.figures
    assert f["terminated"] == "covered" and f["collisions"] == 0 and f["landed"]
    assert f["coverage"] >= 0.97
    assert with_views.guidance.goals.viewpoint_goals > 0
    assert f["goal_selection"]["viewpoint_goals"] == with_views.guidance.goals.viewpoint_goals
    # When the mission turned to viewpoints, and how much it had covered by then.
    assert 0.0 < f["views_from_s"] < f["mission_time_s"]
    assert f["coverage_at_views"] < f["coverage"]
    # Algorithm 1 alone leaves the partitions along the ceiling out: it stops short of 0.97.
    no_views = dataclasses.replace(cfg, guidance=dataclasses.replace(cfg.guidance,
                                                                     view_goals=False))
    g = run_mission(tall_room(), no_views, max_sim_time_s=600.0).figures
    assert g["terminated"] == "covered" and g["coverage"] < 0.97
    assert g["views_from_s"] is None and g["coverage_at_views"] is None


@pytest.mark.slow
def test_table_runs_in_worker_processes_give_the_same_figures(tmp_path, capsys) -> None:
    # `tacflight sim --table --jobs 3` flies the three runs in their own processes: the same
    # figures as one after the other (wall times aside), and Table I printed from them.
    from tacflight.cli import main

    out = {}
    for jobs in (1, 3):
        path = tmp_path / f"table{jobs}.json"
        assert main(["sim", "--table", "--jobs", str(jobs), "--world", "test_room",
                     "--max-sim-time", "6", "--json", str(path)]) == 0
        printed = capsys.readouterr().out
        assert printed.count("| Coverage [-] |") == 1
        runs = json.loads(path.read_text())
        assert list(runs) == ["tactical-greedy", "reckless-systematic", "frontier"]
        for figures in runs.values():
            for key in WALL_KEYS:
                figures.pop(key)
        out[jobs] = runs
    assert out[1] == out[3]
    assert [f["preset"] for f in out[3].values()] == ["tactical-greedy", "reckless-systematic",
                                                      "reckless-systematic"]
    with pytest.raises(SystemExit, match="--jobs"):
        main(["sim", "--table", "--jobs", "0"])
