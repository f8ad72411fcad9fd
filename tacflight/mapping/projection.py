"""The pinhole model of the forward-facing depth camera, shared by the map and the renderer.

Camera axes are the body's: x forward along the optical axis, y left, z up. Pixel (u, v),
u the column (0 at the left) and v the row (0 at the top), looks along

    d(u, v) = [1, -(u - cx) / fx, -(v - cy) / fy]

so the depth of a point (metres along the optical axis) is its x coordinate in the camera
frame, and its range (Euclidean distance from the optical centre) is depth · |d(u, v)|.
"""

from __future__ import annotations

import functools

import numpy as np

from tacflight.params import CameraParams


@functools.lru_cache(maxsize=8)
def pixel_rays(camera: CameraParams) -> np.ndarray:
    """Ray directions (H, W, 3) in camera axes, scaled so their x component is 1.

    Read-only; multiplying by a depth gives the camera-frame point of each pixel.
    """
    u = np.arange(camera.width_px, dtype=np.float64)
    v = np.arange(camera.height_px, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    rays = np.stack(
        [
            np.ones_like(uu),
            -(uu - camera.cx_px) / camera.fx_px,
            -(vv - camera.cy_px) / camera.fx_px,
        ],
        axis=-1,
    )
    rays.setflags(write=False)
    return rays


@functools.lru_cache(maxsize=8)
def range_per_depth(camera: CameraParams) -> np.ndarray:
    """|d(u, v)| (H, W): the range of a pixel's point per metre of depth. Read-only."""
    scale = np.linalg.norm(pixel_rays(camera), axis=-1)
    scale.setflags(write=False)
    return scale


def project(camera: CameraParams, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (u, v), each (N,), of camera-frame points (N, 3) [m].

    Points at or behind the optical centre (x <= 0) give NaN.
    """
    x = points_cam[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(x > 0, 1.0 / x, np.nan)
    u = camera.cx_px - camera.fx_px * points_cam[:, 1] * inv
    v = camera.cy_px - camera.fx_px * points_cam[:, 2] * inv
    return u, v
