"""The daemon's zenoh edge: session configuration, telemetry out, depth frames and commands in.

Key space (``<id>`` is the vehicle id, one key segment; ``tacflight/`` the prefix)::

    key                          payload                                     direction
    tacflight/<id>/camera/depth  depth frame (tacflight.wire)                camera -> daemon
    tacflight/<id>/state         JSON: position, velocity, yaw, vehicle time  daemon -> ground
    tacflight/<id>/phase         JSON: mission phase (and why)                daemon -> ground
    tacflight/<id>/coverage      JSON: explored voxels, fraction of the map   daemon -> ground
    tacflight/<id>/goal          JSON: the current goal point or null         daemon -> ground
    tacflight/<id>/path          JSON: the planned waypoints or null          daemon -> ground
    tacflight/<id>/trajectory    JSON: sampled MPC positions                  daemon -> ground
    tacflight/<id>/map           binary map update (:func:`encode_map_update`) daemon -> ground
    tacflight/<id>/health        JSON: counters (nested objects allowed)      daemon -> ground
    tacflight/<id>/alive         liveliness token while the daemon runs       daemon -> ground
    tacflight/<id>/cmd           JSON: a mission command                      ground -> daemon

JSON payloads (UTF-8, one object) all carry ``"v": 1`` (:data:`PAYLOAD_VERSION`),
``"vehicle": <id>`` and ``"time_s"``: the vehicle-clock time [s] of the data, or null when the
publisher has none. Vectors are ENU metres (``*_enu_m``), velocities ENU m/s; a non-finite
number is sent as null. The fields of each topic are in :func:`decode_telemetry`. A reader
rejects another ``"v"`` (a change a version-1 reader could misread gets a new number).

Commands (:func:`send_command`, :class:`CommandSubscriber`): ``{"v": 1, "command": NAME}``
with NAME one of :data:`COMMANDS`, plus optional ``"id"`` (a string or integer the sender
picks) and ``"sent_unix_s"``.

Security model (:func:`zenoh_config`)
-------------------------------------
* Loopback only by default: the daemon listens on ``tcp/127.0.0.1:7448`` (where the ground
  station connects) and connects to ``tcp/127.0.0.1:7447`` (the SITL's camera); multicast and
  gossip scouting are off, so a session talks to the endpoints it is given and nobody else.
* Authentication: user/password (``users_file`` is the listener's dictionary, one
  ``user:password`` per line; ``username`` + ``password`` / ``password_file`` are what this
  node presents when it connects) and/or TLS (``tls/...`` endpoints; ``tls_enable_mtls`` makes
  both sides present certificates, and the peer's certificate common name identifies it).
* Access control (``access_control``, on by default): zenoh's ACL with default *deny*.
  Everyone may subscribe to the telemetry keys and receive them, and put on ``depth_key``; only
  links authenticated as one of ``command_users`` (user/password) or ``command_cert_names``
  (mTLS common name) may put on ``tacflight/*/cmd/**``, and only they even see the daemon's
  command subscription. Anything else (other keys, the admin space) is denied. A peer's
  identity is that of the link it arrived on: with user/password that is known only on links
  the *other* side opened to this node, so a ground station that wants to command must connect
  to the daemon (not the other way round, and not through a third node).
* The password never appears in a repr or a log line. ``zenoh.Config`` objects do contain it
  (their ``str()`` shows it): never log them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import re
import stat
import struct
import threading
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tacflight.mapping.grid import VoxelGrid
from tacflight.mapping.voxel_map import OCCUPIED, UNEXPLORED
from tacflight.messages import VehicleState, quat_to_euler
from tacflight.params import check_positive
from tacflight.wire import DepthFrameMessage, decode_depth_frame

log = logging.getLogger(__name__)

KEY_PREFIX = "tacflight"
"""The first segment of every tacflight key."""

PAYLOAD_VERSION = 1
"""The ``"v"`` of every JSON payload this module writes, and the only one it reads."""

TELEMETRY_TOPICS = ("state", "phase", "coverage", "goal", "path", "trajectory", "map", "health")
"""The telemetry topics under ``tacflight/<id>/``."""

JSON_TOPICS = tuple(t for t in TELEMETRY_TOPICS if t != "map")
"""The telemetry topics whose payload is JSON (``map`` is binary)."""

ALIVE_TOPIC = "alive"
"""The liveliness token's topic: ``tacflight/<id>/alive``."""

CMD_TOPIC = "cmd"
"""The command topic: ``tacflight/<id>/cmd``."""

COMMANDS = ("start", "pause", "resume", "return", "land")
"""The mission commands a ground station may send."""

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where the daemon connects by default: the SITL's zenoh endpoint."""

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
"""Where the daemon listens by default, for the ground station (loopback only)."""

DEFAULT_DEPTH_KEY = f"{KEY_PREFIX}/sitl/camera/depth"
"""The depth frames' key by default: the SITL's (vehicle id ``sitl``)."""

MAX_COMMAND_BYTES = 4096
"""A command payload longer than this is invalid."""

_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|serial|vsock)/\S+$")
_MODES = ("peer", "client")


def check_key_segment(name: str, value: str) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is one zenoh key segment: non-empty,
    without ``/ * $ ? #`` or whitespace (as ``SitlConfig.vehicle_id``)."""
    if not isinstance(value, str) or not value or any(
            c in value for c in "/*$?#") or any(c.isspace() for c in value):
        raise ValueError(f"{name} must be a non-empty key segment without / * $ ? # or spaces, "
                         f"got {value!r}")


def vehicle_key(vehicle_id: str, topic: str) -> str:
    """The key ``tacflight/<vehicle_id>/<topic>``; ``vehicle_id`` may be ``*`` (every vehicle)."""
    if vehicle_id != "*":
        check_key_segment("vehicle_id", vehicle_id)
    return f"{KEY_PREFIX}/{vehicle_id}/{topic}"


def split_vehicle_key(key: str) -> tuple[str, str] | None:
    """``(vehicle_id, topic)`` of a key ``tacflight/<id>/<topic...>``, or ``None`` for a key
    outside that pattern. ``topic`` may contain ``/`` (``camera/depth``)."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != KEY_PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


# ------------------------------------------------------------------------------------------
# Parameters and the session's configuration
# ------------------------------------------------------------------------------------------


def _check_endpoints(name: str, endpoints: tuple[str, ...]) -> None:
    if not isinstance(endpoints, tuple | list):
        raise ValueError(f"{name} must be a list of endpoints, got {endpoints!r}")
    for i, ep in enumerate(endpoints):
        if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
            raise ValueError(f"{name}[{i}] must be a zenoh endpoint like tcp/127.0.0.1:7447 "
                             f"(tcp, udp, tls, quic, ws, unixsock-stream), got {ep!r}")


def _check_names(name: str, names: tuple[str, ...]) -> None:
    if not isinstance(names, tuple | list):
        raise ValueError(f"{name} must be a list of names, got {names!r}")
    for i, n in enumerate(names):
        if not isinstance(n, str) or not n or any(c.isspace() for c in n) or ":" in n:
            raise ValueError(f"{name}[{i}] must be a non-empty name without spaces or ':', "
                             f"got {n!r}")


def _check_optional_path(name: str, value: str | None) -> None:
    if value is not None and (not isinstance(value, str) or not value.strip()):
        raise ValueError(f"{name} must be a file path or unset, got {value!r}")


@dataclass(frozen=True)
class ZenohParams:
    """The zenoh session of the daemon (or of the ground station). ``ValueError`` names a bad
    field as ``zenoh.<field>``. File paths are checked when the session's config is built
    (:func:`zenoh_config`). The module docstring describes the security model."""

    mode: str = "peer"
    """"peer" (default: no router needed; peers talk directly) or "client" (through a
    router or a peer that routes for it; a client cannot listen)."""
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    """Endpoints this node listens on, e.g. ``tcp/127.0.0.1:7448``. Default
    ``[tcp/127.0.0.1:7448]``: loopback only, where the ground station connects to the daemon
    (zenoh peers do not relay between peers, so the ground must reach the daemon directly).
    Empty: listen nowhere (zenoh's own default would be every interface)."""
    connect: tuple[str, ...] = (DEFAULT_CONNECT,)
    """Endpoints this node connects to. Default ``[tcp/127.0.0.1:7447]``, where the SITL
    listens. An endpoint that is not up is retried in the background (see
    ``connect_required``)."""
    connect_required: bool = False
    """If true, opening the session fails unless every ``connect`` endpoint is reached and
    accepts this node's credentials within ``connect_timeout_s`` (the ground station); if
    false (default, the daemon) zenoh keeps retrying in the background."""
    connect_timeout_s: float = 5.0
    """How long [s] ``connect_required`` waits. > 0. Default 5."""
    multicast_scouting: bool = False
    """Discover peers by UDP multicast on the LAN. Default false (nothing leaves the given
    endpoints)."""
    gossip_scouting: bool = False
    """Learn about (and connect to) the peers of the peers one is connected to. Default false:
    a session connects to its own endpoints only."""
    username: str | None = None
    """User name this node presents when it connects (user/password authentication); needs
    ``password`` or ``password_file``. Only for listeners that check passwords: a listener
    without a ``users_file`` refuses a connection that presents one."""
    password: str | None = field(default=None, repr=False)
    """The password for ``username`` (never logged, not in the repr). Prefer ``password_file``
    in config files."""
    password_file: str | None = None
    """A file holding the password for ``username`` (trailing newline ignored)."""
    users_file: str | None = None
    """The listener's user/password dictionary (zenoh's ``usrpwd/dictionary_file``): one
    ``user:password`` per line (blank lines allowed; no comments, zenoh rejects the whole
    file: checked here with the line number). When set, every link opened to this node must
    authenticate as one of its users. Keep it readable by the service user only."""
    tls_root_ca: str | None = None
    """PEM file of the CA that signs the peers' certificates (needed to connect to a
    ``tls/`` endpoint, and to check client certificates with mTLS)."""
    tls_certificate: str | None = None
    """PEM certificate this node presents: on its ``tls/`` listeners, and when it connects
    with ``tls_enable_mtls``. Its common name identifies this node to the other side."""
    tls_private_key: str | None = None
    """PEM private key of ``tls_certificate``."""
    tls_enable_mtls: bool = False
    """Mutual TLS: a listener requires (and checks) a client certificate; a connector
    presents ``tls_certificate``. Default false."""
    access_control: bool = True
    """Enable the access-control rules of the module docstring (default-deny, commands only
    from ``command_users`` / ``command_cert_names``). Default true; the ground station's own
    session sets false."""
    command_users: tuple[str, ...] = ()
    """User names (authenticated with ``users_file``) allowed to put on the command keys.
    Default empty: no one may command over zenoh."""
    command_cert_names: tuple[str, ...] = ()
    """Certificate common names (authenticated with mTLS) allowed to put on the command keys.
    Default empty."""
    depth_key: str = DEFAULT_DEPTH_KEY
    """Key of the depth frames the daemon subscribes to. Default
    ``tacflight/sitl/camera/depth`` (the SITL's). Must not overlap the command keys."""

    def __post_init__(self) -> None:
        p = "zenoh"
        if self.mode not in _MODES:
            raise ValueError(f"{p}.mode must be one of {', '.join(_MODES)}, got {self.mode!r}")
        _check_endpoints(f"{p}.listen", self.listen)
        _check_endpoints(f"{p}.connect", self.connect)
        if self.mode == "client" and self.listen:
            raise ValueError(f"{p}.listen must be empty in client mode (a client cannot "
                             f"listen), got {list(self.listen)!r}")
        if self.mode == "client" and not self.connect:
            raise ValueError(f"{p}.connect must name at least one endpoint in client mode")
        check_positive(f"{p}.connect_timeout_s", self.connect_timeout_s)
        for name in ("connect_required", "multicast_scouting", "gossip_scouting",
                     "tls_enable_mtls", "access_control"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{p}.{name} must be true or false, got "
                                 f"{getattr(self, name)!r}")
        if self.username is not None:
            if not isinstance(self.username, str) or not self.username or any(
                    c.isspace() or c == ":" for c in self.username):
                raise ValueError(f"{p}.username must be a non-empty name without spaces or "
                                 f"':', got {self.username!r}")
            if (self.password is None) == (self.password_file is None):
                raise ValueError(f"{p}.username needs exactly one of {p}.password and "
                                 f"{p}.password_file")
        elif self.password is not None or self.password_file is not None:
            raise ValueError(f"{p}.password and {p}.password_file need {p}.username")
        if self.password is not None and (not isinstance(self.password, str)
                                          or not self.password):
            raise ValueError(f"{p}.password must be a non-empty string (the value is not "
                             f"shown)")
        for name in ("password_file", "users_file", "tls_root_ca", "tls_certificate",
                     "tls_private_key"):
            _check_optional_path(f"{p}.{name}", getattr(self, name))
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError(f"{p}.tls_certificate and {p}.tls_private_key go together")
        if any(ep.startswith("tls/") for ep in self.listen) and self.tls_certificate is None:
            raise ValueError(f"{p}.listen has a tls/ endpoint: set {p}.tls_certificate and "
                             f"{p}.tls_private_key")
        if any(ep.startswith("tls/") for ep in self.connect) and self.tls_root_ca is None:
            raise ValueError(f"{p}.connect has a tls/ endpoint: set {p}.tls_root_ca")
        if self.tls_enable_mtls and (self.tls_certificate is None or self.tls_root_ca is None):
            raise ValueError(f"{p}.tls_enable_mtls needs {p}.tls_certificate, "
                             f"{p}.tls_private_key and {p}.tls_root_ca")
        _check_names(f"{p}.command_users", self.command_users)
        _check_names(f"{p}.command_cert_names", self.command_cert_names)
        _check_depth_key(f"{p}.depth_key", self.depth_key)

    @property
    def authenticates_peers(self) -> bool:
        """Whether links to this node carry an identity an ACL subject can match."""
        return self.users_file is not None or self.tls_enable_mtls


def _check_depth_key(name: str, key: str) -> None:
    import zenoh

    try:
        ke = zenoh.KeyExpr(key)
    except Exception as exc:  # zenoh.ZError; also TypeError for a non-string
        raise ValueError(f"{name} must be a valid zenoh key expression, got {key!r}: "
                         f"{_zenoh_reason(exc)}") from None
    if ke.intersects(zenoh.KeyExpr(vehicle_key("*", f"{CMD_TOPIC}/**"))):
        raise ValueError(f"{name} must not overlap the command keys tacflight/*/cmd/**, got "
                         f"{key!r}")


def _zenoh_reason(exc: BaseException) -> str:
    """A zenoh error's message without the Rust source location it ends with."""
    return str(exc).split(" at /", 1)[0].strip()


def _read_password(params: ZenohParams) -> str | None:
    if params.password is not None:
        return params.password
    if params.password_file is None:
        return None
    try:
        text = Path(params.password_file).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"zenoh.password_file {params.password_file!r} cannot be read: "
                         f"{exc.strerror}") from None
    password = text.rstrip("\r\n")
    if not password:
        raise ValueError(f"zenoh.password_file {params.password_file!r} is empty")
    return password


def _existing_file(name: str, value: str | None) -> str | None:
    if value is None:
        return None
    path = Path(value)
    if not path.is_file():
        raise ValueError(f"{name} {value!r} is not a file")
    return str(path.resolve())


def _check_users_file(path: str) -> None:
    """zenoh's dictionary format: one ``user:password`` per line, blank lines allowed, no
    comments (zenoh refuses the whole file otherwise). Lines are never shown (passwords)."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"zenoh.users_file {path!r} cannot be read: {exc}") from None
    users = 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user.strip() or not password.strip():
            raise ValueError(f"zenoh.users_file {path!r} line {number} is not user:password "
                             f"(zenoh allows no comments; the line is not shown)")
        users += 1
    if users == 0:
        raise ValueError(f"zenoh.users_file {path!r} lists no user")


def _warn_if_readable_by_others(name: str, path: str) -> None:
    with contextlib.suppress(OSError):
        if os.stat(path).st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            log.warning("%s %s is readable by other users: chmod 600 it", name, path)


def access_control_config(params: ZenohParams) -> dict[str, Any] | None:
    """The ``access_control`` section of the session's config, or ``None`` when
    ``params.access_control`` is false.

    Default permission deny; rules (allow):

    * ``telemetry`` (everyone): egress ``put`` and ingress ``declare_subscriber`` on
      ``tacflight/*/<topic>`` for every telemetry topic;
    * ``depth`` (everyone): ingress ``put`` and egress ``declare_subscriber`` on ``depth_key``;
    * ``presence`` (everyone): the liveliness messages on ``tacflight/*/alive``;
    * ``command`` (``command_users``, ``command_cert_names``): ingress ``put`` and egress
      ``declare_subscriber`` on ``tacflight/*/cmd/**``.

    A link matches subject ``anyone`` always, and ``commanders-*`` when authenticated as one
    of the listed names; zenoh allows a message when any subject of its link allows it.
    """
    if not params.access_control:
        return None
    telemetry_keys = [vehicle_key("*", t) for t in TELEMETRY_TOPICS]
    cmd_keys = [vehicle_key("*", f"{CMD_TOPIC}/**")]
    rules: list[dict[str, Any]] = [
        {"id": "telemetry-out", "permission": "allow", "flows": ["egress"],
         "messages": ["put"], "key_exprs": telemetry_keys},
        {"id": "telemetry-subscribe", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": telemetry_keys},
        {"id": "depth-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["put"], "key_exprs": [params.depth_key]},
        {"id": "depth-subscribe", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": [params.depth_key]},
        {"id": "presence", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
         "key_exprs": [vehicle_key("*", ALIVE_TOPIC)]},
        {"id": "command-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["put"], "key_exprs": cmd_keys},
        {"id": "command-subscribe", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": cmd_keys},
    ]
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    policies: list[dict[str, Any]] = [
        {"id": "open", "subjects": ["anyone"],
         "rules": ["telemetry-out", "telemetry-subscribe", "depth-in", "depth-subscribe",
                   "presence"]}]
    commanders = []
    if params.command_users:
        subjects.append({"id": "commanders-users", "usernames": list(params.command_users)})
        commanders.append("commanders-users")
    if params.command_cert_names:
        subjects.append({"id": "commanders-certs",
                         "cert_common_names": list(params.command_cert_names)})
        commanders.append("commanders-certs")
    if commanders:
        policies.append({"id": "command", "subjects": commanders,
                         "rules": ["command-in", "command-subscribe"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def zenoh_config_entries(params: ZenohParams) -> dict[str, Any]:
    """The zenoh config as ``{json5 path: value}`` (what :func:`zenoh_config` inserts).

    Reads ``password_file`` and checks that the configured files exist (``ValueError`` naming
    the field). Contains the password: never log it.
    """
    entries: dict[str, Any] = {
        "mode": params.mode,
        "listen/endpoints": list(params.listen),
        "connect/endpoints": list(params.connect),
        "scouting/multicast/enabled": params.multicast_scouting,
        "scouting/gossip/enabled": params.gossip_scouting,
    }
    if params.connect_required:
        entries["connect/exit_on_failure"] = True
        entries["connect/timeout_ms"] = max(1, round(params.connect_timeout_s * 1000))
    password = _read_password(params)
    if params.username is not None:
        entries["transport/auth/usrpwd/user"] = params.username
        entries["transport/auth/usrpwd/password"] = password
    users_file = _existing_file("zenoh.users_file", params.users_file)
    if users_file is not None:
        _check_users_file(users_file)
        _warn_if_readable_by_others("zenoh.users_file", users_file)
        entries["transport/auth/usrpwd/dictionary_file"] = users_file
    tls = "transport/link/tls"
    root_ca = _existing_file("zenoh.tls_root_ca", params.tls_root_ca)
    cert = _existing_file("zenoh.tls_certificate", params.tls_certificate)
    key = _existing_file("zenoh.tls_private_key", params.tls_private_key)
    if root_ca is not None:
        entries[f"{tls}/root_ca_certificate"] = root_ca
    if cert is not None and key is not None:
        _warn_if_readable_by_others("zenoh.tls_private_key", key)
        entries[f"{tls}/listen_certificate"] = cert
        entries[f"{tls}/listen_private_key"] = key
        if params.tls_enable_mtls:
            entries[f"{tls}/connect_certificate"] = cert
            entries[f"{tls}/connect_private_key"] = key
    if params.tls_enable_mtls:
        entries[f"{tls}/enable_mtls"] = True
    acl = access_control_config(params)
    if acl is not None:
        entries["access_control"] = acl
    return entries


def zenoh_config(params: ZenohParams) -> Any:
    """The ``zenoh.Config`` of ``params`` (JSON5 paths of :func:`zenoh_config_entries`).
    ``ValueError`` naming the field for a missing file; never log the result (it holds the
    password)."""
    import zenoh

    cfg = zenoh.Config()
    for key, value in zenoh_config_entries(params).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def describe(params: ZenohParams) -> str:
    """One line about the session for the logs (no secrets)."""
    auth = []
    if params.username is not None:
        auth.append(f"user {params.username}")
    if params.users_file is not None:
        auth.append("password dictionary")
    if params.tls_enable_mtls:
        auth.append("mTLS")
    elif params.tls_certificate is not None or params.tls_root_ca is not None:
        auth.append("TLS")
    if params.access_control:
        who = list(params.command_users) + [f"cn={n}" for n in params.command_cert_names]
        acl = f"commands from {', '.join(who)}" if who else "commands from no one"
        if who and not params.authenticates_peers:
            acl += " (but no users_file or mTLS: no one can authenticate)"
    else:
        acl = "off"
    return (f"zenoh {params.mode}: listen {list(params.listen) or 'nowhere'}, connect "
            f"{list(params.connect) or 'nothing'}, multicast scouting "
            f"{'on' if params.multicast_scouting else 'off'}, auth "
            f"{', '.join(auth) or 'none'}, access control: {acl}")


def open_session(params: ZenohParams) -> Any:
    """Open a zenoh session with ``params``; returns the ``zenoh.Session``.

    Blocks for up to about half a second (and up to ``connect_timeout_s`` with
    ``connect_required``): from the event loop, prefer :func:`open_session_async`. Raises
    ``ValueError`` for a bad config (naming the field) and ``ConnectionError`` when zenoh
    refuses to open (an endpoint in use, or with ``connect_required`` an endpoint that is
    down or refuses the credentials).
    """
    import zenoh

    cfg = zenoh_config(params)
    log.info("%s", describe(params))
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ConnectionError(f"zenoh session could not be opened: {_zenoh_reason(exc)}"
                              ) from None


async def open_session_async(params: ZenohParams) -> Any:
    """:func:`open_session` on a worker thread (the event loop keeps running)."""
    return await asyncio.get_running_loop().run_in_executor(None, open_session, params)


def declare_alive_token(session: Any, vehicle_id: str) -> Any:
    """Declare the liveliness token ``tacflight/<vehicle_id>/alive`` (the ground station lists
    vehicles by it); ``undeclare()`` it, or close the session, to disappear."""
    return session.liveliness().declare_token(vehicle_key(vehicle_id, ALIVE_TOPIC))


# ------------------------------------------------------------------------------------------
# Map updates: binary, versioned
# ------------------------------------------------------------------------------------------

MAP_MAGIC = b"TFMU"
"""The first four bytes of every map-update message."""

MAP_VERSION = 1
"""The map-update version this module writes and the only one it reads."""

MAP_FLAG_KEYFRAME = 0x1
"""Flag bit: the update lists every explored voxel; the reader replaces its map with it."""

_MAP_HEADER = struct.Struct("<4sHHIIdIII3ddIII")
MAP_HEADER_SIZE = _MAP_HEADER.size
"""Size of the version-1 map-update header [bytes] (80)."""
_MAP_CRC_OFFSET = MAP_HEADER_SIZE - 4

MAX_MAP_VOXELS = 2**31 - 1
"""Largest grid a map update may describe (as :class:`~tacflight.mapping.VoxelMap`)."""

MAX_UPDATE_VOXELS = 2**25
"""Most voxels one map update may list (bounds what a decoder inflates: 5 bytes each)."""


@dataclass(frozen=True)
class MapUpdateMessage:
    """A set of voxel states of a map, as sent on ``tacflight/<id>/map``.

    ``indices``: (K,) int64 flat C-order voxel indices into a grid of ``shape`` (nx, ny, nz),
    strictly increasing. ``states``: (K,) uint8, the new state of each (0 unexplored, 1 free,
    2 occupied, as :mod:`tacflight.mapping.voxel_map`). ``origin_m`` (3,) ENU [m], the grid's
    minimum corner; ``voxel_size_m`` [m]. ``keyframe``: the update holds every explored
    voxel (a reader replaces its map) instead of only the changed ones. ``sequence``: the
    publisher's counter (wraps at 2^32). ``stamp_s``: vehicle-clock time [s] (NaN unknown).

    Version-1 layout (little-endian; an 80-byte header, then a zlib-compressed body)::

        offset size type     field
           0    4  bytes    magic b"TFMU"
           4    2  uint16   version (1)
           6    2  uint16   header_size (80; a reader skips bytes up to it)
           8    4  uint32   sequence
          12    4  uint32   flags: bit 0 keyframe; other bits reserved (0, ignored)
          16    8  float64  stamp_s [s, vehicle clock], NaN if unknown
          24   12  uint32   nx, ny, nz
          36   24  float64  origin (x, y, z) [m] ENU
          60    8  float64  voxel_size_m [m]
          68    4  uint32   count K
          72    4  uint32   body_size [bytes] (compressed)
          76    4  uint32   crc32: zlib.crc32 of header bytes 0..75, then of the body
          80    -  body     zlib(K uint32 index deltas (the first is the index itself) ++
                            K uint8 states)
    """

    shape: tuple[int, int, int]
    origin_m: tuple[float, float, float]
    voxel_size_m: float
    indices: np.ndarray
    states: np.ndarray
    keyframe: bool = False
    sequence: int = 0
    stamp_s: float = math.nan

    @property
    def n_voxels(self) -> int:
        """Voxels in the grid."""
        return int(self.shape[0]) * int(self.shape[1]) * int(self.shape[2])


def encode_map_update(grid: VoxelGrid, indices: np.ndarray, states: np.ndarray, *,
                      keyframe: bool = False, sequence: int = 0,
                      stamp_s: float | None = None, level: int = 1) -> bytes:
    """Serialize voxel states as a version-1 map update (:class:`MapUpdateMessage`).

    ``grid``: the map's :class:`~tacflight.mapping.grid.VoxelGrid`. ``indices`` (K,): flat
    C-order voxel indices (any order; duplicates keep the last state). ``states`` (K,): their
    states in {0, 1, 2}. ``keyframe``: the update lists every explored voxel. ``stamp_s``:
    vehicle time [s] or ``None``. ``level``: zlib level (1, fast: sorted index deltas and
    states compress well anyway). ``ValueError`` for an index outside
    the grid, a bad state or shape mismatch.
    """
    idx = np.asarray(indices).reshape(-1)
    st = np.asarray(states).reshape(-1)
    if idx.shape != st.shape:
        raise ValueError(f"map update: {idx.size} indices but {st.size} states")
    n = grid.n_voxels
    if n > MAX_MAP_VOXELS or any(s < 1 for s in grid.shape):
        raise ValueError(f"map update: grid shape {grid.shape} is not representable")
    if idx.size:
        if not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"map update: indices must be integers, got {idx.dtype}")
        if int(idx.min()) < 0 or int(idx.max()) >= n:
            raise ValueError(f"map update: indices must lie in [0, {n}), got "
                             f"[{int(idx.min())}, {int(idx.max())}]")
        if int(st.min()) < 0 or int(st.max()) > OCCUPIED or (
                not np.issubdtype(st.dtype, np.integer) and not np.all(st == np.round(st))):
            raise ValueError("map update: states must be 0 (unexplored), 1 (free) or 2 "
                             "(occupied)")
    idx_sorted = idx.astype(np.int64, copy=False)
    st_sorted = st.astype(np.uint8, copy=False)
    if idx_sorted.size > 1 and np.any(idx_sorted[1:] <= idx_sorted[:-1]):
        # Sort; a repeated index keeps its last state.
        order = np.argsort(idx_sorted, kind="stable")
        idx_sorted, st_sorted = idx_sorted[order], st_sorted[order]
        last = np.ones(idx_sorted.size, dtype=bool)
        last[:-1] = idx_sorted[1:] != idx_sorted[:-1]
        idx_sorted, st_sorted = idx_sorted[last], st_sorted[last]
    deltas = np.diff(idx_sorted, prepend=0).astype("<u4")
    body = zlib.compress(deltas.tobytes() + st_sorted.tobytes(), level)
    stamp = math.nan if stamp_s is None else float(stamp_s)
    origin = tuple(float(v) for v in grid.origin_m)
    header = _MAP_HEADER.pack(
        MAP_MAGIC, MAP_VERSION, MAP_HEADER_SIZE, int(sequence) % 2**32,
        MAP_FLAG_KEYFRAME if keyframe else 0, stamp, *(int(s) for s in grid.shape), *origin,
        float(grid.voxel_size_m), int(idx_sorted.size), len(body), 0)
    crc = zlib.crc32(body, zlib.crc32(header[:_MAP_CRC_OFFSET]))
    return header[:_MAP_CRC_OFFSET] + struct.pack("<I", crc) + body


def encode_map_keyframe(grid: VoxelGrid, state: np.ndarray, **kwargs: Any) -> bytes:
    """A keyframe map update of a whole state grid ``state`` (nx, ny, nz) uint8 (every explored
    voxel); ``kwargs`` as :func:`encode_map_update`."""
    flat = np.asarray(state).reshape(-1)
    if flat.size != grid.n_voxels:
        raise ValueError(f"map keyframe: state has {flat.size} voxels, the grid {grid.n_voxels}")
    idx = np.flatnonzero(flat != UNEXPLORED)
    return encode_map_update(grid, idx, flat[idx], keyframe=True, **kwargs)


def decode_map_update(data: bytes | bytearray | memoryview) -> MapUpdateMessage:
    """Parse a map update (:class:`MapUpdateMessage`). ``ValueError`` with the reason for
    anything that is not a well-formed version-1 update: short, wrong magic, unknown version,
    sizes that do not add up, a CRC mismatch (header or body), a body that does not
    decompress to exactly K entries, indices outside the grid or not increasing, unknown
    states, a bad geometry, a grid or update larger than :data:`MAX_MAP_VOXELS` /
    :data:`MAX_UPDATE_VOXELS`."""
    buf = bytes(data)
    if len(buf) < 6:
        raise ValueError(f"map update truncated: {len(buf)} bytes")
    magic, version = struct.unpack_from("<4sH", buf, 0)
    if magic != MAP_MAGIC:
        raise ValueError(f"not a map update: magic {magic!r}, expected {MAP_MAGIC!r}")
    if version != MAP_VERSION:
        raise ValueError(f"unsupported map-update version {version} (this decoder reads "
                         f"version {MAP_VERSION})")
    if len(buf) < MAP_HEADER_SIZE:
        raise ValueError(f"map update truncated: {len(buf)} bytes, the header needs "
                         f"{MAP_HEADER_SIZE}")
    (_, _, header_size, sequence, flags, stamp, nx, ny, nz, ox, oy, oz, size, count,
     body_size, crc) = _MAP_HEADER.unpack_from(buf, 0)
    if header_size < MAP_HEADER_SIZE or len(buf) != header_size + body_size:
        raise ValueError(f"map update is {len(buf)} bytes, header_size {header_size} + "
                         f"body_size {body_size} say otherwise (truncated or padded)")
    if min(nx, ny, nz) < 1:
        raise ValueError(f"map update grid shape ({nx}, {ny}, {nz}) is empty")
    n = nx * ny * nz
    if not (all(math.isfinite(v) for v in (ox, oy, oz)) and math.isfinite(size)
            and size > 0):
        raise ValueError("map update geometry is not finite (origin, voxel size)")
    if n > MAX_MAP_VOXELS:
        raise ValueError(f"map update grid has {n} voxels (at most {MAX_MAP_VOXELS})")
    if count > min(n, MAX_UPDATE_VOXELS):
        raise ValueError(f"map update lists {count} voxels (the grid has {n}, an update at "
                         f"most {MAX_UPDATE_VOXELS})")
    body = buf[header_size:]
    if zlib.crc32(body, zlib.crc32(buf[:_MAP_CRC_OFFSET])) != crc:
        raise ValueError("map update CRC mismatch (corrupted)")
    expected = 5 * count
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(body, expected + 1)
    except zlib.error as exc:
        raise ValueError(f"map update body does not decompress: {exc}") from None
    if len(raw) != expected or not inflater.eof or inflater.unused_data:
        raise ValueError(f"map update body does not hold exactly {count} voxels "
                         f"({expected} bytes)")
    deltas = np.frombuffer(raw, dtype="<u4", count=count).astype(np.int64)
    states = np.frombuffer(raw, dtype=np.uint8, offset=4 * count).copy()
    if count and np.any(deltas[1:] == 0):
        raise ValueError("map update indices are not strictly increasing")
    indices = np.cumsum(deltas)
    if count and int(indices[-1]) >= n:
        raise ValueError(f"map update index {int(indices[-1])} lies outside the grid ({n})")
    if count and int(states.max()) > OCCUPIED:
        raise ValueError("map update holds an unknown voxel state")
    return MapUpdateMessage(shape=(int(nx), int(ny), int(nz)), origin_m=(ox, oy, oz),
                            voxel_size_m=float(size), indices=indices, states=states,
                            keyframe=bool(flags & MAP_FLAG_KEYFRAME), sequence=int(sequence),
                            stamp_s=float(stamp))


# ------------------------------------------------------------------------------------------
# JSON payloads
# ------------------------------------------------------------------------------------------


def _num(value: Any, ndigits: int | None = None) -> float | None:
    v = float(value)
    if not math.isfinite(v):
        return None
    return round(v, ndigits) if ndigits is not None else v


def _vec3(value: Any, ndigits: int = 4) -> list[float | None]:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size != 3:
        raise ValueError(f"expected 3 numbers, got {arr.size}")
    return [_num(v, ndigits) for v in arr]


def _points(value: Any, ndigits: int = 3) -> list[list[float | None]]:
    arr = np.asarray(value, dtype=float)
    if arr.size == 0:
        return []
    arr = arr.reshape(-1, 3)
    return [[_num(v, ndigits) for v in row] for row in arr]


def _jsonable(value: Any, depth: int = 0) -> Any:
    """Numbers (numpy too), strings, booleans, None, and nested mappings / sequences of them;
    non-finite floats become None."""
    if depth > 8:
        raise ValueError("health counters nest too deeply")
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return _num(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, depth + 1) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return [_jsonable(v, depth + 1) for v in value.tolist()]
    if isinstance(value, list | tuple):
        return [_jsonable(v, depth + 1) for v in value]
    if hasattr(value, "value") and isinstance(value.value, str | int):  # an Enum
        return value.value
    return str(value)


def _dumps(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _is_num(v: Any) -> bool:
    return v is None or (isinstance(v, int | float) and not isinstance(v, bool))


def _is_vec3(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(_is_num(x) for x in v)


def _is_points(v: Any) -> bool:
    return isinstance(v, list) and all(_is_vec3(p) for p in v)


_TOPIC_FIELDS: dict[str, dict[str, Callable[[Any], bool]]] = {
    "state": {"position_enu_m": _is_vec3, "vel_enu_m_s": _is_vec3, "yaw_rad": _is_num},
    "phase": {"phase": lambda v: isinstance(v, str) and bool(v),
              "detail": lambda v: v is None or isinstance(v, str)},
    "coverage": {"explored_voxels": lambda v: isinstance(v, int) and not isinstance(v, bool),
                 "map_voxels": lambda v: isinstance(v, int) and not isinstance(v, bool),
                 "fraction": _is_num},
    "goal": {"goal_enu_m": lambda v: v is None or _is_vec3(v)},
    "path": {"waypoints_enu_m": lambda v: v is None or _is_points(v)},
    "trajectory": {"positions_enu_m": _is_points, "dt_s": _is_num},
    "health": {"counters": lambda v: isinstance(v, dict)},
}


def decode_telemetry(topic: str, payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Parse a JSON telemetry payload of ``topic`` (one of :data:`JSON_TOPICS`); returns the
    object. ``ValueError`` for anything else: not UTF-8 JSON, not an object, ``"v"`` not 1, a
    required field missing or of the wrong type.

    Fields (besides ``v``, ``vehicle``, ``time_s``): ``state``: ``position_enu_m`` [m],
    ``vel_enu_m_s`` [m/s] (3 numbers each), ``yaw_rad`` (0 along +x, CCW). ``phase``:
    ``phase``, ``detail`` (str or null). ``coverage``: ``explored_voxels``, ``map_voxels``
    (integers), ``fraction`` of the map explored, optional ``occupied_voxels``,
    ``explored_volume_m3``. ``goal``: ``goal_enu_m`` (3 numbers or null). ``path``:
    ``waypoints_enu_m`` ((N, 3) or null). ``trajectory``: ``positions_enu_m`` (N, 3),
    ``dt_s`` (sample spacing [s] or null). ``health``: ``counters`` (an object).
    """
    fields = _TOPIC_FIELDS.get(topic)
    if fields is None:
        raise ValueError(f"{topic!r} is not a JSON telemetry topic")
    try:
        obj = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{topic} payload is not UTF-8 JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{topic} payload is not a JSON object")
    if obj.get("v") != PAYLOAD_VERSION:
        raise ValueError(f"{topic} payload version {obj.get('v')!r} is not "
                         f"{PAYLOAD_VERSION}")
    if not _is_num(obj.get("time_s")):
        raise ValueError(f"{topic} payload time_s must be a number or null")
    for name, ok in fields.items():
        if name not in obj or not ok(obj[name]):
            raise ValueError(f"{topic} payload field {name!r} is missing or malformed")
    return obj


# ------------------------------------------------------------------------------------------
# Telemetry out
# ------------------------------------------------------------------------------------------


class TelemetryPublisher:
    """Publishes the daemon's telemetry under ``tacflight/<vehicle_id>/...`` (module
    docstring). One zenoh publisher per topic, declared here; every ``publish_*`` is cheap
    (a JSON encode and a non-blocking put with congestion control DROP: a slow link loses
    samples, it never stalls the caller), returns whether the put went out, and never raises
    for a zenoh failure (counted in ``errors``). Bad arguments raise ``ValueError``.

    ``counters``: samples published per topic, and ``errors``.
    """

    def __init__(self, session: Any, vehicle_id: str) -> None:
        import zenoh

        check_key_segment("vehicle_id", vehicle_id)
        self.vehicle_id = vehicle_id
        self._session = session
        self._publishers: dict[str, Any] = {}
        for topic in TELEMETRY_TOPICS:
            encoding = (zenoh.Encoding.APPLICATION_OCTET_STREAM if topic == "map"
                        else zenoh.Encoding.APPLICATION_JSON)
            priority = zenoh.Priority.DATA_LOW if topic == "map" else zenoh.Priority.DATA
            self._publishers[topic] = session.declare_publisher(
                vehicle_key(vehicle_id, topic), encoding=encoding,
                congestion_control=zenoh.CongestionControl.DROP, priority=priority)
        self.counters: dict[str, int] = dict.fromkeys(TELEMETRY_TOPICS, 0)
        self.counters["errors"] = 0
        self._map_sequence = 0
        self._closed = False

    def as_dict(self) -> dict[str, int]:
        """The counters (a copy)."""
        return dict(self.counters)

    def _put(self, topic: str, payload: bytes) -> bool:
        if self._closed:
            return False
        try:
            self._publishers[topic].put(payload)
        except Exception as exc:  # zenoh.ZError: a closed session; never into the caller
            self.counters["errors"] += 1
            if self.counters["errors"] == 1 or self.counters["errors"] % 100 == 0:
                log.warning("telemetry %s not published (%d errors so far): %s", topic,
                            self.counters["errors"], exc)
            return False
        self.counters[topic] += 1
        return True

    def _json(self, topic: str, time_s: float | None, body: Mapping[str, Any]) -> bool:
        obj = {"v": PAYLOAD_VERSION, "vehicle": self.vehicle_id,
               "time_s": None if time_s is None else _num(time_s, 6), **body}
        return self._put(topic, _dumps(obj))

    def publish_state(self, state: VehicleState) -> bool:
        """``state``: position [m] and velocity [m/s] ENU, yaw [rad] from the quaternion, and
        ``time_s``, the state's vehicle-clock time [s]."""
        yaw = quat_to_euler(np.asarray(state.quat_wxyz, dtype=float))[2]
        return self._json("state", state.time_s, {
            "position_enu_m": _vec3(state.position_enu_m),
            "vel_enu_m_s": _vec3(state.vel_enu_m_s),
            "yaw_rad": _num(yaw, 5)})

    def publish_phase(self, phase: str, detail: str | None = None, *,
                      time_s: float | None = None) -> bool:
        """``phase``: the mission phase's name; ``detail``: why (a failsafe), or ``None``."""
        if not isinstance(phase, str) or not phase:
            raise ValueError(f"phase must be a non-empty string, got {phase!r}")
        return self._json("phase", time_s, {
            "phase": phase, "detail": None if detail in (None, "") else str(detail)})

    def publish_coverage(self, coverage: Mapping[str, Any], *,
                         time_s: float | None = None) -> bool:
        """``coverage``: ``explored_voxels`` and ``map_voxels`` (integers, required),
        ``fraction`` (computed when absent), and any further numbers (e.g.
        ``occupied_voxels``, ``explored_volume_m3``), passed through."""
        try:
            explored = int(coverage["explored_voxels"])
            total = int(coverage["map_voxels"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"coverage needs integer explored_voxels and map_voxels: "
                             f"{exc}") from None
        body = {str(k): _jsonable(v) for k, v in coverage.items()}
        body["explored_voxels"], body["map_voxels"] = explored, total
        body["fraction"] = _num(coverage.get("fraction", explored / max(1, total)), 6)
        return self._json("coverage", time_s, body)

    def publish_goal(self, goal_enu_m: Any, *, time_s: float | None = None) -> bool:
        """``goal_enu_m``: (3,) ENU [m], or ``None`` for no goal."""
        return self._json("goal", time_s, {
            "goal_enu_m": None if goal_enu_m is None else _vec3(goal_enu_m, 3)})

    def publish_path(self, waypoints_enu_m: Any, *, time_s: float | None = None) -> bool:
        """``waypoints_enu_m``: (N, 3) ENU [m], or ``None`` for no path."""
        return self._json("path", time_s, {
            "waypoints_enu_m": None if waypoints_enu_m is None else _points(waypoints_enu_m)})

    def publish_trajectory(self, positions_enu_m: Any, *, dt_s: float | None = None,
                           time_s: float | None = None) -> bool:
        """``positions_enu_m``: (N, 3) ENU [m], the MPC's planned positions; ``dt_s``: their
        spacing [s] if uniform."""
        return self._json("trajectory", time_s, {
            "positions_enu_m": [] if positions_enu_m is None else _points(positions_enu_m),
            "dt_s": None if dt_s is None else _num(dt_s, 6)})

    def publish_map(self, indices: np.ndarray, states: np.ndarray, grid: VoxelGrid, *,
                    keyframe: bool = False, time_s: float | None = None) -> bool:
        """A map update (:func:`encode_map_update`): ``indices`` (K,) flat voxel indices of
        ``grid`` and their new ``states`` (K,); ``keyframe`` when they are every explored
        voxel (a ground station that joins late gets the whole map from the next keyframe)."""
        payload = encode_map_update(grid, indices, states, keyframe=keyframe,
                                    sequence=self._map_sequence, stamp_s=time_s)
        self._map_sequence = (self._map_sequence + 1) % 2**32
        return self._put("map", payload)

    def publish_map_keyframe(self, state: np.ndarray, grid: VoxelGrid, *,
                             time_s: float | None = None) -> bool:
        """A keyframe of the whole state grid ``state`` (nx, ny, nz) uint8."""
        payload = encode_map_keyframe(grid, state, sequence=self._map_sequence,
                                      stamp_s=time_s)
        self._map_sequence = (self._map_sequence + 1) % 2**32
        return self._put("map", payload)

    def publish_health(self, counters: Mapping[str, Any], *,
                       time_s: float | None = None) -> bool:
        """``counters``: a mapping of numbers, strings, booleans, None and nested mappings."""
        return self._json("health", time_s, {"counters": _jsonable(dict(counters))})

    def close(self) -> None:
        """Undeclare the publishers (idempotent)."""
        self._closed = True
        publishers, self._publishers = self._publishers, {}
        for pub in publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()


# ------------------------------------------------------------------------------------------
# Depth frames in
# ------------------------------------------------------------------------------------------


@dataclass
class DepthCounters:
    """Counters of a :class:`DepthSubscriber`: ``received`` samples, ``bad`` ones (not a
    well-formed depth frame: dropped), ``dropped`` good frames overwritten before they were
    taken, ``taken`` frames handed out. ``received == bad + dropped + taken + pending``."""

    received: int = 0
    bad: int = 0
    dropped: int = 0
    taken: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a dict."""
        return {"received": self.received, "bad": self.bad, "dropped": self.dropped,
                "taken": self.taken}


def _loop_or_none(loop: asyncio.AbstractEventLoop | None) -> asyncio.AbstractEventLoop | None:
    if loop is not None:
        return loop
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None


class DepthSubscriber:
    """Depth frames from ``key`` (format :mod:`tacflight.wire`) into a latest-value slot.

    Frames are decoded on zenoh's callback thread; a payload that does not decode is counted
    as ``bad`` and dropped (never raises). The slot keeps only the newest frame: one that is
    overwritten before :meth:`take` counts as ``dropped``. Thread-safe. ``loop``: the event
    loop :meth:`wait` runs on (default: the running loop at construction, or the loop of the
    first :meth:`wait`). ``stats``: :class:`DepthCounters`.
    """

    def __init__(self, session: Any, key: str, *,
                 loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.key = key
        self.stats = DepthCounters()
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._slot: DepthFrameMessage | None = None
        self._loop = _loop_or_none(loop)
        self._event: asyncio.Event | None = None
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            payload = sample.payload.to_bytes()
            msg = decode_depth_frame(payload)
        except Exception as exc:  # ValueError from the decoder, anything from a bad sample
            with self._lock:
                self.stats.received += 1
                self.stats.bad += 1
                bad = self.stats.bad
                self.last_error = str(exc)
            if bad == 1 or bad % 100 == 0:
                log.warning("bad depth frame on %s (%d so far): %s", self.key, bad, exc)
            return
        with self._lock:
            self.stats.received += 1
            if self._slot is not None:
                self.stats.dropped += 1
            self._slot = msg
            loop, event = self._loop, self._event
        if loop is not None and event is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closed
                loop.call_soon_threadsafe(event.set)

    def take(self) -> DepthFrameMessage | None:
        """The newest frame not yet taken, or ``None``; empties the slot."""
        with self._lock:
            msg, self._slot = self._slot, None
            if msg is not None:
                self.stats.taken += 1
        return msg

    @property
    def pending(self) -> bool:
        """Whether a frame waits in the slot."""
        with self._lock:
            return self._slot is not None

    async def wait(self, timeout: float | None = None) -> DepthFrameMessage | None:
        """Wait for a frame (at most ``timeout`` [s]; ``None`` forever) and take it; ``None``
        on timeout. Woken by the callback through ``loop.call_soon_threadsafe``, no polling."""
        loop = asyncio.get_running_loop()
        with self._lock:
            if self._event is None or self._loop is not loop:
                self._loop = loop
                self._event = asyncio.Event()
            event = self._event
        deadline = None if timeout is None else loop.time() + timeout
        while True:
            event.clear()
            msg = self.take()
            if msg is not None:
                return msg
            remaining = None if deadline is None else deadline - loop.time()
            if remaining is not None and remaining <= 0:
                return None
            try:
                await asyncio.wait_for(event.wait(), remaining)
            except TimeoutError:
                return self.take()

    def as_dict(self) -> dict[str, int]:
        """The counters (``received``, ``bad``, ``dropped``, ``taken``)."""
        with self._lock:
            return self.stats.as_dict()

    def close(self) -> None:
        """Undeclare the subscriber (idempotent)."""
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            with contextlib.suppress(Exception):
                sub.undeclare()


# ------------------------------------------------------------------------------------------
# Commands in and out
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """A mission command received on ``tacflight/<id>/cmd``: ``name`` (one of
    :data:`COMMANDS`), ``command_id`` (the sender's id for it, or ``None``),
    ``sent_unix_s`` (the sender's wall clock [s since 1970], or ``None``), ``key``."""

    name: str
    command_id: str | int | None = None
    sent_unix_s: float | None = None
    key: str = ""


def command_payload(command: str, *, command_id: str | int | None = None,
                    sent_unix_s: float | None = None) -> bytes:
    """The JSON payload of a command (``ValueError`` for an unknown one)."""
    if command not in COMMANDS:
        raise ValueError(f"command must be one of {', '.join(COMMANDS)}, got {command!r}")
    obj: dict[str, Any] = {"v": PAYLOAD_VERSION, "command": command}
    if command_id is not None:
        obj["id"] = command_id
    if sent_unix_s is not None:
        obj["sent_unix_s"] = _num(sent_unix_s, 3)
    return _dumps(obj)


def parse_command(payload: bytes | bytearray | memoryview, key: str = "") -> Command:
    """Parse a command payload; ``ValueError`` with the reason for anything invalid (too long,
    not UTF-8 JSON, not an object, ``"v"`` not 1, unknown command, a bad ``id`` or
    ``sent_unix_s``)."""
    raw = bytes(payload)
    if len(raw) > MAX_COMMAND_BYTES:
        raise ValueError(f"command payload is {len(raw)} bytes (at most {MAX_COMMAND_BYTES})")
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"command payload is not UTF-8 JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError("command payload is not a JSON object")
    if obj.get("v") != PAYLOAD_VERSION:
        raise ValueError(f"command payload version {obj.get('v')!r} is not {PAYLOAD_VERSION}")
    name = obj.get("command")
    if name not in COMMANDS:
        raise ValueError(f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
    cid = obj.get("id")
    if cid is not None and (isinstance(cid, bool) or not isinstance(cid, str | int)
                            or (isinstance(cid, str) and len(cid) > 128)):
        raise ValueError(f"command id must be a short string or an integer, got {cid!r}")
    sent = obj.get("sent_unix_s")
    if sent is not None and not (_is_num(sent) and math.isfinite(float(sent))):
        raise ValueError(f"command sent_unix_s must be a number, got {sent!r}")
    return Command(name=name, command_id=cid,
                   sent_unix_s=None if sent is None else float(sent), key=key)


@dataclass
class CommandCounters:
    """Counters of a :class:`CommandSubscriber`: ``received`` samples, ``invalid`` ones
    (ignored), ``delivered`` to the callback, ``callback_errors`` (the callback raised)."""

    received: int = 0
    invalid: int = 0
    delivered: int = 0
    callback_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a dict."""
        return {"received": self.received, "invalid": self.invalid,
                "delivered": self.delivered, "callback_errors": self.callback_errors}


class CommandSubscriber:
    """Mission commands on ``tacflight/<vehicle_id>/cmd`` (who may put there is the session's
    access control's business, :func:`access_control_config`).

    ``on_command(name)`` gets the command's name (one of :data:`COMMANDS`), or with
    ``details=True`` the whole :class:`Command`. It is called on ``loop`` (default: the
    running loop at construction) through ``loop.call_soon_threadsafe``; with no loop at all,
    on zenoh's callback thread. An invalid payload is counted (``stats.invalid``), logged and
    ignored.
    """

    def __init__(self, session: Any, vehicle_id: str, on_command: Callable[[Any], Any], *,
                 loop: asyncio.AbstractEventLoop | None = None, details: bool = False) -> None:
        check_key_segment("vehicle_id", vehicle_id)
        self.key = vehicle_key(vehicle_id, CMD_TOPIC)
        self.stats = CommandCounters()
        self._on_command = on_command
        self._details = details
        self._loop = _loop_or_none(loop)
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            command = parse_command(sample.payload.to_bytes(), str(sample.key_expr))
        except Exception as exc:
            with self._lock:
                self.stats.received += 1
                self.stats.invalid += 1
            log.warning("invalid command on %s ignored: %s", self.key, exc)
            return
        with self._lock:
            self.stats.received += 1
        log.info("command %r received on %s", command.name, self.key)
        if self._loop is None:
            self._deliver(command)
            return
        try:
            self._loop.call_soon_threadsafe(self._deliver, command)
        except RuntimeError:  # the loop is closed: the daemon is going away
            log.warning("command %r dropped: the event loop is closed", command.name)

    def _deliver(self, command: Command) -> None:
        try:
            self._on_command(command if self._details else command.name)
        except Exception:
            with self._lock:
                self.stats.callback_errors += 1
            log.exception("command handler failed for %r", command.name)
            return
        with self._lock:
            self.stats.delivered += 1

    def as_dict(self) -> dict[str, int]:
        """The counters (``received``, ``invalid``, ``delivered``, ``callback_errors``)."""
        with self._lock:
            return self.stats.as_dict()

    def close(self) -> None:
        """Undeclare the subscriber (idempotent)."""
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            with contextlib.suppress(Exception):
                sub.undeclare()


def _matching(status: Any) -> bool:
    """A zenoh matching status (a ``MatchingStatus`` or a bool) as a bool."""
    return bool(getattr(status, "matching", status))


def send_command(session: Any, vehicle_id: str, command: str, *,
                 command_id: str | int | None = None, match_timeout_s: float = 1.0) -> bool:
    """Put ``command`` on ``tacflight/<vehicle_id>/cmd``; returns whether a subscriber (the
    vehicle) was known to match within ``match_timeout_s`` [s] before the put.

    ``False`` means the put most likely went nowhere: no such vehicle on the network, or its
    access control hides its command subscription from this session (not authorised). Blocks
    up to ``match_timeout_s``: from an event loop run it in an executor. ``ValueError`` for an
    unknown command or a bad vehicle id.
    """
    import zenoh

    payload = command_payload(command, command_id=command_id, sent_unix_s=time.time())
    pub = session.declare_publisher(vehicle_key(vehicle_id, CMD_TOPIC),
                                    encoding=zenoh.Encoding.APPLICATION_JSON,
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
    try:
        matched = threading.Event()
        listener = pub.declare_matching_listener(
            lambda status: matched.set() if _matching(status) else None)
        try:
            if not _matching(pub.matching_status):
                matched.wait(max(0.0, match_timeout_s))
            is_matched = matched.is_set() or _matching(pub.matching_status)
        finally:
            with contextlib.suppress(Exception):
                listener.undeclare()
        pub.put(payload)
    finally:
        with contextlib.suppress(Exception):
            pub.undeclare()
    log.info("command %r sent to %s%s", command, vehicle_id,
             "" if is_matched else " (no vehicle subscribed: not delivered, or not authorised)")
    return is_matched


__all__ = [
    "ALIVE_TOPIC", "CMD_TOPIC", "COMMANDS", "DEFAULT_CONNECT", "DEFAULT_DEPTH_KEY",
    "DEFAULT_LISTEN", "JSON_TOPICS", "KEY_PREFIX", "MAP_FLAG_KEYFRAME", "MAP_HEADER_SIZE",
    "MAP_MAGIC", "MAP_VERSION", "MAX_MAP_VOXELS", "MAX_UPDATE_VOXELS", "PAYLOAD_VERSION",
    "TELEMETRY_TOPICS", "Command", "CommandCounters", "CommandSubscriber", "DepthCounters",
    "DepthSubscriber", "MapUpdateMessage", "TelemetryPublisher", "ZenohParams",
    "access_control_config", "check_key_segment", "command_payload", "declare_alive_token",
    "decode_map_update", "decode_telemetry", "describe", "encode_map_keyframe",
    "encode_map_update", "open_session", "open_session_async", "parse_command", "send_command",
    "split_vehicle_key", "vehicle_key", "zenoh_config", "zenoh_config_entries",
]
