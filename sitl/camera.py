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
        self._rays_yz = (np.ascontiguousarray(self._rays[..., 1]),
                         np.ascontiguousarray(self._rays[..., 2]))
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
        lo_rel = self._bounds_lo - origin
        hi_rel = self._bounds_hi - origin
        # Inside or on a solid (World.obstacle_distance(origin) <= 0, computed here at once for
        # all boxes): nothing to see.
        n_boxes = len(self._boxes_lo)
        near = np.zeros(0)
        if n_boxes:
            gap = np.maximum(np.maximum(self._boxes_lo - origin, origin - self._boxes_hi), 0.0)
            near = np.sqrt(np.einsum("ij,ij->i", gap, gap))
        if min(float(np.min(-lo_rel)), float(np.min(hi_rel))) <= 0.0 or (
                n_boxes and float(near.min()) <= 0.0):
            return np.zeros((h, w))
        # World-frame rays (x_cam = 1), one (H, W) plane per axis: reductions over a trailing
        # axis of 3 are slow in numpy, element-wise operations on planes are not.
        ry, rz = self._rays_yz
        dirs = np.empty((3, h, w))
        for ax in range(3):
            np.multiply(ry, rot[ax, 1], out=dirs[ax])
            dirs[ax] += rz * rot[ax, 2]
            dirs[ax] += rot[ax, 0]
        dirs[dirs == 0.0] = _TINY
        inv = np.divide(1.0, dirs, out=dirs)  # (3, H, W)
        # Leaving the bounds box from inside: the nearest positive slab exit over the axes.
        # The camera is strictly inside (lo_rel < 0 < hi_rel), so of hi_rel/d and lo_rel/d
        # the exit is the positive one, the larger: max() picks the same product that a
        # test of the sign of 1/d would.
        depth = np.maximum(hi_rel[0] * inv[0], lo_rel[0] * inv[0])
        for ax in (1, 2):
            np.minimum(depth, np.maximum(hi_rel[ax] * inv[ax], lo_rel[ax] * inv[ax]), out=depth)
        if not n_boxes:
            return depth
        max_range = self._params.max_range_m
        # Front to back, so that boxes hidden behind nearer ones are skipped: a box's depth
        # anywhere is at least its distance divided by the largest range per depth.
        order = np.argsort(near, kind="stable")
        order = order[near[order] <= max_range]
        if not len(order):
            return depth
        rects = self._screen_rects(self._corners[order], origin, rot)
        min_depth = (near / self._max_range_per_depth)[order].tolist()
        lo_rel_b = (self._boxes_lo[order] - origin).tolist()
        hi_rel_b = (self._boxes_hi[order] - origin).tolist()
        for n, (v0, v1, u0, u1) in enumerate(rects.tolist()):
            if u1 <= u0 or v1 <= v0:
                continue
            sub_depth = depth[v0:v1, u0:u1]
            if sub_depth.max() <= min_depth[n]:
                continue
            lo_b, hi_b = lo_rel_b[n], hi_rel_b[n]
            sub_inv = inv[0, v0:v1, u0:u1]
            t1 = lo_b[0] * sub_inv
            t2 = hi_b[0] * sub_inv
            t_near = np.minimum(t1, t2)
            t_far = np.maximum(t1, t2, out=t2)
            for ax in (1, 2):
                sub_inv = inv[ax, v0:v1, u0:u1]
                t1 = lo_b[ax] * sub_inv
                t2 = hi_b[ax] * sub_inv
                np.maximum(t_near, np.minimum(t1, t2), out=t_near)
                np.minimum(t_far, np.maximum(t1, t2, out=t2), out=t_far)
            # A hit where the slabs overlap in front of the camera; the depth is the entry,
            # or 0 if the camera is in the box's slabs at the start.
            np.maximum(t_near, 0.0, out=t_near)
            np.minimum(sub_depth, t_near, out=sub_depth, where=t_near <= t_far)
        return depth

    def _screen_rects(self, corners: np.ndarray, origin: np.ndarray,
                      rot: np.ndarray) -> np.ndarray:
        """Pixel rows v0:v1 and columns u0:u1 (B, 4) int ``[v0, v1, u0, u1]`` that can see each
        box (its 8 corners (B, 8, 3) ENU [m]); an empty range for a box wholly behind the
        camera. Each box is clipped to camera x >= :data:`NEAR_PLANE_M` (corners in front,
        plus the points where its edges cross that plane) and the bounding rectangle of the
        projected points, widened by a pixel, taken. All boxes at once."""
        cam = (corners - origin) @ rot  # (B, 8, 3) camera coordinates
        x = cam[..., 0]
        front = x >= NEAR_PLANE_M
        ci, cj = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # (B, 12, 3)
        crossing = front[:, _EDGES[:, 0]] != front[:, _EDGES[:, 1]]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (NEAR_PLANE_M - ci[..., 0]) / (cj[..., 0] - ci[..., 0])
            cross_pts = ci + s[..., None] * (cj - ci)
            points = np.concatenate([cam, cross_pts], axis=1)  # (B, 20, 3)
            valid = np.concatenate([front, crossing], axis=1)
            p = self._params
            u = p.cx_px - p.fx_px * points[..., 1] / points[..., 0]
            v = p.cy_px - p.fx_px * points[..., 2] / points[..., 0]
        w, h = p.width_px, p.height_px
        u_min = np.where(valid, u, np.inf).min(axis=1)
        u_max = np.where(valid, u, -np.inf).max(axis=1)
        v_min = np.where(valid, v, np.inf).min(axis=1)
        v_max = np.where(valid, v, -np.inf).max(axis=1)
        seen = front.any(axis=1)
        with np.errstate(invalid="ignore"):
            rect = np.stack([
                np.clip(np.floor(v_min) - 1, 0, h), np.clip(np.ceil(v_max) + 2, 0, h),
                np.clip(np.floor(u_min) - 1, 0, w), np.clip(np.ceil(u_max) + 2, 0, w),
            ], axis=1)
        rect[~seen] = 0
        return rect.astype(np.int64)
