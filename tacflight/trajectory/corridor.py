"""Collision constraints (17): a convex polytope F_r r <= f_r around each segment of the
planned path that contains the segment and keeps every known obstacle point near it at least a
clearance away (paper III-C).

The paper says F_r, f_r "can be deduced from a voxel map ... by proceeding as in [10]". Here
each polytope is a k-DOP (a discrete oriented polytope): its n_coll faces have *fixed* outward
normals D = the unit vectors of {-1, 0, 1}³ (6 axis faces, then 12 edge and 8 corner
directions; ``corridor_directions`` picks 6, 14, 18 or 26 of them), and only the offsets f
depend on the map. Fixed normals keep the QP's constraint matrix constant: a new corridor, or
another corridor for a step, changes only the bounds vector, so OSQP never refactors for it.
Indoor obstacles are mostly axis-aligned boxes, and a voxel planner's segments run along the
26 lattice directions, so the fixed faces fit well.

Construction for a segment a→b, clearance r, half-width w:

1. Support of the segment along each normal, h_k = max(d_k·a, d_k·b). Start from the
   segment's bounding box grown by w: f_k = h_k + w ‖d_k‖₁ (only the 6 axis faces bind).
   Obstacle points are gathered in that box grown by r (:func:`corridor_query_box`); points
   farther out are at least r (in the max-norm, hence in Euclid's) from every point inside.
2. Every gathered point p has a best direction k*(p) = argmax_k (d_k·p - h_k), its separation
   from the segment along the fixed normals. Take the point whose best separation is smallest
   (the most constraining), lower its face to f_k* = max(h_k*, d_k*·p - r), and drop every point
   that face now keeps r away (d_k*·q - f_k* >= r) and every point with the same best face
   (those lie at least as far out along d_k* as p). Repeat until no point is left: each face is
   chosen at most once, so there are at most n_coll rounds.
3. Every point p is then excluded by one face: d_k·p - f_k >= r, so every x in the polytope is
   at least r from p — unless the face had to stay at h_k (the segment itself passes closer than
   r to p along every fixed normal): then p keeps d_k*·p - h_k, recorded in ``clearance_m``.
   A point no fixed normal separates from the segment (separation <= 1e-6 m: the point lies in
   the segment's k-DOP hull, which for a segment along one of the 13 lattice axes is the segment
   itself, and for another direction a sliver around it whose width grows with its length)
   raises :class:`CorridorError`; the MPC then splits the segment into shorter pieces.

The segment always lies in its polytope (f_k >= h_k for every k).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np


class CorridorError(ValueError):
    """No polytope exists: a segment passes through (or along) an obstacle point."""


def corridor_normals(n_directions: int) -> np.ndarray:
    """The fixed outward normals (n, 3) of a corridor: n = 6 (axis faces), 14 (and the 8
    corners), 18 (and the 12 edges) or 26 (all of {-1, 0, 1}³ except 0), unit vectors, axis
    faces first in the order +x, -x, +y, -y, +z, -z."""
    axis = [np.array(v, dtype=float) for v in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0),
                                                 (0, 0, 1), (0, 0, -1))]
    edges = [np.array(v, dtype=float) for v in itertools.product((-1, 0, 1), repeat=3)
             if sum(map(abs, v)) == 2]
    corners = [np.array(v, dtype=float) for v in itertools.product((-1, 1), repeat=3)]
    if n_directions == 6:
        dirs = axis
    elif n_directions == 14:
        dirs = axis + corners
    elif n_directions == 18:
        dirs = axis + edges
    elif n_directions == 26:
        dirs = axis + edges + corners
    else:
        raise ValueError(f"n_directions must be 6, 14, 18 or 26, got {n_directions!r}")
    out = np.array(dirs)
    return out / np.linalg.norm(out, axis=1)[:, None]


@dataclass(frozen=True)
class Corridor:
    """The half-spaces ``normals`` @ x <= ``offsets`` of one segment.

    ``normals`` (n_coll, 3): the fixed unit normals of :func:`corridor_normals`. ``offsets``
    (n_coll,) [m]. ``clearance_m``: the least distance between the polytope and any gathered
    obstacle point [m] (the radius unless the segment passes closer). ``n_points``: obstacle
    points gathered. ``n_faces_lowered``: faces moved in by obstacles. ``a_m``, ``b_m``: (3,)
    the segment.
    """

    normals: np.ndarray
    offsets: np.ndarray
    clearance_m: float
    n_points: int
    n_faces_lowered: int
    a_m: np.ndarray
    b_m: np.ndarray

    def contains(self, points_m: np.ndarray, tol_m: float = 1e-9) -> np.ndarray:
        """Whether each point (K, 3) [m] satisfies every half-space within ``tol_m``; (K,)."""
        p = np.atleast_2d(np.asarray(points_m, dtype=float))
        return np.all(p @ self.normals.T <= self.offsets + tol_m, axis=1)


def corridor_query_box(
    a_m: np.ndarray, b_m: np.ndarray, half_width_m: float, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo (3,), hi (3,)) [m] holding every obstacle point that matters for
    the corridor of a→b: the segment's bounding box grown by ``half_width_m + radius_m``."""
    a = np.asarray(a_m, dtype=float)
    b = np.asarray(b_m, dtype=float)
    grow = half_width_m + radius_m
    return np.minimum(a, b) - grow, np.maximum(a, b) + grow


def build_corridor(
    a_m: np.ndarray,
    b_m: np.ndarray,
    obstacle_points_m: np.ndarray,
    normals: np.ndarray,
    radius_m: float,
    half_width_m: float,
    *,
    via_m: np.ndarray | None = None,
) -> Corridor:
    """The k-DOP corridor of the segment a→b (3,) [m] against obstacle points (K, 3) [m].

    ``normals``: (n_coll, 3) from :func:`corridor_normals`. ``radius_m``: clearance to keep
    [m]. ``half_width_m``: how far the corridor may extend beyond the segment's bounding box
    [m]. ``via_m``: optional (K, 3) points the polytope must contain as well (the corridor is
    then that of the polyline a, via…, b). See the module docstring; raises
    :class:`CorridorError` if an obstacle point lies in the k-DOP hull of the segment.
    """
    a = np.asarray(a_m, dtype=float)
    b = np.asarray(b_m, dtype=float)
    d = np.asarray(normals, dtype=float)
    r = float(radius_m)
    w = float(half_width_m)
    verts = np.vstack([a, b] if via_m is None else [a, np.asarray(via_m, float).reshape(-1, 3),
                                                      b])
    h = np.max(verts @ d.T, axis=0)
    f = h + w * np.abs(d).sum(axis=1)
    pts = np.asarray(obstacle_points_m, dtype=float).reshape(-1, 3)
    lo, hi = verts.min(axis=0) - (w + r), verts.max(axis=0) + (w + r)
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    n_points = len(pts)
    clearance = r
    lowered = 0
    if n_points:
        proj = pts @ d.T  # (K, n)
        # Points already r outside the grown box need nothing.
        remaining = ~np.any(proj - f >= r, axis=1)
        sep = proj - h
        best = np.argmax(sep, axis=1)
        best_sep = sep[np.arange(n_points), best]
        for _ in range(len(d) + 1):
            idx = np.flatnonzero(remaining)
            if len(idx) == 0:
                break
            i = idx[np.argmin(best_sep[idx])]
            k = best[i]
            if best_sep[i] <= 1e-6:
                raise CorridorError(
                    f"the segment {a.round(3).tolist()} -> {b.round(3).tolist()} passes through "
                    f"the obstacle point {pts[i].round(3).tolist()}"
                )
            new_f = max(h[k], proj[i, k] - r)
            if new_f < f[k]:
                f[k] = new_f
                lowered += 1
            # Every remaining point whose best face is k lies at least as far out along d_k
            # as point i, so face k now keeps all of them min(r, its distance) away.
            clearance = min(clearance, proj[i, k] - f[k])
            remaining &= ~((best == k) | (proj[:, k] - f[k] >= r))
        else:  # pragma: no cover - each face is lowered at most once
            raise AssertionError("corridor construction did not terminate")
        if np.any(remaining):  # pragma: no cover
            raise AssertionError("corridor construction left points")
    return Corridor(d.copy(), f, float(clearance), n_points, lowered, a.copy(), b.copy())


def polytope_distance_bound(corridor: Corridor, points_m: np.ndarray) -> np.ndarray:
    """For each point (K, 3) [m], the largest face violation max_k (d_k·p - f_k) [m]: a lower
    bound on its distance from the polytope (used by tests and checks)."""
    p = np.atleast_2d(np.asarray(points_m, dtype=float))
    return np.max(p @ corridor.normals.T - corridor.offsets, axis=1)
