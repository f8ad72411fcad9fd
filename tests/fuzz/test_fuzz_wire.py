"""Fuzzing the depth-frame decoder (tacflight.wire): random bytes, and valid frames (versions 1
and 2) truncated, extended or with bytes changed, give a message or a ValueError, nothing else;
a change in the payload, a truncation or an extension is always a ValueError, and so is a
flipped bit anywhere in a version-2 header; valid frames round-trip."""

from __future__ import annotations

import struct
from collections import Counter
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tacflight import wire
from tests.fuzz import report, tally

FUZZ = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@st.composite
def messages(draw: st.DrawFn) -> wire.DepthFrameMessage:
    """A valid message: a small image with returns, no-returns (NaN, +inf), no-data (0,
    negatives), random intrinsics, stamp, sequence and extrinsics."""
    w, h = draw(st.integers(1, 12)), draw(st.integers(1, 9))
    depth = draw(hnp.arrays(np.float32, (h, w), elements=st.one_of(
        st.floats(0.0625, 20.0, width=32), st.sampled_from([0.0, -1.0, np.nan, np.inf]))))
    fx = draw(st.floats(0.5, 2000.0))
    fy = draw(st.floats(0.5, 2000.0))
    lo = draw(st.floats(0.0, 1.0))
    intr = wire.CameraIntrinsics(w, h, fx, fy, draw(st.floats(-50, 50)),
                                 draw(st.floats(-50, 50)), lo, lo + draw(st.floats(0.1, 50.0)))
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-3 else np.array([1.0, 0.0, 0.0, 0.0])
    return wire.DepthFrameMessage(
        depth, stamp_us=draw(st.integers(0, 2**64 - 1)), sequence=draw(st.integers(0, 2**32 - 1)),
        intrinsics=intr,
        camera_to_body_translation_m=np.array(draw(st.lists(st.floats(-5, 5), min_size=3,
                                                            max_size=3))),
        camera_to_body_quat_wxyz=q)


Case = tuple[wire.DepthFrameMessage, int, float, int]

encodings = st.tuples(messages(), st.sampled_from([wire.DTYPE_FLOAT32, wire.DTYPE_UINT16]),
                      st.sampled_from([0.001, 0.0005, 0.01]), st.sampled_from(wire.VERSIONS))
"""(message, dtype, depth_scale_m, wire version)."""

encodings_v2 = st.tuples(messages(), st.sampled_from([wire.DTYPE_FLOAT32, wire.DTYPE_UINT16]),
                         st.sampled_from([0.001, 0.0005, 0.01]), st.just(2))


def encode(case: Case) -> bytes:
    msg, dtype, scale, version = case
    return wire.encode_depth_frame(msg, dtype=dtype, depth_scale_m=scale, version=version)


def header_size(frame: bytes | bytearray) -> int:
    return struct.unpack_from("<H", frame, 6)[0]


def resign(frame: bytearray) -> None:
    """Recompute a version-2 frame's header CRC in place (what a buggy encoder would send);
    a no-op for version 1 or a frame too short to hold it."""
    if len(frame) >= wire.HEADER_SIZE_V2 and struct.unpack_from("<H", frame, 4)[0] == 2:
        size = max(header_size(frame), wire.HEADER_SIZE_V2)
        struct.pack_into("<I", frame, wire.HEADER_CRC_OFFSET, wire.header_crc32(
            bytes(frame[:size])))


@FUZZ
@given(encodings)
def test_valid_frames_round_trip(case: Case) -> None:
    msg, dtype, scale, _version = case
    out = wire.decode_depth_frame(encode(case))
    assert (out.sequence, out.stamp_us, out.intrinsics) == (msg.sequence, msg.stamp_us,
                                                          msg.intrinsics)
    np.testing.assert_array_equal(out.camera_to_body_translation_m,
                                  msg.camera_to_body_translation_m)
    np.testing.assert_allclose(out.camera_to_body_quat_wxyz, msg.camera_to_body_quat_wxyz,
                               atol=1e-12)
    d = msg.depth_m.astype(np.float64)
    no_return = np.isnan(d) | np.isposinf(d)
    no_data = ~no_return & (d <= 0)
    assert np.all(np.isnan(out.depth_m[no_return]))
    assert np.all(out.depth_m[no_data] == 0)
    rest = ~no_return & ~no_data
    if dtype == wire.DTYPE_FLOAT32:
        np.testing.assert_array_equal(out.depth_m[rest], msg.depth_m[rest])
    else:
        # Quantized to the scale; too near to be a unit is no data, too far no return.
        units = np.rint(d[rest] / scale)
        ok = (units > 0) & (units < wire.UINT16_NO_RETURN)
        np.testing.assert_allclose(out.depth_m[rest][ok], d[rest][ok], atol=scale / 2 + 1e-6,
                                   rtol=1e-6)
        assert np.all(out.depth_m[rest][units <= 0] == 0)
        assert np.all(np.isnan(out.depth_m[rest][units >= wire.UINT16_NO_RETURN]))


def test_random_bytes_are_value_errors() -> None:
    counts: Counter[str] = Counter()
    header_prefix = wire.MAGIC + struct.pack("<HH", wire.VERSION, wire.HEADER_SIZE)

    @FUZZ
    @given(st.one_of(st.binary(max_size=400),
                     st.binary(max_size=400).map(lambda b: header_prefix + b),
                     st.binary(min_size=150, max_size=400).map(lambda b: wire.MAGIC + b)))
    def check(data: bytes) -> None:
        tally(counts, lambda: wire.decode_depth_frame(data))

    check()
    report("random_bytes_are_value_errors", counts)
    assert counts["rejected"] >= 250 and counts["accepted"] == 0, counts


def test_truncated_and_extended_frames_are_value_errors() -> None:
    counts: Counter[str] = Counter()

    @FUZZ
    @given(encodings, st.data())
    def check(case: Any, data: st.DataObject) -> None:
        frame = encode(case)
        if data.draw(st.booleans()):
            cut = frame[: data.draw(st.integers(0, len(frame) - 1))]
        else:
            cut = frame + data.draw(st.binary(min_size=1, max_size=16))
        outcome, _ = tally(counts, lambda: wire.decode_depth_frame(cut))
        assert outcome == "rejected"

    check()
    report("truncated_and_extended_frames_are_value_errors", counts)


def test_a_changed_payload_byte_is_always_a_value_error() -> None:
    counts: Counter[str] = Counter()

    @FUZZ
    @given(encodings, st.data())
    def check(case: Any, data: st.DataObject) -> None:
        frame = bytearray(encode(case))
        pos = data.draw(st.integers(header_size(frame), len(frame) - 1))
        frame[pos] ^= data.draw(st.integers(1, 255))
        outcome, exc = tally(counts, lambda: wire.decode_depth_frame(bytes(frame)))
        assert outcome == "rejected" and "payload CRC" in str(exc)

    check()
    report("a_changed_payload_byte_is_always_a_value_error", counts)


def test_changed_bytes_anywhere_are_messages_or_value_errors() -> None:
    """Up to four bytes overwritten anywhere, header included: never another exception. A
    changed version-2 frame is always rejected, unless the version itself was rewritten to 1
    (then it is read as version 1, whose header is unchecked: changes confined to header
    fields without a sanity check decode, as they do in any version-1 frame)."""
    counts: Counter[str] = Counter()

    @FUZZ
    @given(encodings, st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                               min_size=1, max_size=4))
    def check(case: Any, changes: list[tuple[int, int]]) -> None:
        original = encode(case)
        frame = bytearray(original)
        for pos, value in changes:
            frame[pos % len(frame)] = value
        outcome, _ = tally(counts, lambda: wire.decode_depth_frame(bytes(frame)))
        if case[3] == 2 and outcome == "accepted":
            assert frame == original or struct.unpack_from("<H", frame, 4)[0] == 1

    check()
    report("changed_bytes_anywhere_are_messages_or_value_errors", counts)
    assert counts["rejected"] > 0, counts


def test_header_fields_set_to_extremes_are_messages_or_value_errors() -> None:
    """Every header field overwritten with edge values (0, max, NaN, inf, huge sizes). For a
    version-2 frame the header CRC is recomputed afterwards (a buggy encoder, not a corrupted
    link), so the checks of the fields themselves are what is exercised."""
    fields = [(8, "<I"), (12, "<I"), (6, "<H"), (32, "<H"), (34, "<H"), (36, "<B"),
              *[(40 + 8 * i, "<d") for i in range(14)]]
    edge = {"<I": [0, 1, 2**32 - 1, 152, 160], "<H": [0, 1, 152, 160, 8192, 8193, 65535],
            "<B": [0, 1, 2, 3, 255],
            "<d": [0.0, -0.0, -1.0, 1e308, -1e308, float("nan"), float("inf"), float("-inf"),
                   5e-324]}
    counts: Counter[str] = Counter()

    @FUZZ
    @given(encodings, st.lists(st.sampled_from(fields), min_size=1, max_size=3), st.data())
    def check(case: Any, chosen: list[tuple[int, str]], data: st.DataObject) -> None:
        frame = bytearray(encode(case))
        for offset, fmt in chosen:
            struct.pack_into(fmt, frame, offset, data.draw(st.sampled_from(edge[fmt])))
        resign(frame)
        tally(counts, lambda: wire.decode_depth_frame(bytes(frame)))

    check()
    report("header_fields_set_to_extremes_are_messages_or_value_errors", counts)
    assert counts["rejected"] > 0 and counts["accepted"] > 0, counts


def test_a_flipped_bit_in_the_intrinsics_is_rejected() -> None:
    """Once a strict xfail (version 1 checks the payload only); version 2's header CRC
    catches it."""
    intr = wire.CameraIntrinsics(8, 6, 4.0, 4.0, 3.5, 2.5, 0.1, 8.0)
    msg = wire.DepthFrameMessage(np.ones((6, 8), np.float32), 1, 0, intr, np.zeros(3),
                                 np.array([1.0, 0.0, 0.0, 0.0]))
    frame = bytearray(wire.encode_depth_frame(msg))
    frame[47] ^= 0x01  # the top byte of fx: 4.0 becomes 262144.0 (exponent + 16)
    with pytest.raises(ValueError, match="header CRC"):
        wire.decode_depth_frame(bytes(frame))
    # Version 1 still has no header check (documented): the same flip decodes, wrongly.
    v1 = bytearray(wire.encode_depth_frame(msg, version=1))
    v1[47] ^= 0x01
    assert wire.decode_depth_frame(bytes(v1)).intrinsics.fx_px == 4.0 * 2**16


def test_a_flipped_bit_anywhere_in_a_version_2_header_is_a_value_error() -> None:
    """A seeded sample of random frames, each with one header bit flipped: always rejected;
    past magic, version and header_size (bytes 0-7, their own checks) the reason is the header
    CRC."""
    counts: Counter[str] = Counter()

    @FUZZ
    @given(encodings_v2, st.integers(0, wire.HEADER_SIZE_V2 - 1), st.integers(0, 7))
    def check(case: Any, offset: int, bit: int) -> None:
        frame = bytearray(encode(case))
        frame[offset] ^= 1 << bit
        outcome, exc = tally(counts, lambda: wire.decode_depth_frame(bytes(frame)))
        assert outcome == "rejected", (offset, bit)
        if offset >= 8:
            assert "header CRC" in str(exc), (offset, bit, exc)

    check()
    report("a_flipped_bit_anywhere_in_a_version_2_header_is_a_value_error", counts)
    assert counts["accepted"] == 0, counts
