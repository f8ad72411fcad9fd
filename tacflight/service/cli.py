"""``tacflight run``: the onboard daemon from the command line (what systemd starts)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging

from tacflight.service.config import DEFAULT_CONFIG_PATH, load_daemon_config

log = logging.getLogger("tacflight.daemon")


def _run(args: argparse.Namespace) -> int:
    from tacflight.service.daemon import FlightDaemon

    path = args.config
    if path is None and DEFAULT_CONFIG_PATH.is_file():
        path = DEFAULT_CONFIG_PATH
    config = load_daemon_config(path)  # ValueError names the field: exit status 2
    if args.exit_when_done:
        config = dataclasses.replace(
            config, service=dataclasses.replace(config.service, exit_when_done=True))
    if args.check:
        print(f"config OK: {config.source or '(defaults)'}")
        return 0
    try:
        return asyncio.run(FlightDaemon(config).run())
    except OSError as exc:
        log.error("cannot start: %s", exc)
        return 1
    except KeyboardInterrupt:
        return 130


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``run`` to the ``tacflight`` command line."""
    run = subparsers.add_parser(
        "run", help="run the onboard guidance daemon (MAVLink to the flight controller, "
                    "depth and telemetry over zenoh)")
    run.add_argument("--config", metavar="TOML", default=None,
                     help=f"daemon config file or bundled name (default {DEFAULT_CONFIG_PATH} "
                          f"if it exists, else the built-in defaults)")
    run.add_argument("--exit-when-done", action="store_true",
                     help="exit once the mission has landed (service.exit_when_done)")
    run.add_argument("--check", action="store_true",
                     help="load and validate the config, then exit")
    run.set_defaults(func=_run)
