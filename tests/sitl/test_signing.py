"""MAVLink 2 signing: the verifier (signature first, then the per-stream timestamp), the
pymavlink 2.4.50 lockout bug it guards against, and the SITL with a key: signed commands act,
unsigned / wrongly signed / replayed ones are counted and never acted on, a forged packet with
a future timestamp does not lock the real sender out, and the SITL signs what it sends."""

from __future__ import annotations

import hashlib
import math
import time
from importlib.metadata import version

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.autopilot import FlightMode
from sitl.mavlink_io import SignatureVerifier, parse_signing_key, signing_timestamp_now
from tests.sitl.test_mavlink_sitl import (
    MASK_POSITION_YAW,
    MavClient,
    SitlThread,
    local_target,
    sitl_config,
    streaming,
)

KEY = hashlib.sha256(b"tacflight test key").digest()
WRONG_KEY = hashlib.sha256(b"not the key").digest()
ONE_HOUR = 3600 * 100_000  # signing timestamp units (10 us)


def encoder(key: bytes | None, *, system: int = 255, component: int = 190, link_id: int = 0,
            timestamp: int | None = None) -> mavlink2.MAVLink:
    enc = mavlink2.MAVLink(None, system, component)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = link_id
        enc.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp
    return enc


def arm(enc: mavlink2.MAVLink) -> bytes:
    return mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc)


def msg_id_of(packet: bytes) -> int:
    return int.from_bytes(packet[7:10], "little")


# --------------------------------------------------------------------------------------------
# The verifier
# --------------------------------------------------------------------------------------------


def test_verifier_accepts_signed_and_rejects_unsigned_wrong_key_and_replays():
    v = SignatureVerifier(KEY)
    good = arm(encoder(KEY))
    assert v.check(good, msg_id_of(good))
    assert not v.check(good, msg_id_of(good))  # the same packet again: a replay
    assert v.stats.rejected_replay == 1
    assert v.check(arm(encoder(KEY)), 76)  # a newer timestamp on the same stream
    older = arm(encoder(KEY, timestamp=signing_timestamp_now() - 1000))
    assert not v.check(older, 76) and v.stats.rejected_replay == 2
    assert not v.check(arm(encoder(WRONG_KEY)), 76)
    assert v.stats.rejected_bad_signature == 1
    unsigned = arm(encoder(None))
    assert not v.check(unsigned, 76) and v.stats.rejected_unsigned == 1
    heartbeat = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(encoder(None))
    assert v.check(heartbeat, 0) and v.stats.accepted_unsigned == 1
    v1 = bytearray(unsigned)
    v1[0] = 0xFE  # a MAVLink 1 packet cannot be signed
    assert not v.check(bytes(v1), 76)
    assert v.stats.accepted_signed == 2 and v.stats.rejected == 5


def test_verifier_keeps_streams_apart_and_refuses_stale_new_streams():
    v = SignatureVerifier(KEY)
    t = signing_timestamp_now()
    assert v.check(arm(encoder(KEY, timestamp=t)), 76)
    # the same timestamp on another link id or from another component is another stream
    assert v.check(arm(encoder(KEY, timestamp=t, link_id=1)), 76)
    assert v.check(arm(encoder(KEY, timestamp=t, component=191)), 76)
    # a new stream may start at most a minute behind our clock
    assert not v.check(arm(encoder(KEY, system=9, timestamp=t - 2 * 60 * 100_000)), 76)
    assert v.stats.rejected_stale_stream == 1
    assert v.check(arm(encoder(KEY, system=9, timestamp=t - 30 * 100_000)), 76)


def test_pymavlink_2_4_50_stock_check_is_locked_out_by_one_forged_packet():
    """The bug this SITL guards against: pymavlink's check_signature stores the stream
    timestamp before comparing the signature, so a forged packet with a future timestamp
    makes every genuine packet after it look like a replay."""
    receiver = mavlink2.MAVLink(None)
    receiver.robust_parsing = True
    receiver.signing.secret_key = KEY
    receiver.signing.timestamp = signing_timestamp_now()
    forged = arm(encoder(WRONG_KEY, timestamp=signing_timestamp_now() + ONE_HOUR))
    assert receiver.parse_buffer(bytearray(forged))[0].get_type() == "BAD_DATA"
    genuine = arm(encoder(KEY))
    out = receiver.parse_buffer(bytearray(genuine))[0]
    if out.get_type() != "BAD_DATA":
        pytest.skip(f"pymavlink {version('pymavlink')} no longer has the lockout bug")
    assert "signature" in out.reason.lower()  # the genuine packet is refused


def test_verifier_is_not_locked_out_by_a_forged_future_timestamp():
    v = SignatureVerifier(KEY)
    assert v.check(arm(encoder(KEY)), 76)
    for _ in range(3):
        forged = arm(encoder(WRONG_KEY, timestamp=signing_timestamp_now() + ONE_HOUR))
        assert not v.check(forged, 76)
    # a forged packet that copies the real header and only changes the timestamp: still bad
    tampered = bytearray(arm(encoder(KEY)))
    tampered[-12:-6] = (signing_timestamp_now() + ONE_HOUR).to_bytes(6, "little")
    assert not v.check(bytes(tampered), 76)
    assert v.check(arm(encoder(KEY)), 76)  # the genuine sender carries on
    assert v.stats.rejected_bad_signature == 4 and v.stats.rejected_replay == 0


def test_signing_key_parsing():
    assert parse_signing_key(KEY.hex()) == KEY
    assert parse_signing_key("0x" + KEY.hex().upper()) == KEY
    for bad in ("", "abc", "zz" * 32, KEY.hex()[:-2]):
        with pytest.raises(ValueError, match="signing key"):
            parse_signing_key(bad)


# --------------------------------------------------------------------------------------------
# The SITL with a key
# --------------------------------------------------------------------------------------------


def stats(sitl: SitlThread):
    return sitl.call(lambda s: s.verifier.stats)


def test_signed_sitl_acts_only_on_signed_commands_and_signs_its_own():
    with MavClient(key=KEY) as client, SitlThread(sitl_config(client, signing_key=KEY)) as sitl:
        hb = client.heartbeat()
        raw = next(r for m, r in client.messages if m is hb)
        assert raw[2] & 0x01, "the SITL signs what it sends"
        assert SignatureVerifier(KEY).check(raw, 0)
        with MavClient() as plain, MavClient(key=WRONG_KEY) as wrong:
            for other in (plain, wrong):
                other.remote = sitl.address()
                with pytest.raises(TimeoutError):
                    other.command(400, 1, timeout=1.0)
            plain.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # allowed
            time.sleep(0.3)
        s = stats(sitl)
        assert s.rejected_unsigned >= 1 and s.rejected_bad_signature >= 1
        assert s.accepted_unsigned >= 1
        assert not sitl.call(lambda srv: srv.autopilot.armed)
        ack = client.command(400, 1)
        assert ack.result == 0 and sitl.call(lambda srv: srv.autopilot.armed)


def test_unsigned_setpoints_cannot_start_offboard():
    with MavClient(key=KEY) as client, MavClient() as plain, \
            SitlThread(sitl_config(client, signing_key=KEY)) as sitl:
        client.wait_connected()
        plain.remote = sitl.address()
        target = local_target(MASK_POSITION_YAW, pos=(0.0, 0.0, -1.0))
        with streaming(plain, lambda: target):
            time.sleep(0.5)
            assert client.command(176, 129, 6, 0).result == 1  # TEMPORARILY_REJECTED
        assert sitl.call(lambda s: s.autopilot.accepted_setpoints) == 0
        with streaming(client, lambda: target):
            time.sleep(0.3)
            assert client.command(176, 129, 6, 0).result == 0
        assert sitl.call(lambda s: s.autopilot.mode) is FlightMode.OFFBOARD


def test_replayed_packets_are_rejected_on_any_link_or_address():
    with MavClient(key=KEY) as client, MavClient() as attacker, \
            SitlThread(sitl_config(client, signing_key=KEY)) as sitl:
        client.wait_connected()
        attacker.remote = sitl.address()

        def param_set(value: float) -> bytes:
            since = client.mark()
            raw = client.send(mavlink2.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", value,
                                                                 9))
            client.wait("PARAM_VALUE", lambda m: m.param_value == pytest.approx(value),
                        since=since)
            return raw

        first = param_set(1.5)
        param_set(2.0)
        client.send_bytes(first)  # the genuine sender's old packet again
        attacker.send_bytes(first)  # and from somewhere else
        time.sleep(0.3)
        assert sitl.call(lambda s: s.autopilot.params.get("MIS_TAKEOFF_ALT")) == 2.0
        assert stats(sitl).rejected_replay == 2


def test_a_forged_future_timestamp_does_not_lock_out_the_real_sender():
    """The lockout scenario end to end: an attacker sends, from its own socket, a packet that
    claims the real sender's link id, system and component, with a timestamp an hour ahead
    and a signature made with the wrong key. The real sender's next command still acts."""
    with MavClient(key=KEY) as client, SitlThread(sitl_config(client, signing_key=KEY)) as sitl:
        client.wait_connected()
        assert client.command(512, 148).result == 0
        with MavClient(255, 190, key=WRONG_KEY, link_id=0) as attacker:
            attacker.encoder.signing.timestamp = signing_timestamp_now() + ONE_HOUR
            attacker.remote = sitl.address()
            for _ in range(3):
                attacker.send(mavlink2.MAVLink_command_long_message(
                    1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
            time.sleep(0.3)
        assert not sitl.call(lambda s: s.autopilot.armed)
        assert stats(sitl).rejected_bad_signature == 3
        ack = client.command(400, 1)
        assert ack.result == 0 and sitl.call(lambda s: s.autopilot.armed)
        assert client.command(22, *([math.nan] * 7)).result == 0
        client.heartbeat(lambda m: m.custom_mode == FlightMode.HOLD.custom_mode, timeout=15)
