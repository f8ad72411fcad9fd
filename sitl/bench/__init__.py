"""``tacflight bench NAME``: benchmarks that compare tacflight with a baseline in the same run.

Each benchmark is a module in this package listed in :data:`BENCHES`, exposing
``add_arguments(parser)`` and ``run(args) -> dict``. The result dict is printed one
``key: value`` a line and, with ``--json PATH``, written as JSON. Figures are ratios against a
baseline run side by side, never absolute timings asserted anywhere.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path
from typing import Any

BENCHES = {
    "mapping": "sitl.bench.mapping",
    "mpc": "sitl.bench.mpc",
    "planning": "sitl.bench.planning",
    "soak": "sitl.bench.soak",
}
"""Benchmark name -> module."""


def _print_result(result: dict[str, Any]) -> None:
    for key, value in result.items():
        if isinstance(value, float):
            print(f"{key}: {value:.6g}")
        else:
            print(f"{key}: {value}")


def _run(args: argparse.Namespace) -> int:
    module = importlib.import_module(BENCHES[args.bench])
    result = module.run(args)
    _print_result(result)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``bench`` and its benchmarks to the ``tacflight`` command line."""
    bench = subparsers.add_parser("bench", help="run a benchmark against its baseline")
    names = bench.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, module_name in BENCHES.items():
        module = importlib.import_module(module_name)
        parser = names.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
        module.add_arguments(parser)
        parser.set_defaults(func=_run)
