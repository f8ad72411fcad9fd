"""The greedy and systematic presets explore the bundled office world differently.

Both presets (config/goals/greedy.toml, systematic.toml) are flown with the kinematic explorer
(tests/exploration/kinematic_explorer.py: Algorithm 1 goals, LPA* paths, a depth camera) until
Algorithm 1 reports coverage. The paper (IV) says greedy selection shows less back-and-forth
motion and systematic selection prevalent back-and-forth; measured here as

* ``retrace``: the fraction of the distance flown within 0.75 m of track flown more than 5 m of
  path earlier (flying back over covered ground);
* heading reversals (the horizontal direction of travel turning by more than 135° within 1 m)
  over the mission, and per 100 m;
* the distance flown to coverage.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sitl.metrics import heading_reversals
from sitl.world import load_world
from tacflight.params import load_config

from .kinematic_explorer import explore


def retrace_fraction(
    track_m: np.ndarray, radius_m: float = 0.75, gap_m: float = 5.0, spacing_m: float = 0.25
) -> float:
    """Fraction of a track's length (K, 3) flown within ``radius_m`` (horizontally) of track
    flown more than ``gap_m`` of path earlier."""
    xy = np.asarray(track_m, dtype=float)[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    grid = np.arange(0.0, s[-1], spacing_m)
    pts = np.stack([np.interp(grid, s, xy[:, 0]), np.interp(grid, s, xy[:, 1])], axis=-1)
    tree = cKDTree(pts)
    hits = 0
    for i, neighbours in enumerate(tree.query_ball_point(pts, radius_m)):
        if neighbours and grid[min(neighbours)] < grid[i] - gap_m:
            hits += 1
    return hits / len(pts)


def test_retrace_and_reversal_measures() -> None:
    line = np.stack([np.linspace(0, 20, 81), np.zeros(81), np.ones(81)], axis=-1)
    there_and_back = np.vstack([line, line[::-1][1:]])
    assert retrace_fraction(line) == 0.0
    # Back over the outbound leg, once the two are 5 m of path apart: (20 - 2.5) / 40.
    assert retrace_fraction(there_and_back) == pytest.approx(17.5 / 40, abs=0.02)
    assert heading_reversals(line) == 0
    assert heading_reversals(there_and_back) == 1


@pytest.mark.slow
def test_greedy_has_less_back_and_forth_than_systematic() -> None:
    world = load_world("office")
    runs = {}
    for name in ("greedy", "systematic"):
        config = load_config(f"goals/{name}")
        run = explore(world, config.exploration, config.planning, step_m=0.4, max_steps=4000)
        assert run.covered, f"{name} did not finish"
        assert run.coverage > 0.95, f"{name} covered only {run.coverage:.3f}"
        runs[name] = (
            retrace_fraction(run.track_m),
            heading_reversals(run.track_m),
            run.distance_m,
        )
    (g_retrace, g_rev, g_dist), (s_retrace, s_rev, s_dist) = runs["greedy"], runs["systematic"]
    print(
        f"\ngreedy: retrace {g_retrace:.2f}, reversals {g_rev} ({100 * g_rev / g_dist:.1f}/100 m), "
        f"{g_dist:.0f} m; systematic: retrace {s_retrace:.2f}, reversals {s_rev} "
        f"({100 * s_rev / s_dist:.1f}/100 m), {s_dist:.0f} m"
    )
    # Measured: retrace 0.43 against 0.66, 15 against 25 reversals (3.7 and 4.1 per 100 m),
    # 405 m against 607 m to coverage (systematic with the exact ties of the paper's rule,
    # exploration.max_tie_voxels = 0: 0.81, 46, 1134 m).
    assert g_retrace < 0.7 * s_retrace
    assert g_rev < s_rev
    assert g_dist < s_dist


def test_presets_load_and_differ_where_the_paper_says() -> None:
    greedy, systematic = load_config("goals/greedy"), load_config("goals/systematic")
    assert greedy.exploration.proximity_weight == 1.0
    assert systematic.exploration.proximity_weight == 0.0
    # Tactical against reckless planning (the paper pairs them so in simulations 1 and 2).
    assert greedy.planning.shelter_cost_min < 0.5 < systematic.planning.shelter_cost_min
