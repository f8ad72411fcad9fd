"""The depth-frame wire format (tacflight.wire): layout as documented (version 2, with a header
CRC, and version 1, still read), lossless float32 and quantized uint16 round trips, metadata,
conversion to DepthFrame, and a clear ValueError (never anything else) for truncated,
corrupted, garbage and unknown-version payloads; every flipped header bit of a version-2 frame
is caught."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tacflight import wire
from tacflight.messages import DepthFrame
from tacflight.params import CameraParams


def message(depth: np.ndarray | None = None, camera: CameraParams | None = None,
            **kw) -> wire.DepthFrameMessage:
    camera = camera or CameraParams(width_px=8, height_px=6)
    if depth is None:
        rng = np.random.default_rng(1)
        depth = rng.uniform(0.2, 7.5, (camera.height_px, camera.width_px)).astype(np.float32)
        depth[0, 0] = np.nan
        depth[1, 2] = 0.0
    kw.setdefault("stamp_us", 12_345_678_901)
    kw.setdefault("sequence", 42)
    kw.setdefault("camera_to_body_translation_m", (0.1, -0.02, 0.05))
    kw.setdefault("camera_to_body_quat_wxyz", (math.cos(0.1), 0.0, math.sin(0.1), 0.0))
    return wire.DepthFrameMessage.from_depth_frame(DepthFrame(depth, camera), **kw)


def test_header_sizes_and_versions():
    assert wire.HEADER_SIZE_V1 == 152 and wire.HEADER_SIZE_V2 == 160
    assert wire.HEADER_SIZE == wire.HEADER_SIZE_V2 and wire.HEADER_CRC_OFFSET == 152
    assert wire.VERSION == 2 and wire.VERSIONS == (1, 2)
    m = message()
    for version, header in ((1, 152), (2, 160)):
        for dtype, itemsize in ((wire.DTYPE_FLOAT32, 4), (wire.DTYPE_UINT16, 2)):
            data = wire.encode_depth_frame(m, dtype=dtype, version=version)
            assert len(data) == header + 8 * 6 * itemsize
            assert struct.unpack_from("<HH", data, 4) == (version, header)
    assert wire.encode_depth_frame(m) == wire.encode_depth_frame(m, version=2)


@pytest.mark.parametrize("version", [1, 2])
def test_header_layout_is_the_documented_one(version):
    m = message()
    data = wire.encode_depth_frame(m, version=version)
    hs = {1: 152, 2: 160}[version]
    assert len(data) == hs + 8 * 6 * 4
    assert data[0:4] == b"TFDF"
    got_version, header_size, payload_size, crc, seq, flags, stamp = struct.unpack_from(
        "<HHIIIIQ", data, 4)
    assert (got_version, header_size, payload_size, seq, flags, stamp) == (
        version, hs, 192, 42, 0, 12_345_678_901)
    assert crc == zlib.crc32(data[hs:])
    assert struct.unpack_from("<HHB", data, 32) == (8, 6, wire.DTYPE_FLOAT32)
    fx, fy, cx, cy, lo, hi, scale = struct.unpack_from("<7d", data, 40)
    cam = CameraParams(width_px=8, height_px=6)
    assert (fx, fy, cx, cy, lo, hi, scale) == (cam.fx_px, cam.fx_px, cam.cx_px, cam.cy_px,
                                               cam.min_range_m, cam.max_range_m, 1.0)
    assert struct.unpack_from("<3d", data, 96) == (0.1, -0.02, 0.05)
    np.testing.assert_allclose(struct.unpack_from("<4d", data, 120),
                               [math.cos(0.1), 0.0, math.sin(0.1), 0.0])
    if version == 2:
        # header_crc32 at 152: CRC-32 of the header with its own four bytes zeroed; then four
        # reserved zero bytes.
        (header_crc,) = struct.unpack_from("<I", data, 152)
        assert header_crc == zlib.crc32(data[:152] + bytes(4) + data[156:160])
        assert data[156:160] == bytes(4)
    assert data[37:40] == bytes(3)
    row0 = np.frombuffer(data, dtype="<f4", count=8, offset=hs)
    np.testing.assert_array_equal(row0, m.depth_m[0])  # row-major, top row first


def test_version_1_frames_still_decode_without_a_header_check():
    m = message()
    for dtype in (wire.DTYPE_FLOAT32, wire.DTYPE_UINT16):
        v1 = wire.encode_depth_frame(m, dtype=dtype, version=1)
        out1 = wire.decode_depth_frame(v1)
        out2 = wire.decode_depth_frame(wire.encode_depth_frame(m, dtype=dtype))
        np.testing.assert_array_equal(out1.depth_m, out2.depth_m)
        assert (out1.stamp_us, out1.sequence, out1.intrinsics) == (
            out2.stamp_us, out2.sequence, out2.intrinsics)
        np.testing.assert_array_equal(out1.camera_to_body_quat_wxyz,
                                      out2.camera_to_body_quat_wxyz)
    # Documented limit of version 1: its header is unchecked, so a flipped bit in fx decodes
    # as a (wrong) frame; the same flip in a version-2 frame is a header CRC mismatch.
    v1 = bytearray(wire.encode_depth_frame(m, version=1))
    v1[47] ^= 0x01
    assert wire.decode_depth_frame(bytes(v1)).intrinsics.fx_px != m.intrinsics.fx_px
    v2 = bytearray(wire.encode_depth_frame(m))
    v2[47] ^= 0x01
    with pytest.raises(ValueError, match="header CRC"):
        wire.decode_depth_frame(bytes(v2))


@pytest.mark.parametrize("dtype", [wire.DTYPE_FLOAT32, wire.DTYPE_UINT16])
def test_every_flipped_header_bit_of_a_version_2_frame_is_rejected(dtype):
    """All 160 x 8 single-bit flips of the header: each one is a ValueError; from offset 8 on
    (past magic, version and header_size, which fail their own checks first) it names the
    header CRC."""
    good = wire.encode_depth_frame(message(), dtype=dtype)
    for offset in range(wire.HEADER_SIZE_V2):
        for bit in range(8):
            frame = bytearray(good)
            frame[offset] ^= 1 << bit
            with pytest.raises(ValueError) as err:
                wire.decode_depth_frame(bytes(frame))
            if offset >= 8:
                assert "header CRC" in str(err.value), (offset, bit, err.value)


@pytest.mark.parametrize("version", [1, 2])
def test_a_flipped_payload_bit_is_a_payload_crc_mismatch(version):
    good = wire.encode_depth_frame(message(), version=version)
    hs = wire.HEADER_SIZE_V1 if version == 1 else wire.HEADER_SIZE_V2
    for offset in range(hs, len(good)):
        frame = bytearray(good)
        frame[offset] ^= 1 << (offset % 8)
        with pytest.raises(ValueError, match="payload CRC"):
            wire.decode_depth_frame(bytes(frame))


def test_float32_round_trip_is_lossless_with_metadata():
    m = message()
    out = wire.decode_depth_frame(wire.encode_depth_frame(m))
    np.testing.assert_array_equal(out.depth_m, m.depth_m)  # NaN == NaN here
    assert out.depth_m.dtype == np.float32
    assert out.stamp_us == 12_345_678_901 and out.sequence == 42
    assert out.time_boot_ms == 12_345_678 and out.stamp_s == pytest.approx(12345.678901)
    assert out.intrinsics == m.intrinsics
    np.testing.assert_allclose(out.camera_to_body_translation_m, (0.1, -0.02, 0.05))
    np.testing.assert_allclose(out.camera_to_body_quat_wxyz, m.camera_to_body_quat_wxyz)
    for buf in (bytearray(wire.encode_depth_frame(m)),
                memoryview(wire.encode_depth_frame(m))):
        np.testing.assert_array_equal(wire.decode_depth_frame(buf).depth_m, m.depth_m)


def test_float32_reader_maps_inf_to_no_return_and_negatives_to_no_data():
    depth = np.full((6, 8), 2.0, dtype=np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = np.inf, -1.0, -np.inf
    out = wire.decode_depth_frame(wire.encode_depth_frame(message(depth)))
    assert math.isnan(out.depth_m[0, 0]) and out.depth_m[0, 1] == 0 and out.depth_m[0, 2] == 0


def test_uint16_round_trip_quantizes_to_the_scale():
    m = message()
    depth = m.depth_m.copy()
    depth[2, 3] = 70.0  # beyond what 16 bits of millimetres hold: sent as no return
    depth[3, 3] = -0.5  # invalid: no data
    m = wire.DepthFrameMessage(depth, m.stamp_us, m.sequence, m.intrinsics,
                               m.camera_to_body_translation_m, m.camera_to_body_quat_wxyz)
    data = wire.encode_depth_frame(m, dtype=wire.DTYPE_UINT16, depth_scale_m=0.001)
    assert len(data) == wire.HEADER_SIZE_V2 + 8 * 6 * 2
    out = wire.decode_depth_frame(data)
    ok = np.isfinite(depth) & (depth > 0) & (depth < 60)
    np.testing.assert_allclose(out.depth_m[ok], depth[ok], atol=0.0005 + 1e-6)
    assert math.isnan(out.depth_m[0, 0]) and math.isnan(out.depth_m[2, 3])
    assert out.depth_m[1, 2] == 0.0 and out.depth_m[3, 3] == 0.0


def test_a_uint16_depth_beyond_float32_decodes_as_no_return():
    # A header whose depth_scale_m is finite but huge: 5 units are 5e300 m, more than a
    # float32 holds. The pixel is no return (NaN), not an infinite depth, and no warning.
    import warnings

    m = message()
    data = _patched(wire.encode_depth_frame(m, dtype=wire.DTYPE_UINT16, depth_scale_m=1.0),
                    88, "<d", 1e300)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = wire.decode_depth_frame(data)
    assert not np.isinf(out.depth_m).any()
    units = np.frombuffer(data[_header_size(data):], dtype="<u2").reshape(m.depth_m.shape)
    assert np.isnan(out.depth_m[(units > 0) & (units < wire.UINT16_NO_RETURN)]).all()
    assert (out.depth_m[units == 0] == 0.0).all()


def test_to_depth_frame_recovers_the_camera_params():
    camera = CameraParams(width_px=160, height_px=120, hfov_deg=87.0, min_range_m=0.3,
                          max_range_m=6.0)
    out = wire.decode_depth_frame(wire.encode_depth_frame(message(
        np.ones((120, 160), dtype=np.float32), camera)))
    frame = out.to_depth_frame(rate_hz=30.0)
    assert frame.camera.hfov_deg == pytest.approx(87.0, abs=1e-9)
    assert (frame.camera.width_px, frame.camera.height_px) == (160, 120)
    assert frame.camera.min_range_m == 0.3 and frame.camera.max_range_m == 6.0
    assert frame.stamp_s == pytest.approx(out.stamp_s)
    odd = wire.DepthFrameMessage(out.depth_m, 0, 0, wire.CameraIntrinsics(
        160, 120, 80.0, 80.0, 70.0, 59.5, 0.1, 8.0), np.zeros(3), np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="principal point"):
        odd.to_depth_frame()
    rect = wire.DepthFrameMessage(out.depth_m, 0, 0, wire.CameraIntrinsics(
        160, 120, 80.0, 90.0, 79.5, 59.5, 0.1, 8.0), np.zeros(3), np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="square"):
        rect.to_depth_frame()


@pytest.mark.parametrize(("change", "why"), [
    ({"depth": np.ones((5, 8), dtype=np.float32)}, "shape"),
    ({"stamp_us": -1}, "stamp_us"),
    ({"stamp_us": 1.5}, "stamp_us"),
    ({"sequence": 2**32}, "sequence"),
    ({"camera_to_body_quat_wxyz": (1.0, 1.0, 0.0, 0.0)}, "unit quaternion"),
    ({"camera_to_body_translation_m": (math.nan, 0.0, 0.0)}, "translation"),
])
def test_encode_rejects_bad_messages(change, why):
    m = message()
    m = wire.DepthFrameMessage(change.get("depth", m.depth_m),
                               change.get("stamp_us", m.stamp_us),
                               change.get("sequence", m.sequence), m.intrinsics,
                               np.asarray(change.get("camera_to_body_translation_m",
                                                     m.camera_to_body_translation_m)),
                               np.asarray(change.get("camera_to_body_quat_wxyz",
                                                     m.camera_to_body_quat_wxyz)))
    with pytest.raises(ValueError, match=why):
        wire.encode_depth_frame(m)


def test_encode_rejects_unknown_dtype_bad_scale_and_unknown_version():
    with pytest.raises(ValueError, match="dtype"):
        wire.encode_depth_frame(message(), dtype=7)
    for version in (0, 3, True, 2.0, "2"):
        with pytest.raises(ValueError, match="version"):
            wire.encode_depth_frame(message(), version=version)
    with pytest.raises(ValueError, match="depth_scale_m"):
        wire.encode_depth_frame(message(), dtype=wire.DTYPE_UINT16, depth_scale_m=0.0)
    with pytest.raises(ValueError, match="fx_px"):
        wire.CameraIntrinsics(8, 6, -1.0, 1.0, 3.5, 2.5, 0.1, 8.0)
    with pytest.raises(ValueError, match="max_range_m"):
        wire.CameraIntrinsics(8, 6, 4.0, 4.0, 3.5, 2.5, 1.0, 0.5)


def _header_size(data: bytes | bytearray) -> int:
    return struct.unpack_from("<H", data, 6)[0]


def _resign(buf: bytearray) -> None:
    """Recompute the version-2 header CRC of ``buf`` in place (a no-op for version 1)."""
    if struct.unpack_from("<H", buf, 4)[0] == 2:
        struct.pack_into("<I", buf, wire.HEADER_CRC_OFFSET,
                         wire.header_crc32(bytes(buf[:_header_size(buf)])))


def _patched(data: bytes, offset: int, fmt: str, *values, fix_crc: bool = False,
             sign: bool = True) -> bytes:
    """``data`` with ``values`` packed at ``offset``; ``fix_crc``: recompute the payload CRC;
    ``sign``: recompute the version-2 header CRC (as a buggy encoder would), so the check of
    the field itself is what rejects it."""
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, *values)
    if fix_crc:
        struct.pack_into("<I", buf, 12, zlib.crc32(bytes(buf[_header_size(data):])))
    if sign:
        _resign(buf)
    return bytes(buf)


GOOD = wire.encode_depth_frame(message())
GOOD_V1 = wire.encode_depth_frame(message(), version=1)


def _bad_cases(good: bytes) -> list[tuple[bytes, str]]:
    hs = _header_size(good)
    return [
        (good[:100], "truncated"),
        (good[:-1], "payload"),
        (good + b"\x00", "payload"),
        (b"PNG\x00" + good[4:], "magic"),
        (_patched(good, 4, "<H", 3), "version 3 .*versions 1 and 2"),
        (_patched(good, 4, "<H", 0), "version 0"),
        (_patched(good, 6, "<H", 100), "header_size"),
        (_patched(good, 6, "<H", 151), "header_size"),
        (_patched(good, 6, "<H", 60000), "truncated"),
        (_patched(good, 36, "<B", 9), "dtype 9"),
        (_patched(good, 32, "<H", 9), "does not match"),
        (_patched(good, 32, "<H", 0), "outside"),
        (_patched(good, hs, "<f", 1.0), "payload CRC"),
        (_patched(good, 40, "<d", -5.0), "fx_px"),
        (_patched(good, 40, "<d", math.nan), "fx_px"),
        (_patched(good, 120, "<d", 2.0), "quaternion"),
        (_patched(good, 96, "<d", math.inf), "translation"),
        (_patched(good, 72, "<d", -1.0), "min_range_m"),
    ]


@pytest.mark.parametrize(("data", "why"), [
    (b"", "truncated"),
    (b"TFD", "truncated"),
    (GOOD[:155], "truncated.*version-2 header needs 160"),
    (GOOD_V1[:151], "truncated.*version-1 header needs 152"),
    (_patched(GOOD, 6, "<H", 152), "header_size 152 is below the version-2 header's 160"),
    (_patched(GOOD, 40, "<d", 5.0, sign=False), "header CRC"),
    (_patched(GOOD, 152, "<I", 0, sign=False), "header CRC"),
    (_patched(GOOD, 156, "<I", 1, sign=False), "header CRC"),
    (_patched(GOOD, 20, "<I", 1, sign=False), "header CRC"),  # flags are covered too
    *_bad_cases(GOOD),
    *_bad_cases(GOOD_V1),
])
def test_decode_rejects_bad_payloads_with_a_clear_reason(data, why):
    with pytest.raises(ValueError, match=why):
        wire.decode_depth_frame(data)


@pytest.mark.parametrize("version", [1, 2])
def test_a_longer_header_is_skipped_for_forward_compatibility(version):
    m = message()
    data = bytearray(wire.encode_depth_frame(m, version=version))
    hs = _header_size(data)
    extended = data[:hs] + b"future fields" + data[hs:]
    struct.pack_into("<H", extended, 6, hs + 13)
    _resign(extended)  # the version-2 header CRC covers the additions too
    np.testing.assert_array_equal(wire.decode_depth_frame(bytes(extended)).depth_m, m.depth_m)
    if version == 2:
        extended[hs] ^= 0x20  # a changed addition is a changed header
        with pytest.raises(ValueError, match="header CRC"):
            wire.decode_depth_frame(bytes(extended))


@given(st.binary(max_size=400))
def test_random_bytes_only_ever_raise_value_error(data):
    with pytest.raises(ValueError):
        wire.decode_depth_frame(data)
    with pytest.raises(ValueError):
        wire.decode_depth_frame(b"TFDF\x01\x00" + data)
    with pytest.raises(ValueError):
        wire.decode_depth_frame(b"TFDF\x02\x00" + data)


@given(st.sampled_from([GOOD, GOOD_V1]), st.integers(0, len(GOOD) - 1), st.integers(0, 255),
       st.integers(1, len(GOOD)))
def test_mutated_and_truncated_messages_never_raise_anything_but_value_error(good, pos, byte,
                                                                           cut):
    pos, cut = pos % len(good), min(cut, len(good))
    buf = bytearray(good)
    buf[pos] = byte
    for data in (bytes(buf), bytes(buf[:cut])):
        try:
            out = wire.decode_depth_frame(data)
        except ValueError:
            continue
        assert out.depth_m.shape == (out.intrinsics.height_px, out.intrinsics.width_px)


@given(st.integers(1, 12), st.integers(1, 12), st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1),
       st.sampled_from([wire.DTYPE_FLOAT32, wire.DTYPE_UINT16]), st.sampled_from([1, 2]))
def test_round_trips_any_size_stamp_dtype_and_version(w, h, stamp, seq, dtype, version):
    rng = np.random.default_rng(w * 100 + h)
    depth = rng.uniform(0.1, 8.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = np.nan
    camera = CameraParams(width_px=w, height_px=h)
    m = message(depth, camera, stamp_us=stamp, sequence=seq)
    out = wire.decode_depth_frame(wire.encode_depth_frame(m, dtype=dtype, version=version))
    assert out.stamp_us == stamp and out.sequence == seq
    assert np.array_equal(np.isnan(out.depth_m), np.isnan(depth))
    tol = 0.0 if dtype == wire.DTYPE_FLOAT32 else 0.0005 + 1e-6
    np.testing.assert_allclose(out.depth_m[~np.isnan(depth)], depth[~np.isnan(depth)], atol=tol)
