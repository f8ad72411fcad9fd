"""The versioned wire format of depth frames: bytes <-> depth image + metadata.

A depth camera (the SITL's renderer, or a real camera driver) publishes one message per frame on
the zenoh key ``tacflight/<vehicle-id>/camera/depth``; the daemon decodes it with
:func:`decode_depth_frame`. Pure: numpy and the standard library only, no clocks, no I/O.

Version 2 layout (all little-endian; a 160-byte header, then the payload)::

    offset size type     field
       0    4  bytes    magic, b"TFDF"
       4    2  uint16   version (2; 1 for the older layout below)
       6    2  uint16   header_size: offset of the payload (160 in version 2; a reader skips
                        any bytes between 160 and header_size, room for compatible additions)
       8    4  uint32   payload_size [bytes] = width * height * bytes per pixel
      12    4  uint32   payload_crc32: zlib.crc32 of the payload
      16    4  uint32   sequence: frame counter of the publisher (wraps at 2^32)
      20    4  uint32   flags: reserved, written as 0, ignored by readers
      24    8  uint64   stamp_us: capture time on the vehicle's clock [µs since boot], the clock
                        of MAVLink's time_boot_ms (time_boot_ms = stamp_us // 1000)
      32    2  uint16   width [px], 1 .. 4096 (:data:`MAX_SIDE_PX`)
      34    2  uint16   height [px], 1 .. 4096
      36    1  uint8    dtype: 1 = float32 metres, 2 = uint16 in units of depth_scale_m
      37    3  -        reserved, 0
      40    8  float64  fx [px]    focal lengths and principal point of the pinhole model:
      48    8  float64  fy [px]    pixel (u, v) (column, row; (0, 0) the centre of the top-left
      56    8  float64  cx [px]    pixel) sees the camera-frame ray
      64    8  float64  cy [px]    [1, -(u - cx) / fx, -(v - cy) / fy]
      72    8  float64  min_range_m: nearer returns are reported as 0 (no data)
      80    8  float64  max_range_m: farther surfaces are reported as no return
      88    8  float64  depth_scale_m: metres per unit of a uint16 pixel (1.0 for float32)
      96   24  float64  camera-to-body translation (x, y, z) [m]: the camera's optical centre in
                        the body frame (x forward, y left, z up)
     120   32  float64  camera-to-body rotation, unit quaternion (w, x, y, z): rotates camera
                        axes into body axes
     152    4  uint32   header_crc32: zlib.crc32 of the header bytes 0 .. header_size - 1 with
                        these four bytes taken as 0 (so it covers any skipped additions too)
     156    4  -        reserved: written as 0, ignored by readers (but covered by the header
                        CRC); they keep the payload 8-byte aligned
     160    -  payload  height rows of width pixels, row 0 the top of the image, row-major

Why a new 4-byte field at 152 rather than reusing an existing one: the 3 reserved bytes at 37
cannot hold a CRC-32, and ``flags`` stays free for its purpose; appending keeps every version-1
offset unchanged, so only the CRC and the payload offset differ. The payload keeps its own CRC
(payload_crc32), so a reader can tell a corrupted header from a corrupted payload.

Version 1 (still read, no longer written by default): the same layout up to offset 152, where
the payload starts (header_size 152; a reader skips bytes between 152 and header_size). It has
no header_crc32: only the payload is checked, so a flipped bit in the intrinsics, range limits,
extrinsics, stamp or sequence of a version-1 frame decodes as a valid but wrong frame (only the
sanity checks of the values can catch it). Versions 1 and 2 differ in two bits, so one flipped
bit cannot turn a version-2 frame into an unchecked version-1 one (a whole byte overwritten
with 1 can: the frame is then as unchecked as any version-1 frame).

The camera frame is tacflight's (DESIGN.md): x along the optical axis, y left, z up, so the
identity rotation is a camera looking along body x. A driver whose extrinsics are given for the
OpenCV optical frame (x right, y down, z forward) composes them with the constant rotation
``R_optical_to_tacflight = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]``.

Pixel values: depth in metres along the optical axis (not the range along the ray). float32:
NaN means no return within max_range_m, 0 means no data (too close, invalid); a reader takes
+inf as no return and negative values as no data. uint16: 0 means no data, 65535 no return,
any other value v is v * depth_scale_m metres (read as no return if that exceeds float32).

Version policy: a change a reader of an earlier version could misread gets a new version
number (version 2 added the header CRC and moved the payload); an addition a reader can skip
(new header bytes before header_size) does not. :func:`encode_depth_frame` writes version 2 by
default (``version=1`` for a reader that only knows version 1); :func:`decode_depth_frame` reads
both, and rejects any other version with a ``ValueError`` naming it and the versions it reads.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from tacflight.messages import DepthFrame
from tacflight.params import MAX_IMAGE_SIDE_PX, CameraParams

MAGIC = b"TFDF"
"""The first four bytes of every depth-frame message."""

VERSION = 2
"""The version this module writes by default."""

VERSIONS = (1, 2)
"""The versions this module reads (and can write)."""

DTYPE_FLOAT32 = 1
"""Pixel encoding: float32 metres."""

DTYPE_UINT16 = 2
"""Pixel encoding: uint16 in units of ``depth_scale_m``."""

UINT16_NO_RETURN = 0xFFFF
"""The uint16 value of a pixel with no return within range."""

MAX_SIDE_PX = MAX_IMAGE_SIDE_PX
"""Largest width or height accepted [px] (4096, as :class:`tacflight.params.CameraParams`)."""

_HEADER_V1 = struct.Struct("<4sHHIIIIQHHB3x14d")
HEADER_SIZE_V1 = _HEADER_V1.size
"""Size of the version-1 header [bytes] (152)."""

HEADER_CRC_OFFSET = HEADER_SIZE_V1
"""Offset of the version-2 header_crc32 [bytes] (152)."""

_HEADER_CRC = struct.Struct("<I4x")
HEADER_SIZE_V2 = HEADER_SIZE_V1 + _HEADER_CRC.size
"""Size of the version-2 header [bytes] (160)."""

HEADER_SIZE = HEADER_SIZE_V2
"""Size of the header this module writes by default (version 2) [bytes] (160)."""

_KNOWN_HEADER_SIZE = {1: HEADER_SIZE_V1, 2: HEADER_SIZE_V2}
_ZERO_CRC = bytes(4)

_PREFIX = struct.Struct("<4sH")
_ITEMSIZE = {DTYPE_FLOAT32: 4, DTYPE_UINT16: 2}
_NUMPY_DTYPE: dict[int, str] = {DTYPE_FLOAT32: "<f4", DTYPE_UINT16: "<u2"}
_QUAT_NORM_TOL = 1e-3
_INTRINSICS_TOL_PX = 0.5
"""How far (in pixels) exact intrinsics may be from what CameraParams can represent
(square pixels, centred principal point) for :meth:`DepthFrameMessage.to_depth_frame`."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics and range limits of a depth frame.

    ``width_px``, ``height_px``: image size [px]. ``fx_px``, ``fy_px``: focal lengths [px].
    ``cx_px``, ``cy_px``: principal point [px] (pixel centres at integers, (0, 0) top-left).
    ``min_range_m``, ``max_range_m``: the range limits the frame was taken with [m].
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    min_range_m: float
    max_range_m: float

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not (
                    1 <= value <= MAX_SIDE_PX):
                raise ValueError(f"intrinsics {name} must be an integer in [1, {MAX_SIDE_PX}], "
                                 f"got {value!r}")
        for name in ("fx_px", "fy_px"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"intrinsics {name} must be finite and > 0, got {value!r}")
        for name in ("cx_px", "cy_px"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"intrinsics {name} must be finite, got {getattr(self, name)!r}")
        lo, hi = float(self.min_range_m), float(self.max_range_m)
        if not (math.isfinite(lo) and lo >= 0.0):
            raise ValueError(f"intrinsics min_range_m must be finite and >= 0, got {lo!r}")
        if not (math.isfinite(hi) and hi > lo):
            raise ValueError(f"intrinsics max_range_m must be finite and > min_range_m ({lo!r}), "
                             f"got {hi!r}")

    @staticmethod
    def from_camera(camera: CameraParams) -> CameraIntrinsics:
        """The intrinsics of a :class:`~tacflight.params.CameraParams` (square pixels,
        centred principal point)."""
        return CameraIntrinsics(camera.width_px, camera.height_px, camera.fx_px, camera.fx_px,
                                camera.cx_px, camera.cy_px, camera.min_range_m,
                                camera.max_range_m)


@dataclass(frozen=True)
class DepthFrameMessage:
    """One decoded depth-frame message (the module docstring gives the wire layout).

    ``depth_m``: (height, width) float32 [m] along the optical axis, NaN = no return within
    range, 0 = no data. ``stamp_us``: capture time [µs since vehicle boot] (MAVLink's
    time_boot_ms clock). ``sequence``: the publisher's frame counter. ``intrinsics``: pinhole
    model and range limits. ``camera_to_body_translation_m`` (3,) [m] and
    ``camera_to_body_quat_wxyz`` (4,): the camera's pose in the body frame (x forward, y left,
    z up); the quaternion rotates camera axes into body axes.
    """

    depth_m: np.ndarray
    stamp_us: int
    sequence: int
    intrinsics: CameraIntrinsics
    camera_to_body_translation_m: np.ndarray
    camera_to_body_quat_wxyz: np.ndarray

    @property
    def stamp_s(self) -> float:
        """Capture time [s since vehicle boot]."""
        return self.stamp_us * 1e-6

    @property
    def time_boot_ms(self) -> int:
        """Capture time as MAVLink's time_boot_ms [ms]."""
        return self.stamp_us // 1000

    @staticmethod
    def from_depth_frame(
        frame: DepthFrame,
        *,
        stamp_us: int,
        sequence: int = 0,
        camera_to_body_translation_m: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        camera_to_body_quat_wxyz: np.ndarray | tuple[float, ...] = (1.0, 0.0, 0.0, 0.0),
    ) -> DepthFrameMessage:
        """Wrap a :class:`~tacflight.messages.DepthFrame` (its ``stamp_s`` is not used:
        ``stamp_us`` is the vehicle-clock capture time) with its metadata."""
        return DepthFrameMessage(
            depth_m=np.asarray(frame.depth_m, dtype=np.float32),
            stamp_us=int(stamp_us),
            sequence=int(sequence),
            intrinsics=CameraIntrinsics.from_camera(frame.camera),
            camera_to_body_translation_m=np.asarray(camera_to_body_translation_m, dtype=float),
            camera_to_body_quat_wxyz=np.asarray(camera_to_body_quat_wxyz, dtype=float),
        )

    def to_depth_frame(self, rate_hz: float = 15.0) -> DepthFrame:
        """The :class:`~tacflight.messages.DepthFrame` the mapping takes, stamped with the
        capture time [s since vehicle boot].

        Its :class:`~tacflight.params.CameraParams` has square pixels and a centred principal
        point; raises ``ValueError`` if the exact intrinsics are further than half a pixel
        from that (fy vs fx over the image, cx, cy vs the centre). ``rate_hz`` [Hz] is only
        recorded in the CameraParams.
        """
        k = self.intrinsics
        w, h = k.width_px, k.height_px
        centre_u, centre_v = 0.5 * (w - 1), 0.5 * (h - 1)
        if abs(k.cx_px - centre_u) > _INTRINSICS_TOL_PX or abs(k.cy_px - centre_v) > \
                _INTRINSICS_TOL_PX:
            raise ValueError(f"depth frame principal point ({k.cx_px:.3f}, {k.cy_px:.3f}) is not "
                             f"the image centre ({centre_u}, {centre_v}); CameraParams cannot "
                             f"represent it")
        if abs(k.fy_px - k.fx_px) * 0.5 * max(w, h) / k.fx_px > _INTRINSICS_TOL_PX:
            raise ValueError(f"depth frame pixels are not square (fx {k.fx_px:.4f}, fy "
                             f"{k.fy_px:.4f}); CameraParams cannot represent them")
        hfov_deg = math.degrees(2.0 * math.atan(0.5 * w / k.fx_px))
        camera = CameraParams(width_px=int(w), height_px=int(h), hfov_deg=hfov_deg,
                              max_range_m=k.max_range_m, min_range_m=k.min_range_m,
                              rate_hz=rate_hz)
        return DepthFrame(depth_m=self.depth_m, camera=camera, stamp_s=self.stamp_s)


def _check_u32(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not (
            0 <= int(value) < 2**32):
        raise ValueError(f"{name} must be an integer in [0, 2^32), got {value!r}")
    return int(value)


def _unit_quat(name: str, value: np.ndarray) -> np.ndarray:
    q = np.asarray(value, dtype=float).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be 4 finite numbers (w, x, y, z), got {value!r}")
    with np.errstate(over="ignore"):  # entries near 1e308: the norm is inf, rejected below
        norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > _QUAT_NORM_TOL:
        raise ValueError(f"{name} must be a unit quaternion, its norm is {norm:.6f}")
    return q / norm


def header_crc32(header: bytes | bytearray | memoryview) -> int:
    """The version-2 header_crc32 of ``header`` (the bytes from the magic up to header_size):
    zlib.crc32 with the four CRC bytes at :data:`HEADER_CRC_OFFSET` taken as 0."""
    crc = zlib.crc32(header[:HEADER_CRC_OFFSET])
    crc = zlib.crc32(_ZERO_CRC, crc)
    return zlib.crc32(header[HEADER_CRC_OFFSET + 4:], crc)


def encode_depth_frame(message: DepthFrameMessage, *, dtype: int = DTYPE_FLOAT32,
                       depth_scale_m: float = 0.001, version: int = VERSION) -> bytes:
    """Serialize ``message`` as a depth-frame message (module docstring), version 2 by default.

    ``dtype``: :data:`DTYPE_FLOAT32` (default, lossless) or :data:`DTYPE_UINT16` (half the
    size, quantized to ``depth_scale_m`` [m], default 1 mm; depths that do not fit are sent as
    no return). ``version``: 2 (default, header CRC) or 1 (no header CRC, for readers that only
    know version 1). Raises ``ValueError`` naming the field for a depth image whose shape does
    not match the intrinsics, a stamp or sequence out of range, a non-unit quaternion or
    non-finite translation, an unknown dtype, a bad scale or an unknown version.
    """
    if isinstance(version, bool) or not isinstance(version, int | np.integer) or \
            version not in VERSIONS:
        raise ValueError(f"version must be one of {VERSIONS}, got {version!r}")
    k = message.intrinsics
    depth = np.asarray(message.depth_m)
    if depth.shape != (k.height_px, k.width_px):
        raise ValueError(f"depth_m has shape {depth.shape}, the intrinsics say "
                         f"({k.height_px}, {k.width_px})")
    stamp = message.stamp_us
    if isinstance(stamp, bool) or not isinstance(stamp, int | np.integer) or not (
            0 <= int(stamp) < 2**64):
        raise ValueError(f"stamp_us must be an integer in [0, 2^64), got {stamp!r}")
    sequence = _check_u32("sequence", message.sequence)
    t = np.asarray(message.camera_to_body_translation_m, dtype=float).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"camera_to_body_translation_m must be 3 finite numbers, got "
                         f"{message.camera_to_body_translation_m!r}")
    q = _unit_quat("camera_to_body_quat_wxyz", message.camera_to_body_quat_wxyz)
    if dtype == DTYPE_FLOAT32:
        scale = 1.0
        values = depth.astype(np.float32)
        values[np.isposinf(values)] = np.nan
        payload = values.astype("<f4", copy=False).tobytes()
    elif dtype == DTYPE_UINT16:
        scale = float(depth_scale_m)
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"depth_scale_m must be finite and > 0, got {depth_scale_m!r}")
        d = depth.astype(np.float64)
        with np.errstate(invalid="ignore"):
            units = np.rint(d / scale)
            no_return = ~np.isfinite(d) | (units >= UINT16_NO_RETURN)
            no_data = ~no_return & (units <= 0)
        out = np.where(no_return | no_data, 0, units).astype(np.int64)
        out[no_return] = UINT16_NO_RETURN
        payload = out.astype("<u2").tobytes()
    else:
        raise ValueError(f"dtype must be {DTYPE_FLOAT32} (float32) or {DTYPE_UINT16} (uint16), "
                         f"got {dtype!r}")
    header_size = _KNOWN_HEADER_SIZE[version]
    header = _HEADER_V1.pack(
        MAGIC, version, header_size, len(payload), zlib.crc32(payload), sequence, 0, int(stamp),
        k.width_px, k.height_px, dtype,
        float(k.fx_px), float(k.fy_px), float(k.cx_px), float(k.cy_px),
        float(k.min_range_m), float(k.max_range_m), scale, *t.tolist(), *q.tolist())
    if version >= 2:
        header += _HEADER_CRC.pack(0)
        header = header[:HEADER_CRC_OFFSET] + struct.pack("<I", header_crc32(header)) + \
            header[HEADER_CRC_OFFSET + 4:]
    return header + payload


def decode_depth_frame(data: bytes | bytearray | memoryview) -> DepthFrameMessage:
    """Parse a depth-frame message (module docstring) into a :class:`DepthFrameMessage`.

    Reads versions 1 and 2. Raises ``ValueError`` with the reason for anything that is not a
    well-formed message: too short, wrong magic, an unknown version, a header or payload size
    that does not add up, a header CRC mismatch (version 2; version 1 has no header CRC), a
    payload CRC mismatch, an unknown dtype, bad intrinsics or a non-unit quaternion. The depth
    image is a fresh float32 array (NaN = no return, 0 = no data).
    """
    buf = memoryview(data)
    if buf.format != "B" or buf.ndim != 1:
        buf = buf.cast("B")
    if len(buf) < _PREFIX.size:
        raise ValueError(f"depth frame truncated: {len(buf)} bytes, not even a header")
    magic, version = _PREFIX.unpack_from(buf, 0)
    if magic != MAGIC:
        raise ValueError(f"not a depth frame: magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version not in VERSIONS:
        raise ValueError(f"unsupported depth-frame wire version {version} (this decoder reads "
                         f"versions {' and '.join(str(v) for v in VERSIONS)})")
    known_size = _KNOWN_HEADER_SIZE[version]
    if len(buf) < known_size:
        raise ValueError(f"depth frame truncated: {len(buf)} bytes, the version-{version} "
                         f"header needs {known_size}")
    (_, _, header_size, payload_size, crc, sequence, _flags, stamp_us, width, height, dtype,
     fx, fy, cx, cy, min_range, max_range, scale, tx, ty, tz, qw, qx, qy, qz) = \
        _HEADER_V1.unpack_from(buf, 0)
    if header_size < known_size:
        raise ValueError(f"depth frame header_size {header_size} is below the version-{version} "
                         f"header's {known_size}")
    if len(buf) < header_size:
        raise ValueError(f"depth frame truncated: {len(buf)} bytes, header_size says "
                         f"{header_size}")
    if version >= 2:
        (stored_header_crc,) = _HEADER_CRC.unpack_from(buf, HEADER_CRC_OFFSET)
        if header_crc32(buf[:header_size]) != stored_header_crc:
            raise ValueError("depth frame header CRC mismatch (corrupted header)")
    if len(buf) - header_size != payload_size:
        raise ValueError(f"depth frame payload is {len(buf) - header_size} bytes, payload_size "
                         f"says {payload_size} (truncated or padded)")
    if dtype not in _ITEMSIZE:
        raise ValueError(f"depth frame dtype {dtype} is unknown (1 = float32, 2 = uint16)")
    if not (1 <= width <= MAX_SIDE_PX and 1 <= height <= MAX_SIDE_PX):
        raise ValueError(f"depth frame size {width}x{height} is outside [1, {MAX_SIDE_PX}]")
    expected = width * height * _ITEMSIZE[dtype]
    if payload_size != expected:
        raise ValueError(f"depth frame payload_size {payload_size} does not match {width}x"
                         f"{height} pixels of dtype {dtype} ({expected} bytes)")
    payload = buf[header_size:]
    if zlib.crc32(payload) != crc:
        raise ValueError("depth frame payload CRC mismatch (corrupted payload)")
    intrinsics = CameraIntrinsics(int(width), int(height), fx, fy, cx, cy, min_range, max_range)
    translation = np.array([tx, ty, tz])
    if not np.all(np.isfinite(translation)):
        raise ValueError(f"depth frame camera-to-body translation is not finite: {translation}")
    quat = _unit_quat("depth frame camera-to-body quaternion", np.array([qw, qx, qy, qz]))
    raw = np.frombuffer(payload, dtype=np.dtype(_NUMPY_DTYPE[dtype])).reshape(height, width)
    if dtype == DTYPE_FLOAT32:
        depth = raw.astype(np.float32)
        with np.errstate(invalid="ignore"):
            depth[np.isposinf(depth)] = np.nan
            depth[depth < 0] = 0.0
    else:
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"depth frame depth_scale_m must be finite and > 0, got {scale!r}")
        with np.errstate(over="ignore"):
            depth = (raw.astype(np.float64) * scale).astype(np.float32)
        # A depth beyond float32 (a huge depth_scale_m) is no return, as +inf in a float32
        # frame; it would otherwise reach the map as an infinite range.
        depth[(raw == UINT16_NO_RETURN) | np.isinf(depth)] = np.nan
    return DepthFrameMessage(depth_m=depth, stamp_us=int(stamp_us), sequence=int(sequence),
                             intrinsics=intrinsics, camera_to_body_translation_m=translation,
                             camera_to_body_quat_wxyz=quat)
