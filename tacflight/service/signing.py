"""MAVLink 2 message signing: keys, timestamps and a verifier that checks the signature first.

Pure (hashlib only). A signed MAVLink 2 packet has incompat flag 0x01 and 13 bytes appended:
link id (1), timestamp (6, units of 10 µs since 2015-01-01), signature (the first 6 bytes of
SHA-256(key + header + payload + CRC + link id + timestamp)). Timestamps must increase per
(link id, system, component); a new stream may start up to a minute behind the receiver's
clock.

:class:`SignatureVerifier` checks the signature before it stores the stream's timestamp, so a
forged packet with a future timestamp cannot lock the real sender out (pymavlink 2.4.50's own
check stores it first). Used by the SITL (which, as PX4, lets HEARTBEAT, RADIO_STATUS,
ADSB_VEHICLE and COLLISION through unsigned) and by the onboard link (which accepts nothing
unsigned).
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

SIGNATURE_LEN = 13
"""Bytes a MAVLink 2 signature appends: link id (1), timestamp (6), signature (6)."""

SIGNING_EPOCH_UNIX_S = 1420070400
"""The MAVLink signing epoch, 2015-01-01T00:00:00Z [s since the Unix epoch]."""

UNSIGNED_ALLOWED_IDS = frozenset({0, 109, 246, 247})
"""Messages accepted unsigned when signing is on (PX4): HEARTBEAT, RADIO_STATUS,
ADSB_VEHICLE, COLLISION."""

NEW_STREAM_MAX_LAG = 60 * 100_000
"""A new signing stream may start at most one minute (in 10 µs units) behind our clock."""


def signing_timestamp_now(unix_time_s: float | None = None) -> int:
    """The MAVLink signing timestamp of ``unix_time_s`` (default: now): 10 µs units since
    2015-01-01."""
    now = time.time() if unix_time_s is None else unix_time_s
    return max(0, int((now - SIGNING_EPOCH_UNIX_S) * 100_000))


def next_signing_timestamp(last: int, unix_time_s: float | None = None) -> int:
    """The timestamp of our next outgoing signed packet: the wall clock's, but always above
    ``last`` (the previous one), so that timestamps strictly increase."""
    return max(last + 1, signing_timestamp_now(unix_time_s))


def parse_signing_key(text: str) -> bytes:
    """The 32-byte key from 64 hexadecimal digits; ``ValueError`` otherwise (the text is not
    repeated in the message)."""
    cleaned = text.strip().lower().removeprefix("0x")
    try:
        key = bytes.fromhex(cleaned)
    except ValueError:
        raise ValueError("signing key must be 64 hexadecimal digits (32 bytes)") from None
    if len(key) != 32:
        raise ValueError(f"signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def is_signed(packet: bytes | bytearray) -> bool:
    """Whether a raw MAVLink packet is a MAVLink 2 packet with the signed flag."""
    return len(packet) > 2 and packet[0] == 0xFD and bool(packet[2] & 0x01)


@dataclass
class SigningStats:
    """Counters of :class:`SignatureVerifier` (every rejected packet is counted, never
    acted on)."""

    accepted_signed: int = 0
    accepted_unsigned: int = 0
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    rejected_stale_stream: int = 0

    @property
    def rejected(self) -> int:
        """All rejected packets."""
        return (self.rejected_unsigned + self.rejected_bad_signature + self.rejected_replay
                + self.rejected_stale_stream)


class SignatureVerifier:
    """MAVLink 2 signature and replay check, signature first.

    ``key``: the 32-byte secret. ``clock``: the signing timestamp now (10 µs units since
    2015-01-01; default from the wall clock). ``unsigned_allowed``: message ids accepted
    without a signature (default PX4's :data:`UNSIGNED_ALLOWED_IDS`; pass ``frozenset()`` to
    accept nothing unsigned). One verifier may serve several links, so the timestamp table is
    shared: a packet captured on one link cannot be replayed on another.
    """

    def __init__(self, key: bytes, clock: Callable[[], int] = signing_timestamp_now, *,
                 unsigned_allowed: Iterable[int] = UNSIGNED_ALLOWED_IDS) -> None:
        if len(key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(key)}")
        self._key = bytes(key)
        self._clock = clock
        self._unsigned_allowed = frozenset(unsigned_allowed)
        self._streams: dict[tuple[int, int, int], int] = {}
        self.stats = SigningStats()

    @property
    def key(self) -> bytes:
        """The secret key."""
        return self._key

    def __repr__(self) -> str:
        return f"SignatureVerifier(streams={len(self._streams)}, stats={self.stats})"

    def signature_ok(self, packet: bytes | bytearray) -> bool:
        """Whether a signed MAVLink 2 packet's signature is the key's (no timestamp check)."""
        if len(packet) < 12 + SIGNATURE_LEN:
            return False
        digest = hashlib.sha256(self._key + bytes(packet[:-6])).digest()[:6]
        return digest == bytes(packet[-6:])

    def check(self, packet: bytes | bytearray, msg_id: int) -> bool:
        """Whether to act on ``packet`` (the raw bytes of one parsed message with id
        ``msg_id``): signed with the key and newer than the last packet of its stream, or an
        id allowed unsigned. Updates the stream's timestamp only for a verified signature."""
        if not is_signed(packet):
            if msg_id in self._unsigned_allowed:
                self.stats.accepted_unsigned += 1
                return True
            self.stats.rejected_unsigned += 1
            return False
        if not self.signature_ok(packet):
            self.stats.rejected_bad_signature += 1
            return False
        link_id = packet[-13]
        timestamp = int.from_bytes(packet[-12:-6], "little")
        stream = (link_id, packet[5], packet[6])
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                self.stats.rejected_replay += 1
                return False
        elif timestamp + NEW_STREAM_MAX_LAG < self._clock():
            self.stats.rejected_stale_stream += 1
            return False
        self._streams[stream] = timestamp
        self.stats.accepted_signed += 1
        return True
