"""The random indoor world generator (sitl.worldgen): determinism, validity through the normal
loader, connectivity and passability, start clearance, variety, and the file writer."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from sitl.world import World, load_world
from sitl.worldgen import (
    MIN_DOOR_WIDTH_M,
    SIZES,
    WorldGenParams,
    generate_world,
    main,
    reachable_fraction,
    save_world,
    to_toml,
)

SEEDS = range(20)
VOXEL = 0.2


@pytest.fixture(scope="module")
def worlds() -> dict[int, World]:
    return {s: generate_world(s) for s in SEEDS}


def test_same_seed_same_world() -> None:
    for seed in (0, 7, 123456789):
        a, b = generate_world(seed), generate_world(seed)
        assert a == b
        assert to_toml(a) == to_toml(b)
    assert generate_world(3, size="small") == generate_world(3, size="small")


def test_different_seeds_give_different_worlds(worlds: dict[int, World]) -> None:
    texts = {to_toml(w) for w in worlds.values()}
    assert len(texts) == len(worlds)
    assert generate_world(1) != generate_world(1, size="large")


def test_worlds_load_through_the_normal_loader(worlds: dict[int, World], tmp_path: Path
                                               ) -> None:
    for seed, world in worlds.items():
        path = save_world(world, tmp_path / f"w{seed}.toml", comment=f"seed {seed}\nline 2")
        assert path.read_text().startswith(f"# seed {seed}\n# line 2\nname = ")
        loaded = load_world(path)
        assert loaded.name == world.name
        assert loaded.bounds_min_m == world.bounds_min_m
        assert loaded.bounds_max_m == world.bounds_max_m
        assert loaded.start_m == world.start_m
        assert loaded.start_yaw_deg == world.start_yaw_deg
        assert loaded.boxes == world.boxes


def test_every_free_voxel_is_connected_to_the_start(worlds: dict[int, World]) -> None:
    for seed, world in worlds.items():
        assert reachable_fraction(world, VOXEL) >= 0.995, seed
    for size in ("small", "large"):
        for seed in range(5):
            assert reachable_fraction(generate_world(seed, size=size), VOXEL) >= 0.995


def test_the_vehicle_can_fly_everywhere_at_start_height(worlds: dict[int, World]) -> None:
    """At the start's height, the free space shrunk by 0.4 m on every side (a passage of
    1.2 m keeps a 0.4 m channel) is still one piece: no doorway or gap narrower than the
    vehicle's passage splits it."""
    for seed, world in worlds.items():
        grid = world.grid(VOXEL)
        occ = world.occupied(grid)
        k = world.start_voxel(grid)
        free = ~occ[:, :, k[2]]
        core = ndimage.binary_erosion(free, structure=np.ones((3, 3)), iterations=2)
        labels, n = ndimage.label(core)
        assert core[k[0], k[1]], seed
        main_piece = labels == labels[k[0], k[1]]
        assert np.count_nonzero(main_piece) / np.count_nonzero(core) >= 0.995, (seed, n)


def test_start_has_clearance_and_is_at_flight_height(worlds: dict[int, World]) -> None:
    for seed, world in worlds.items():
        start = np.asarray(world.start_m)
        assert float(world.obstacle_distance(start)) >= 1.0 - 1e-9, seed
        assert start[2] == pytest.approx(1.2)
        assert -180 < world.start_yaw_deg <= 180


def test_sizes_and_variety(worlds: dict[int, World]) -> None:
    p = SIZES["any"]
    extents = np.array([w.extent_m for w in worlds.values()])
    assert np.all(extents[:, 0] >= p.length_m[0] - 1e-9)
    assert np.all(extents[:, 0] <= p.length_m[1] + 1e-9)
    assert np.all(extents[:, 1] >= p.width_m[0] - 1e-9)
    assert np.all(extents[:, 1] <= p.width_m[1] + 1e-9)
    assert np.all(extents[:, 2] >= p.height_m[0] - 1e-9)
    assert np.all(extents[:, 2] <= p.height_m[1] + 1e-9)
    # Spread: widths and heights over most of their ranges, box counts varying.
    assert np.ptp(extents[:, 0]) > 10 and np.ptp(extents[:, 1]) > 6 and np.ptp(extents[:, 2]) > 0.8
    n_boxes = [len(w.boxes) for w in worlds.values()]
    assert max(n_boxes) > 2 * min(n_boxes)
    kinds = {"low": 0, "tall": 0, "pillar": 0, "ceiling": 0}
    for w in worlds.values():
        top = w.bounds_max_m[2]
        for b in w.boxes:
            size = b.size_m
            if b.min_m[2] == 0 and b.max_m[2] <= 1.0:
                kinds["low"] += 1
            elif b.min_m[2] == 0 and b.max_m[2] == top:
                kinds["pillar" if size[0] <= 0.6 and size[1] <= 0.6 else "tall"] += 1
            elif b.max_m[2] == top:
                kinds["ceiling"] += 1  # lintels and beams
    assert all(v > 10 for v in kinds.values()), kinds
    # Every box is either low (seen from above) or reaches the ceiling (lintels, beams from
    # below at >= 2.2 m): nothing has a top surface that flight height cannot see.
    for w in worlds.values():
        top = w.bounds_max_m[2]
        for b in w.boxes:
            assert b.max_m[2] <= 1.0 or b.max_m[2] == top
            assert b.min_m[2] == 0 or b.min_m[2] >= 2.2


def test_size_classes_stay_in_their_ranges() -> None:
    for size, p in SIZES.items():
        for seed in range(4):
            ext = generate_world(seed, size=size).extent_m
            assert p.length_m[0] - 1e-9 <= ext[0] <= p.length_m[1] + 1e-9
            assert p.width_m[0] - 1e-9 <= ext[1] <= p.width_m[1] + 1e-9
    assert generate_world(0, size="small").name == "gen-small-0"
    assert generate_world(0, name="mine").name == "mine"


def test_custom_parameters() -> None:
    p = WorldGenParams(length_m=(10.0, 10.0), width_m=(8.0, 8.0), height_m=(3.0, 3.0),
                       furniture_per_m2=0.0, hall_probability=0.0)
    w = generate_world(4, params=p)
    np.testing.assert_allclose(w.extent_m, [10.0, 8.0, 3.0])
    assert w.name == "gen-custom-4"
    assert all(b.max_m[2] == 3.0 for b in w.boxes)  # walls and lintels only
    assert reachable_fraction(w) == 1.0


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"door_width_m": (1.0, 1.4)}, "door_width_m"),
    ({"length_m": (12.0, 8.0)}, "length_m"),
    ({"height_m": (2.0, 3.0)}, "start_height_m"),
    ({"passage_m": 0.0}, "passage_m"),
    ({"hall_probability": 1.5}, "hall_probability"),
    ({"max_attempts": 0}, "max_attempts"),
    ({"min_room_side_m": 2.0}, "min_room_side_m"),
    ({"width_m": (math.nan, 8.0)}, "width_m"),
])
def test_parameters_are_validated_with_the_field_named(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        WorldGenParams(**kwargs)
    assert MIN_DOOR_WIDTH_M == 1.2


def test_bad_seed_or_size_is_an_error() -> None:
    for seed in (-1, 1.5, True, "3"):
        with pytest.raises(ValueError, match="seed"):
            generate_world(seed)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="size"):
        generate_world(0, size="huge")


def test_to_toml_refuses_non_finite_numbers() -> None:
    w = generate_world(0, size="small")
    bad = World.__new__(World)
    object.__setattr__(bad, "__dict__", {**w.__dict__, "start_yaw_deg": math.inf})
    with pytest.raises(ValueError, match="non-finite"):
        to_toml(bad)


def test_command_line_writes_a_replayable_file(tmp_path: Path, capsys: pytest.CaptureFixture
                                               ) -> None:
    out = tmp_path / "gen.toml"
    assert main(["5", "--size", "small", "-o", str(out)]) == 0
    text = out.read_text()
    assert "generate_world(5, size='small')" in text and "tacflight sim --world" in text
    assert load_world(out).boxes == generate_world(5, size="small").boxes
    assert main(["5", "--size", "small"]) == 0
    assert capsys.readouterr().out == text


# --------------------------------------------------------------------------------------------
# The soak runner (sitl.bench.soak) on a generated world
# --------------------------------------------------------------------------------------------


def test_failure_reasons() -> None:
    from sitl.bench.soak import failure_reason

    ok = {"terminated": "covered", "coverage": 0.98, "collisions": 0}
    assert failure_reason(ok) is None
    assert failure_reason({**ok, "coverage": 0.9}) == "coverage 0.900 < 0.97"
    assert failure_reason({**ok, "terminated": "stuck", "collisions": 2}) == (
        "terminated stuck; 2 collision(s)")


def test_soak_records_a_cut_short_mission_as_a_replayable_failure(tmp_path: Path) -> None:
    from sitl.bench.soak import run_soak, soak_markdown

    rows: list[dict] = []
    result = run_soak(1, ["tactical-greedy"], 7, size="small", max_sim_time_s=3.0,
                      save_dir=tmp_path, on_run=rows.append)
    assert result["missions"] == 1 == len(rows) and result["failed"] == 1
    row = result["runs"][0]
    assert row["world_seed"] == 7 and row["terminated"] == "timeout" and not row["passed"]
    assert row["collisions"] == 0 and 0 <= row["coverage"] < 0.97
    assert row["counters"]["frames"] > 0 and "reentries" in row["counters"]
    # The row carries what tells where a mission's time went (the tail, the viewpoint goals).
    assert {"coverage_times_s", "views_from_s", "coverage_at_views", "goal_selection"} <= set(row)
    assert "landed_away" in row["counters"] and "viewpoint_goals" in row["goal_selection"]
    assert set(row["coverage_times_s"]) <= {"0.50", "0.90", "0.95", "0.97"}
    assert result["lowest_clearance_m"] == row["min_clearance_m"]
    assert 0.0 <= row["min_clearance_time_s"] <= row["sim_time_s"]
    assert set(row["tracking_error_m"]) == {"p50", "p99", "max"}
    failure = result["failures"][0]
    assert failure["reason"].startswith("terminated timeout")
    assert load_world(failure["file"]).boxes == generate_world(7, size="small").boxes
    table = soak_markdown(result)
    assert table.startswith("| world | seed |") and "**no**: terminated timeout" in table
    assert "0/1 missions passed" in table and "replay: tacflight sim --world" in table
    assert f"lowest clearance {row['min_clearance_m']:.3f} m" in table
    import json
    json.dumps(result)
    with pytest.raises(ValueError, match="n_worlds"):
        run_soak(0)
    with pytest.raises(ValueError, match="jobs"):
        run_soak(1, jobs=0)
    with pytest.raises(ValueError, match=r"trajectory\.bogus"):  # before any flight
        run_soak(1, overrides=["trajectory.bogus=1"])


def _without_wall(result: dict) -> dict:
    """The soak's figures without the wall times and the failing worlds' files."""
    out = {k: v for k, v in result.items() if k != "wall_s"}
    out["runs"] = [{k: v for k, v in r.items() if k != "wall_s"} for r in result["runs"]]
    out["failures"] = [{k: v for k, v in f.items() if k != "file"} for f in result["failures"]]
    return out


def test_soak_in_worker_processes_gives_the_same_runs_in_the_same_order(tmp_path: Path) -> None:
    from sitl.bench.soak import run_soak

    # With a faster take-off scan (an override, which the workers get too) the missions are
    # exploring by the time they are cut short.
    args = dict(presets=["tactical-greedy", "reckless-systematic"], seed=3, size="small",
                max_sim_time_s=8.0, overrides=["guidance.scan_yaw_rate_rad_s=2.5"])
    seen: list[tuple[int, str]] = []
    one = run_soak(1, **args, save_dir=tmp_path / "one")
    two = run_soak(1, **args, save_dir=tmp_path / "two", jobs=2,
                   on_run=lambda r: seen.append((r["world_seed"], r["preset"])))
    assert _without_wall(two) == _without_wall(one)
    assert two["overrides"] == ["guidance.scan_yaw_rate_rad_s=2.5"]
    assert all(r["counters"]["replans"] > 0 for r in two["runs"])
    order = [(r["world_seed"], r["preset"]) for r in one["runs"]]
    assert order == [(3, "tactical-greedy"), (3, "reckless-systematic")]
    assert sorted(seen) == sorted(order)  # every mission reported, in the order they ended
    # Cut short at 8 s, every mission fails; each failing world is written once.
    assert two["failed"] == 2 and len(list((tmp_path / "two").iterdir())) == 1
    assert [f["file"] for f in two["failures"]] == [
        str(tmp_path / "two" / f"{r['world']}.toml") for r in two["runs"]]


def test_the_bad_input_sweep_counts_every_input_and_nothing_crashes() -> None:
    from sitl.bench.soak import BAD_INPUT_KINDS, bad_input_sweep

    out = bad_input_sweep(300, seed=3)
    assert set(out) == set(BAD_INPUT_KINDS)
    for kind, c in out.items():
        assert c["tried"] == c["rejected"] + c["intact"] + c["altered"] + c["crashed"], kind
        assert c["crashed"] == 0, kind
        assert c["rejected"] > 0, kind
    # The frame's CRCs and MAVLink's CRC let no mutation through as a different message.
    assert out["depth_frame"]["altered"] == 0
    assert out["mavlink_daemon"]["altered"] == 0 and out["mavlink_sitl"]["altered"] == 0
    assert bad_input_sweep(300, seed=3) == out  # seeded


def _late_first_row(job: tuple) -> dict:
    """A stand-in for a soak mission whose first missions end last (worker processes)."""
    import time as _time

    world_seed, _, preset, _, _, _ = job
    _time.sleep(0.4 * (13 - world_seed) + (0.2 if preset == "a" else 0.0))
    return {"world": f"w{world_seed}", "world_seed": world_seed, "preset": preset,
            "reason": None, "passed": True, "coverage": 1.0, "collisions": 0,
            "min_clearance_m": 0.5, "sim_time_s": 1.0}


def test_soak_keeps_the_run_order_when_missions_end_out_of_order(monkeypatch) -> None:
    from sitl.bench import soak

    monkeypatch.setattr("tacflight.params.load_config", lambda name, overrides=(): None)
    monkeypatch.setattr(soak, "_soak_row", _late_first_row)
    seen: list[tuple[int, str]] = []
    result = soak.run_soak(2, ["a", "b"], 11, size="small", jobs=2,
                           on_run=lambda r: seen.append((r["world_seed"], r["preset"])))
    order = [(11, "a"), (11, "b"), (12, "a"), (12, "b")]
    assert [(r["world_seed"], r["preset"]) for r in result["runs"]] == order
    assert seen != order and sorted(seen) == order  # they did end out of order
