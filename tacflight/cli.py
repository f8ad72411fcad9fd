"""The ``tacflight`` command.

Sub-commands come from the entry-point group ``tacflight.commands``: each entry point names a
function ``register(subparsers)`` that adds its sub-command with ``set_defaults(func=...)``,
where ``func(args) -> int`` is the exit status. This keeps the onboard package free of the
simulator: the distribution registers the simulator's commands (``bench``, later ``sim`` and
``demo``) from ``sitl``, and ``tacflight`` never imports ``sitl`` by name.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from importlib.metadata import entry_points

from tacflight import __version__
from tacflight.lifeline import exit_with_parent

COMMAND_GROUP = "tacflight.commands"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered sub-command."""
    parser = argparse.ArgumentParser(
        prog="tacflight", description="Tactical exploration guidance for multi-rotor UAVs."
    )
    parser.add_argument("--version", action="version", version=f"tacflight {__version__}")
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level (default INFO)",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for ep in sorted(entry_points(group=COMMAND_GROUP), key=lambda e: e.name):
        ep.load()(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``tacflight`` command line; returns the exit status."""
    exit_with_parent()  # started by the demo or the tests: end with them (lifeline.py)
    # One BLAS thread unless told otherwise, before any sub-command imports numpy: the hot
    # paths are many small products and idle OpenBLAS threads spin (measured: twice the CPU
    # for the same mission on a 2-core machine). The thread count also changes the last bits
    # of some products, and with them a chaotic mission (office, tactical: 361 s with one
    # thread, 346 s with two, on one machine): compare figures at one setting. Child
    # processes (the demo's SITL and daemon) inherit it.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except ValueError as exc:
        # Bad input (a config field, a world file, a flag): one clear line, no traceback.
        print(f"tacflight: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
