"""The onboard daemon's MAVLink edge: one :class:`VehicleLink` to the flight controller.

* :mod:`.urls`: link URLs (``udpin://``, ``udpout://``, ``tcp://`` / ``tcp:``, ``serial://``).
* :mod:`.transport`: UDP, TCP (reconnecting) and serial (termios) transports on asyncio.
* :mod:`.codec`: pymavlink's parser, hardened against garbage.
* :mod:`.dialects`: PX4 and ArduPilot Copter rules (modes, streams, ready-to-arm, take-off).
* :mod:`.timesync`: the vehicle's clock from TIMESYNC round trips.
* :mod:`.state`: recent states and the pose at any instant among them.
* :mod:`.model`: what is known of the vehicle, from its messages (pure).
* :mod:`.types`: :class:`LinkParams`, :class:`VehicleStatus`, :class:`LinkEvent`,
  :class:`LinkStats`.
* :mod:`.link`: :class:`VehicleLink` itself (asyncio, I/O, commands).

Frames are converted with :mod:`tacflight.service.frames` and packets signed / verified with
:mod:`tacflight.service.signing`.
"""

from tacflight.service.mavlink.dialects import (
    ArduPilotDialect,
    Dialect,
    ModeRequest,
    Px4Dialect,
    Readiness,
    dialect_for,
)
from tacflight.service.mavlink.link import VehicleLink
from tacflight.service.mavlink.model import VehicleModel
from tacflight.service.mavlink.state import StateBuffer
from tacflight.service.mavlink.timesync import TimeSync
from tacflight.service.mavlink.types import LinkEvent, LinkParams, LinkStats, VehicleStatus
from tacflight.service.mavlink.urls import DEFAULT_URL, LinkUrl, parse_link_url

__all__ = [
    "DEFAULT_URL",
    "ArduPilotDialect",
    "Dialect",
    "LinkEvent",
    "LinkParams",
    "LinkStats",
    "LinkUrl",
    "ModeRequest",
    "Px4Dialect",
    "Readiness",
    "StateBuffer",
    "TimeSync",
    "VehicleLink",
    "VehicleModel",
    "VehicleStatus",
    "dialect_for",
    "parse_link_url",
]
