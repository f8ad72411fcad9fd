"""``python -m sitl`` / ``tacflight-sitl``: run the bundled SITL quadrotor.

It speaks MAVLink 2 like PX4's SITL (by default from UDP 14580 to 127.0.0.1:14540 for an
offboard API such as MAVSDK, and from 18570 to 127.0.0.1:14550 for a ground station) and
publishes the depth camera on zenoh (``tacflight/<vehicle-id>/camera/depth``). Everything
binds to loopback unless told otherwise. SIGINT / SIGTERM stop it cleanly.
"""

from __future__ import annotations

import os

# One BLAS thread: the hot paths are many small products, and idle OpenBLAS threads spin
# (measured: twice the CPU for the same mission on a 2-core machine). Before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sitl.mavlink_io import DEFAULT_LINKS, LinkConfig, parse_signing_key
from sitl.server import DEFAULT_ZENOH_ENDPOINT, SitlConfig, SitlServer
from sitl.world import DEFAULT_WORLD
from tacflight.lifeline import exit_with_parent
from tacflight.params import load_config

log = logging.getLogger("sitl")


def build_parser() -> argparse.ArgumentParser:
    """The command line of the SITL."""
    parser = argparse.ArgumentParser(
        prog="tacflight-sitl",
        description="Bundled SITL quadrotor speaking MAVLink like PX4 (and publishing its depth "
                    "camera over zenoh).")
    parser.add_argument("--world", default=DEFAULT_WORLD,
                        help=f"bundled world name or world TOML file (default {DEFAULT_WORLD})")
    parser.add_argument("--speedup", type=float, default=1.0,
                        help="sim seconds per wall second; every rate scales (default 1)")
    parser.add_argument("--mavlink", action="append", metavar="URL", default=None,
                        help="MAVLink endpoint, repeatable: udp://HOST:PORT[?bind=HOST:PORT]"
                             "[&streams=onboard|normal|none] sends to HOST:PORT; "
                             "udpin://HOST:PORT[?streams=...] listens. Default: PX4 SITL's "
                             "udp://127.0.0.1:14540?bind=127.0.0.1:14580&streams=onboard and "
                             "udp://127.0.0.1:14550?bind=127.0.0.1:18570&streams=normal")
    parser.add_argument("--zenoh", action="append", metavar="ENDPOINT", default=None,
                        help=f"zenoh listen endpoint, repeatable (default "
                             f"{DEFAULT_ZENOH_ENDPOINT}); 'off' disables zenoh and the camera")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", default=[],
                        help="zenoh endpoint to connect to, repeatable")
    parser.add_argument("--vehicle-id", default="sitl",
                        help="vehicle id in the zenoh keys (default sitl)")
    parser.add_argument("--signing-key", metavar="HEX", default=None,
                        help="MAVLink 2 signing key, 64 hex digits: unsigned or wrongly signed "
                             "commands and setpoints are then rejected")
    parser.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    parser.add_argument("--config", metavar="TOML", default=None,
                        help="tacflight config (its [vehicle] and [camera] tables are used)")
    parser.add_argument("--param", action="append", metavar="NAME=VALUE", default=[],
                        help="autopilot parameter at boot, repeatable (e.g. COM_OF_LOSS_T=0.5)")
    parser.add_argument("--home", metavar="LAT,LON,ALT", default=None,
                        help="geodetic position of the boot pose (default PX4's 47.397742,"
                             "8.545594,488)")
    parser.add_argument("--record", metavar="PATH", default=None,
                        help="on exit, write the ground truth of the run (true track, "
                             "collisions, landed) as JSON to PATH")
    parser.add_argument("--log-level", default="INFO",
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return parser


def config_from_args(args: argparse.Namespace) -> SitlConfig:
    """A :class:`~sitl.server.SitlConfig` from parsed arguments; ``ValueError`` names what
    is wrong."""
    links = (tuple(LinkConfig.parse(url) for url in args.mavlink) if args.mavlink
             else DEFAULT_LINKS)
    listen: tuple[str, ...] = (DEFAULT_ZENOH_ENDPOINT,)
    if args.zenoh is not None:
        listen = () if any(z.lower() in ("off", "none") for z in args.zenoh) else tuple(
            args.zenoh)
    connect = tuple(args.zenoh_connect)
    if args.zenoh is not None and not listen:
        connect = ()
    key = parse_signing_key(args.signing_key) if args.signing_key is not None else None
    params = []
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--param must be NAME=VALUE, got {item!r}")
        try:
            params.append((name.strip(), float(value)))
        except ValueError:
            raise ValueError(f"--param {name}: {value!r} is not a number") from None
    extra: dict[str, Any] = {}
    if args.home is not None:
        parts = args.home.split(",")
        if len(parts) != 3:
            raise ValueError(f"--home must be LAT,LON,ALT, got {args.home!r}")
        try:
            lat, lon, alt = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"--home must be three numbers, got {args.home!r}") from None
        extra = {"home_lat_deg": lat, "home_lon_deg": lon, "home_alt_amsl_m": alt}
    if args.config is not None:
        cfg = load_config(args.config)
        extra.update(vehicle=cfg.vehicle, camera=cfg.camera)
    return SitlConfig(world=args.world, speedup=args.speedup, links=links, zenoh_listen=listen,
                      zenoh_connect=connect, vehicle_id=args.vehicle_id, signing_key=key,
                      system_id=args.sysid, params=tuple(params), **extra)


async def _serve(config: SitlConfig, record: str | None = None) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    server = SitlServer(config)
    await server.start()
    try:
        await stop.wait()
    finally:
        await server.stop()
        if record:
            Path(record).write_text(json.dumps(server.record()) + "\n")
        s = server.stats
        log.info("SITL stopped after %.1f s sim / %.1f s wall (real-time factor %.2f, %d "
                 "slips), %d depth frames", s.sim_time_s, s.wall_time_s, s.real_time_factor,
                 s.slips, s.frames)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the SITL until interrupted; returns the exit status (2 for bad arguments)."""
    exit_with_parent()  # started by the demo or the tests: end with them (lifeline.py)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = config_from_args(args)
    except ValueError as exc:
        print(f"tacflight-sitl: error: {exc}", file=sys.stderr)
        return 2
    try:
        asyncio.run(_serve(config, args.record))
    except OSError as exc:
        print(f"tacflight-sitl: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
