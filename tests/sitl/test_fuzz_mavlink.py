"""Fuzzing the SITL's MAVLink input: a bounded (count and time), seeded stream of random bytes,
truncated and corrupted packets, unknown message ids, MAVLink 1 packets and valid packets of
every message the SITL handles with mutated fields (NaN, infinities, huge values, random
targets, masks, frames and command ids), first while it hovers in Hold, then in Offboard
between valid setpoints. The SITL must keep hovering, keep answering PING and COMMAND_LONG,
and never raise in a handler."""

from __future__ import annotations

import inspect
import math
import random
import struct
import time
from collections.abc import Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator import mavcrc

from tests.sitl.test_mavlink_sitl import (
    MASK_POSITION_YAW,
    MavClient,
    SitlThread,
    local_target,
    sitl_config,
    streaming,
    take_off,
    wait_local,
)

MAX_PACKETS = 2500
"""Packets per phase."""
MAX_SECONDS = 12.0
"""Wall-clock bound per phase [s]."""

HANDLED = [
    mavlink2.MAVLink_command_long_message, mavlink2.MAVLink_command_int_message,
    mavlink2.MAVLink_set_mode_message, mavlink2.MAVLink_set_position_target_local_ned_message,
    mavlink2.MAVLink_set_position_target_global_int_message,
    mavlink2.MAVLink_set_attitude_target_message, mavlink2.MAVLink_manual_control_message,
    mavlink2.MAVLink_param_request_list_message, mavlink2.MAVLink_param_request_read_message,
    mavlink2.MAVLink_param_set_message, mavlink2.MAVLink_mission_request_list_message,
    mavlink2.MAVLink_mission_count_message, mavlink2.MAVLink_mission_clear_all_message,
    mavlink2.MAVLink_mission_request_int_message, mavlink2.MAVLink_timesync_message,
    mavlink2.MAVLink_ping_message, mavlink2.MAVLink_heartbeat_message,
    mavlink2.MAVLink_system_time_message, mavlink2.MAVLink_setup_signing_message,
    mavlink2.MAVLink_statustext_message, mavlink2.MAVLink_command_ack_message,
]
"""Message types the SITL handles, plus a few it ignores."""

SETPOINTS = (mavlink2.MAVLink_set_position_target_local_ned_message,
             mavlink2.MAVLink_set_position_target_global_int_message,
             mavlink2.MAVLink_set_attitude_target_message)
"""Setpoints: fuzzed either at another system, or at the SITL with a field not finite."""

FLIGHT_CHANGING = {20, 21, 22, 176, 192}
"""Commands that legitimately change what the vehicle does (RTL, land, take off, set mode,
reposition): fuzzed only with targets that are not the SITL."""

SPECIAL_FLOATS = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-40, 0.0, -0.0, 1e9]
INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767),
              "uint16_t": (0, 65535), "int32_t": (-2**31, 2**31 - 1),
              "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
              "uint64_t": (0, 2**64 - 1)}


class Fuzzer:
    """Seeded generator of hostile datagrams (raw bytes) from a packing codec."""

    def __init__(self, seed: int, codec: mavlink2.MAVLink) -> None:
        self.rng = random.Random(seed)
        self.codec = codec
        self.kinds: dict[str, int] = {}

    # values -----------------------------------------------------------------------------------

    def value(self, ftype: str, length: int) -> Any:
        r = self.rng
        if ftype == "char":
            n = r.randint(0, length)
            return bytes(r.randrange(256) for _ in range(n))
        if length:
            return [self.value(ftype, 0) for _ in range(length)]
        if ftype in ("float", "double"):
            return r.choice(SPECIAL_FLOATS) if r.random() < 0.5 else r.uniform(-1e4, 1e4)
        lo, hi = INT_RANGES[ftype]
        roll = r.random()
        if roll < 0.3:
            return r.choice([lo, hi, 0, 1])
        if roll < 0.6:
            return r.randint(max(lo, -5), min(hi, 300))
        return r.randint(lo, hi)

    def message(self) -> Any:
        cls = self.rng.choice(HANDLED)
        names = list(inspect.signature(cls.__init__).parameters)[1:]
        kwargs = {}
        for name in names:
            i = cls.fieldnames.index(name)
            length = cls.array_lengths[cls.ordered_fieldnames.index(name)]
            kwargs[name] = self.value(cls.fieldtypes[i], length)
        self._defang(cls, kwargs)
        return cls(**kwargs)

    def _defang(self, cls: type, kw: dict[str, Any]) -> None:
        """Keep the fuzz from legitimately commanding the vehicle somewhere else."""
        ours = kw.get("target_system", 1) in (0, 1)
        if cls in (mavlink2.MAVLink_command_long_message, mavlink2.MAVLink_command_int_message):
            if self.rng.random() < 0.5:
                kw["command"] = self.rng.choice([400, 512, 511, 510, 520, 519, 410, 179, 185,
                                                 246, 0, 65535, *FLIGHT_CHANGING])
            if ours and kw["command"] in FLIGHT_CHANGING:
                kw["target_system"] = self.rng.randint(2, 255)
            if kw["command"] == 400 and cls is mavlink2.MAVLink_command_long_message:
                kw["param2"] = 0.0  # never the force-disarm magic
            if kw["command"] == 400 and cls is mavlink2.MAVLink_command_int_message:
                kw["param2"] = 0.0
        if cls in SETPOINTS and self.rng.random() < 0.7:
            # aimed at the SITL, every field used, one of them not finite: must be refused
            kw["target_system"], kw["target_component"] = 1, self.rng.choice([0, 1])
            kw["type_mask"] = 0
            bad = self.rng.choice([math.nan, math.inf, -math.inf])
            if cls is mavlink2.MAVLink_set_attitude_target_message:
                kw["q"] = [bad, 0.0, 0.0, 0.0]
            else:
                kw[self.rng.choice(["vx", "vy", "vz", "afx", "yaw"])] = bad
        elif cls in SETPOINTS and ours:
            kw["target_system"] = self.rng.randint(2, 255)
        if cls is mavlink2.MAVLink_set_mode_message and ours:
            kw["target_system"] = self.rng.randint(2, 255)
        if cls is mavlink2.MAVLink_param_set_message and self.rng.random() < 0.5:
            kw["param_id"] = self.rng.choice([b"COM_OF_LOSS_T", b"COM_OBL_RC_ACT",
                                              b"MIS_TAKEOFF_ALT", b"COM_DISARM_LAND"])
            kw["param_value"] = self.rng.choice([math.nan, math.inf, -math.inf, 3e38, -3e38])
            kw["param_type"] = 9

    # packets ----------------------------------------------------------------------------------

    def pack(self, msg: Any) -> bytes:
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        return buf

    def unknown_id(self) -> bytes:
        """A well-framed MAVLink 2 packet with an id the dialect does not have."""
        r = self.rng
        msg_id = r.choice([r.randint(12000, 2**24 - 1), 9999, 2**24 - 1, 1000])
        payload = bytes(r.randrange(256) for _ in range(r.randint(1, 40)))
        header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, r.randrange(256), 255, 190,
                             msg_id & 0xFFFF, msg_id >> 16)
        crc = mavcrc.x25crc(header[1:] + payload).crc
        return header + payload + struct.pack("<H", crc)

    def datagram(self) -> bytes:
        r = self.rng
        kind = r.choice(["random", "random_magic", "truncated", "mutated", "mutated",
                         "mutated", "corrupt", "unknown", "v1", "concat", "signed_flag"])
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if kind == "random":
            return bytes(r.randrange(256) for _ in range(r.randint(0, 300)))
        if kind == "random_magic":
            return bytes([r.choice([0xFD, 0xFE])]) + bytes(
                r.randrange(256) for _ in range(r.randint(0, 60)))
        if kind == "unknown":
            return self.unknown_id()
        packet = self.pack(self.message())
        if kind == "truncated":
            return packet[:r.randint(0, max(0, len(packet) - 1))]
        if kind == "corrupt":
            buf = bytearray(packet)
            for _ in range(r.randint(1, 4)):
                buf[r.randrange(len(buf))] = r.randrange(256)
            return bytes(buf)
        if kind == "signed_flag":
            buf = bytearray(packet)
            buf[2] |= 0x01 if r.random() < 0.5 else r.randrange(256)
            return bytes(buf) + bytes(r.randrange(256) for _ in range(r.randint(0, 13)))
        if kind == "v1":
            try:
                return self.message().pack(self.codec, force_mavlink1=True)
            except Exception:  # a v2-only message: send it as v2 instead
                return packet
        if kind == "concat":
            parts = [packet, self.pack(self.message()),
                     bytes(r.randrange(256) for _ in range(r.randint(0, 20))), self.unknown_id()]
            r.shuffle(parts)
            return b"".join(parts)
        return packet


def answers(client: MavClient, tries: int = 3) -> None:
    """The SITL answers a PING and a COMMAND_LONG (retried, as MAVLink clients do: UDP may
    drop a reply when the test machine is busy)."""
    for attempt in range(tries):
        seq = random.randrange(1, 2**31)
        since = client.mark()
        client.send(mavlink2.MAVLink_ping_message(123, seq, 0, 0))
        try:
            client.wait("PING", lambda m, s=seq: m.seq == s, since=since, timeout=2)
            assert client.command(512, 148, timeout=2).result == 0
            return
        except TimeoutError:
            if attempt == tries - 1:
                raise


def fuzz(client: MavClient, fuzzer: Fuzzer, check: Callable[[], None]) -> int:
    sent = 0
    end = time.monotonic() + MAX_SECONDS
    while sent < MAX_PACKETS and time.monotonic() < end:
        client.send_bytes(fuzzer.datagram())
        sent += 1
        if sent % 500 == 0:
            check()
        if sent % 20 == 0:
            time.sleep(0.002)  # let the receiver thread breathe
    return sent


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_fuzzed_input_never_stops_the_sitl(seed):
    with MavClient() as client, SitlThread(sitl_config(client)) as sitl:
        take_off(client, 1.5)
        hover = wait_local(client, lambda m: True)
        codec = mavlink2.MAVLink(None, 255, 190)
        fuzzer = Fuzzer(seed, codec)

        def still_hovering() -> None:
            answers(client)
            local = wait_local(client, lambda m: True)
            assert math.dist((local.x, local.y, local.z), (hover.x, hover.y, hover.z)) < 0.5
            assert client.heartbeat().base_mode & 128

        sent = fuzz(client, fuzzer, still_hovering)
        still_hovering()

        # Offboard, holding a point with valid setpoints between the fuzz
        target = local_target(MASK_POSITION_YAW, pos=(hover.x, hover.y, hover.z),
                              yaw=client.wait("ATTITUDE").yaw)
        with streaming(client, lambda: target, hz=25):
            time.sleep(0.2)
            assert client.command(176, 129, 6, 0).result == 0
            sent += fuzz(client, fuzzer, still_hovering)
            still_hovering()
        link, rejected, collisions = sitl.call(lambda s: (
            s.links[0].stats, s.autopilot.rejected_setpoints, s.quad.collisions))
        assert link.handler_errors == 0, "a handler raised on fuzzed input"
        assert collisions == 0
        assert link.bad_data + link.parse_errors > 100 and link.unknown_messages > 50
        assert rejected > 50  # NaN / inf / huge setpoints, every one refused
        assert sent >= 1000
        assert set(fuzzer.kinds) >= {"random", "truncated", "mutated", "unknown", "v1"}
