"""The forward-facing depth camera: renders a world's boxes and walls into depth images.

The camera sits at the pose's position with the pose's axes (x the optical axis, y left, z up,
DESIGN.md). Pixel (u, v) looks along the ray ``d = [1, -(u - cx)/fx, -(v - cy)/fx]`` in camera
axes (:func:`tacflight.mapping.projection.pixel_rays`), ``R @ d`` in the world, so the ray
parameter ``t`` of the first hit is the depth (metres along the optical axis) and ``t · |d|``
its range.

Rendering is exact ray casting, vectorized over pixels: every pixel first hits where it leaves
the bounds box (the inside of the outer walls, floor and ceiling; a slab test over the whole
image), then, front to back, for each box whose nearest point is within range, the rectangle of
the image its visible part (clipped to the half space in front of the camera) projects to is
found from its corners, and unless everything in that rectangle is already nearer than the
box can be, a slab test on just those pixels keeps the nearer hit.

Range limits act on the range, as a real sensor's do: a pixel whose range is above
``max_range_m`` is NaN (no return: the map clears the ray up to the maximum range), and one whose
range is below ``min_range_m`` is 0, the "no data" value of real depth cameras (the map takes
no measurement from it: a surface too close to see must not be cleared through).

Optional noise: Gaussian with σ(d) = ``noise_std_m`` · d² added to the depth (from a seeded
:class:`numpy.random.Generator`; one normal draw per pixel per frame whatever the scene, so a
seed fixes the whole sequence), after which the range limits are applied again.

A camera inside or touching a solid (``World.obstacle_distance == 0``) sees nothing: every pixel
is 0 (its true depth, 0, is below any minimum range). Surfaces closer than 1 µm in front of
the optical centre are not rendered (they would be below the minimum range of any real camera).
"""

from __future__ import annotations

import numpy as np

from sitl.world import World
from tacflight.mapping.projection import pixel_rays, range_per_depth
from tacflight.messages import DepthFrame, Pose
from tacflight.params import CameraParams

NEAR_PLANE_M = 1e-6
"""Boxes are clipped to camera x >= this [m] before projecting their corners."""

_TINY = 1e-30
"""Ray direction components that are exactly 0 are replaced by this, so that 1/d is finite and
the slab test needs no special case (a ray parallel to a slab is inside it or not)."""

_EDGES = np.array(
    [(c, c | (1 << a)) for c in range(8) for a in range(3) if not c & (1 << a)], dtype=int
)
"""The 12 edges of a box as pairs of corner indices (corner bit a set = max on axis a)."""


class DepthCamera:
    """A pinhole depth camera rendering a :class:`~sitl.world.World`.

    ``params``: intrinsics, range limits and noise. ``world``: what it sees. ``seed``: seed of
    the noise generator (``None``: fresh entropy); two cameras with the same seed, world and
    poses render the same images.
    """

    def __init__(self, params: CameraParams, world: World, seed: int | None = None) -> None:
        self._params = params
        self._world = world
        self._rng = np.random.default_rng(seed)
        self._rays = pixel_rays(params)  # (H, W, 3), camera axes, x = 1
        self._range_per_depth = range_per_depth(params)  # (H, W)
        self._max_range_per_depth = float(self._range_per_depth.max())
        self._bounds_lo = np.asarray(world.bounds_min_m, dtype=float)
        self._bounds_hi = np.asarray(world.bounds_max_m, dtype=float)
        self._boxes_lo, self._boxes_hi = world.box_arrays
        self._corners = np.array([b.corners_m for b in world.boxes]).reshape(-1, 8, 3)

    @property
    def params(self) -> CameraParams:
        """The camera's intrinsics, range limits and noise."""
        return self._params

    @property
    def world(self) -> World:
        """The world the camera renders."""
        return self._world

    def render(self, pose: Pose) -> np.ndarray:
        """Depth image (H, W) float32 [m] along the optical axis seen from ``pose``.

        ``pose``: camera position ENU [m] and attitude (camera axes to world). NaN where no
        surface is within ``max_range_m`` of range, 0 where the nearest surface is closer than
        ``min_range_m`` (after noise, if any). Row 0 is the top of the image, column 0 its
        left.
        """
        depth = self._true_depth(pose)
        depth = self._apply_limits(depth)
        if self._params.noise_std_m > 0:
            noise = self._rng.standard_normal(depth.shape)
            depth = depth + noise * (self._params.noise_std_m * depth * depth)
            depth = self._apply_limits(depth)
        return depth.astype(np.float32)

    def frame(self, pose: Pose, stamp_s: float = 0.0) -> DepthFrame:
        """:meth:`render` wrapped as a :class:`~tacflight.messages.DepthFrame` stamped
        ``stamp_s`` [s]."""
        return DepthFrame(depth_m=self.render(pose), camera=self._params, stamp_s=float(stamp_s))

    # ----------------------------------------------------------------------------------------

    def _apply_limits(self, depth: np.ndarray) -> np.ndarray:
        """NaN where the range (depth · |d|) exceeds max_range_m, 0 where it is below
        min_range_m or the depth is <= 0."""
        rng = depth * self._range_per_depth
        with np.errstate(invalid="ignore"):
            too_close = (depth <= 0) | (rng < self._params.min_range_m)  # NaN stays NaN
            too_far = rng > self._params.max_range_m
        return np.where(too_close, 0.0, np.where(too_far, np.nan, depth))

    def _true_depth(self, pose: Pose) -> np.ndarray:
        """Noise-free depth (H, W) float64 [m] of the first solid hit; +inf for no hit, 0 when
        the camera is inside or on a solid."""
        h, w = self._params.height_px, self._params.width_px
        origin = np.asarray(pose.position_enu_m, dtype=float).reshape(3)
        rot = pose.rotation()
        if float(self._world.obstacle_distance(origin)) <= 0.0:
            return np.zeros((h, w))
        # World-frame rays (x_cam = 1), one (H, W) plane per axis: reductions over a trailing
        # axis of 3 are slow in numpy, element-wise operations on planes are not.
        dirs = np.einsum("ij,hwj->ihw", rot, self._rays)
        dirs[dirs == 0.0] = _TINY
        inv = 1.0 / dirs  # (3, H, W)
        # Leaving the bounds box from inside: the nearest positive slab exit over the axes.
        lo_rel = self._bounds_lo - origin
        hi_rel = self._bounds_hi - origin
        depth = np.full((h, w), np.inf)
        for ax in range(3):
            np.minimum(depth, np.where(inv[ax] > 0, hi_rel[ax], lo_rel[ax]) * inv[ax], out=depth)
        if not len(self._boxes_lo):
            return depth
        max_range = self._params.max_range_m
        gap = np.maximum(np.maximum(self._boxes_lo - origin, origin - self._boxes_hi), 0.0)
        near = np.sqrt(np.einsum("ij,ij->i", gap, gap))
        # Front to back, so that boxes hidden behind nearer ones are skipped: a box's depth
        # anywhere is at least its distance divided by the largest range per depth.
        min_depth = near / self._max_range_per_depth
        boxes_lo_rel = self._boxes_lo - origin
        boxes_hi_rel = self._boxes_hi - origin
        for b in np.argsort(near, kind="stable"):
            if near[b] > max_range:
                break
            rect = self._screen_rect(self._corners[b], origin, rot)
            if rect is None:
                continue
            v0, v1, u0, u1 = rect
            sub_depth = depth[v0:v1, u0:u1]
            if sub_depth.max() <= min_depth[b]:
                continue
            t_near = np.full(sub_depth.shape, -np.inf)
            t_far = np.full(sub_depth.shape, np.inf)
            for ax in range(3):
                sub_inv = inv[ax, v0:v1, u0:u1]
                t1 = boxes_lo_rel[b, ax] * sub_inv
                t2 = boxes_hi_rel[b, ax] * sub_inv
                np.maximum(t_near, np.minimum(t1, t2), out=t_near)
                np.minimum(t_far, np.maximum(t1, t2), out=t_far)
            hit = (t_near <= t_far) & (t_far >= 0.0)
            t_hit = np.where(hit, np.maximum(t_near, 0.0), np.inf)
            np.minimum(sub_depth, t_hit, out=sub_depth)
        return depth

    def _screen_rect(
        self, corners: np.ndarray, origin: np.ndarray, rot: np.ndarray
    ) -> tuple[int, int, int, int] | None:
        """Pixel rows v0:v1 and columns u0:u1 that can see a box (its 8 corners (8, 3) ENU [m]),
        or None if it lies wholly behind the camera. The box is clipped to camera x >=
        :data:`NEAR_PLANE_M` (corners in front, plus the points where its edges cross that
        plane) and the bounding rectangle of the projected points, widened by a pixel, taken."""
        cam = (corners - origin) @ rot  # (8, 3) camera coordinates
        x = cam[:, 0]
        front = x >= NEAR_PLANE_M
        if not front.any():
            return None
        points = cam[front]
        i, j = _EDGES[:, 0], _EDGES[:, 1]
        crossing = front[i] != front[j]
        if crossing.any():
            ci, cj = cam[i[crossing]], cam[j[crossing]]
            s = (NEAR_PLANE_M - ci[:, 0]) / (cj[:, 0] - ci[:, 0])
            points = np.concatenate([points, ci + s[:, None] * (cj - ci)])
        p = self._params
        u = p.cx_px - p.fx_px * points[:, 1] / points[:, 0]
        v = p.cy_px - p.fx_px * points[:, 2] / points[:, 0]
        w, h = p.width_px, p.height_px
        u0 = int(np.clip(np.floor(u.min()) - 1, 0, w))
        u1 = int(np.clip(np.ceil(u.max()) + 2, 0, w))
        v0 = int(np.clip(np.floor(v.min()) - 1, 0, h))
        v1 = int(np.clip(np.ceil(v.max()) + 2, 0, h))
        if u1 <= u0 or v1 <= v0:
            return None
        return v0, v1, u0, u1
