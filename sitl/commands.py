"""``tacflight sim``: a whole mission in the lockstep simulation, or the paper's Table I.

``tacflight sim [--world PATH] [--preset NAME|PATH] [--set TABLE.FIELD=VALUE ...] [--seed N]
[--json PATH] [--plot PATH] [--max-sim-time S] [--planner tactical|frontier] [--save-map PATH]``
flies one mission (:func:`sitl.mission.run_mission`) on the bundled default world when no world
is given, shows a progress bar on a terminal and prints the figures; ``--set`` overrides a
parameter of the preset. ``tacflight sim --table [--jobs N]`` flies both of the paper's presets
and the nearest-frontier baseline on a world (N at a time, each in its own process) and prints
Table I as markdown, the paper's figures beside ours.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DEFAULT_PRESET = "tactical-greedy"
FRONTIER_PRESET = "reckless-systematic"
"""The baseline flies with reckless settings (its goals are its own)."""

# The paper's Table I (simulations 1 and 2, reference/paper.md); the frontier baseline is ours.
PAPER_TABLE: dict[str, dict[str, float]] = {
    "tactical-greedy": {"mean_obstacle_distance_m": 1.02, "std_obstacle_distance_m": 0.94,
                        "distance_m": 221.85, "mission_time_s": 363.65,
                        "exploration_rate_voxels_per_s": 445.87},
    "reckless-systematic": {"mean_obstacle_distance_m": 3.92, "std_obstacle_distance_m": 2.78,
                            "distance_m": 129.57, "mission_time_s": 306.52,
                            "exploration_rate_voxels_per_s": 531.58},
}
"""The paper's figures, beside ours in ``--table`` (its own world, not ours)."""

_ROWS = (
    ("Avg. dist. from O [m]", "mean_obstacle_distance_m", "{:.2f}"),
    ("Std. dist. from O [m]", "std_obstacle_distance_m", "{:.2f}"),
    ("Avg. dist. from O of the free space [m]", "free_space_obstacle_distance_m", "{:.2f}"),
    ("Dist. traveled [m]", "distance_m", "{:.2f}"),
    ("Time [s]", "mission_time_s", "{:.2f}"),
    ("Expl. rate [voxels/s]", "exploration_rate_voxels_per_s", "{:.2f}"),
    ("Coverage [-]", "coverage", "{:.3f}"),
    ("Heading reversals", "heading_reversals", "{:d}"),
    ("Collisions", "collisions", "{:d}"),
    ("Landed at start", "landed", "{}"),
    ("Real-time factor", "realtime_factor", "{:.1f}"),
    ("Real-time factor, CPU time", "realtime_factor_cpu", "{:.1f}"),
)


def _fly(args: argparse.Namespace, preset: str, planner: str, show: bool = True) -> Any:
    from sitl.mission import progress_bar, run_mission
    from sitl.world import DEFAULT_WORLD, load_world
    from tacflight.params import load_config

    world_name = args.world or DEFAULT_WORLD
    world = load_world(world_name)
    config = load_config(preset, args.set)
    bar = progress_bar() if show else None
    result = run_mission(world, config, world_name=str(world_name), preset_name=preset,
                         seed=args.seed, planner=planner, max_sim_time_s=args.max_sim_time,
                         progress=bar)
    if bar is not None:
        sys.stderr.write("\n")
    if args.set:  # what the preset was flown with, after its name
        figures = result.figures
        items = list(figures.items())
        at = [k for k, _ in items].index("preset") + 1
        figures.clear()
        figures.update([*items[:at], ("overrides", list(args.set)), *items[at:]])
    return world, result


def _print_figures(figures: dict[str, Any]) -> None:
    for key, value in figures.items():
        if key == "timing":
            from tacflight.timing import format_summary

            print("timing (wall time per stage; share of wall_s):")
            print(format_summary(value, figures.get("wall_s")))
        elif isinstance(value, float):
            print(f"{key}: {value:.6g}")
        else:
            print(f"{key}: {value}")


def _write_json(path: str, data: Any) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=2) + "\n")


def _cell(fmt: str, value: Any) -> str:
    if value is None:
        return "–"
    try:
        return fmt.format(value)
    except (ValueError, TypeError):
        return str(value)


def table_markdown(runs: dict[str, dict[str, Any]]) -> str:
    """Table I as markdown: one row per figure, for each run our figure and the paper's."""
    names = list(runs)
    head = "| | " + " | ".join(f"{n} (ours) | {n} (paper)" for n in names) + " |"
    sep = "|---" * (1 + 2 * len(names)) + "|"
    lines = [head, sep]
    for label, key, fmt in _ROWS:
        cells = []
        for n in names:
            cells.append(_cell(fmt, runs[n].get(key)))
            cells.append(_cell(fmt, PAPER_TABLE.get(n, {}).get(key)))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


TABLE_RUNS = (("tactical-greedy", "tactical-greedy", "tactical"),
              ("reckless-systematic", "reckless-systematic", "tactical"),
              ("frontier", FRONTIER_PRESET, "frontier"))
"""The runs of ``--table``: (column, preset, planner)."""


def _table_figures(job: tuple[argparse.Namespace, str, str]) -> dict[str, Any]:
    """One ``--table`` run in a worker process: its figures (no progress bar)."""
    args, preset, planner = job
    return dict(_fly(args, preset, planner, show=False)[1].figures)


def _run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise SystemExit(f"tacflight sim: --jobs must be >= 1, got {args.jobs}")
    if args.table:
        from tacflight.params import load_config

        for _, preset, _ in TABLE_RUNS:  # a bad --set fails here, before any flight
            load_config(preset, args.set)
        runs: dict[str, dict[str, Any]] = {}
        if args.jobs == 1:
            for name, preset, planner in TABLE_RUNS:
                _, result = _fly(args, preset, planner)
                runs[name] = result.figures
        else:
            # Each run in its own process: the figures are the same (lockstep, seeded), the
            # wall times and real-time factors those of runs sharing the machine.
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=min(args.jobs, len(TABLE_RUNS))) as pool:
                jobs = [(args, preset, planner) for _, preset, planner in TABLE_RUNS]
                for (name, _, _), figures in zip(TABLE_RUNS, pool.map(_table_figures, jobs),
                                                 strict=True):
                    runs[name] = figures
        print(table_markdown(runs))
        if args.json:
            _write_json(args.json, runs)
        return 0
    preset = args.preset or (FRONTIER_PRESET if args.planner == "frontier" else DEFAULT_PRESET)
    world, result = _fly(args, preset, args.planner)
    _print_figures(result.figures)
    if args.json:
        _write_json(args.json, result.figures)
    if args.save_map:
        written = result.guidance.save_map(args.save_map)
        print(f"map: {written}")
    if args.plot:
        from sitl.plot import plot_mission

        plot_mission(world, result, args.plot)
        print(f"plot: {args.plot}")
    return 0 if result.figures["terminated"] == "covered" else 1


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``sim`` to the ``tacflight`` command line."""
    sim = subparsers.add_parser("sim", help="fly a whole mission in the lockstep simulation")
    sim.add_argument("--world", default=None,
                     help="world file or bundled name (default: the bundled default world)")
    sim.add_argument("--preset", default=None,
                     help=f"config file or preset (default {DEFAULT_PRESET}; "
                          f"{FRONTIER_PRESET} with --planner frontier)")
    sim.add_argument("--seed", type=int, default=0, help="camera noise seed (0)")
    sim.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    sim.add_argument("--plot", metavar="PATH",
                     help="draw the trajectory and the explored floor map (needs matplotlib)")
    sim.add_argument("--save-map", metavar="PATH",
                     help="save the map: PATH.bt as an OctoMap tree (octovis), else .npz")
    sim.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                     help="override a parameter of the preset, repeatable (e.g. --set "
                          "trajectory.max_speed_m_s=1.2); with --table, of every run's")
    sim.add_argument("--max-sim-time", type=float, default=1800.0,
                     help="give up after this much sim time [s] (1800)")
    sim.add_argument("--planner", choices=("tactical", "frontier"), default="tactical",
                     help="goal selection: the preset's Algorithm 1, or the nearest-frontier "
                          "baseline")
    sim.add_argument("--table", action="store_true",
                     help="fly both paper presets and the frontier baseline; print Table I")
    sim.add_argument("--jobs", type=int, default=1,
                     help="with --table, fly up to this many runs at once, each in its own "
                          "process (1: one after the other, with a progress bar)")
    sim.set_defaults(func=_run)
