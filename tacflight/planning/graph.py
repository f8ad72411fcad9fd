"""The planner's graph: the 26-connected voxels of V, with the edge costs of eq. (3).

Vertices are voxels; an edge joins each pair of voxels that share a face, an edge or a corner
(26-connectivity), and moving along it from ``a`` into ``b`` costs ``κ(d2(r̂_b, O)) · |r̂_b - r̂_a|``
(eq. 3): the factor belongs to the *head* voxel ``b``. A voxel within the hard clearance of O is
blocked (``cost.node_weights`` gives it weight +inf), so every edge into it is absent.

For speed in pure Python the graph is stored flat over a grid padded by one blocked voxel on
every side: a vertex is an ``int`` index into ``(nx + 2, ny + 2, nz + 2)`` in C order, its
neighbours are ``index + offset`` for 26 precomputed offsets (no bounds checks), and the
per-vertex weights live in an ``array('d')`` that Python indexes quickly and numpy views without
copying. LPA* and the A* baseline share this one graph, so they search the same vertices with
the same costs.
"""

from __future__ import annotations

import itertools
import math
from array import array
from collections.abc import Callable

import numpy as np

from tacflight.mapping.grid import VoxelGrid
from tacflight.params import PlanningParams
from tacflight.planning.cost import blocking_distance_m, node_weights

INF = math.inf


class VoxelGraph:
    """The 26-connected voxel graph of a :class:`VoxelGrid` with the weights of eq. (3)-(5).

    Vertex ids are flat indices into the padded grid (see the module docstring); use
    :meth:`vertex_of_ijk` / :meth:`ijk_of_vertex` to convert. Starts with an empty O
    (every voxel traversable, κ = 1); :meth:`update` brings it to a map's distance field.
    """

    def __init__(self, grid: VoxelGrid, params: PlanningParams) -> None:
        self.grid = grid
        self.params = params
        nx, ny, nz = grid.shape
        self.padded_shape = (nx + 2, ny + 2, nz + 2)
        self.stride_y = nz + 2
        """Vertex-id step of +1 along y."""
        self.stride_x = (ny + 2) * (nz + 2)
        """Vertex-id step of +1 along x."""
        self.n_vertices = (nx + 2) * (ny + 2) * (nz + 2)
        h = grid.voxel_size_m
        steps = [d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)]
        self.offsets = np.array(
            [di * self.stride_x + dj * self.stride_y + dk for di, dj, dk in steps], dtype=np.int64
        )
        """(26,) vertex-id offsets of the neighbours."""
        self.lengths_m = np.array(
            [h * math.sqrt(di * di + dj * dj + dk * dk) for di, dj, dk in steps]
        )
        """(26,) edge lengths [m], in the order of :attr:`offsets`."""
        self.neighbours = tuple(zip(self.offsets.tolist(), self.lengths_m.tolist(), strict=True))
        """((offset, length_m), ...) for the inner loops."""
        self.neighbour_groups = tuple(
            (length, tuple(off for off, ln in self.neighbours if ln == length))
            for length in sorted(set(self.lengths_m.tolist()))
        )
        """((length_m, (offset, ...)), ...): :attr:`neighbours` grouped by edge length (the 6
        faces, 12 edges, 8 corners), in the order of :attr:`offsets` within a group. An inner
        loop that only needs the set of neighbours computes a length's product once."""
        self.heuristic_scale = params.shelter_cost_min * h
        """μ8 times the voxel edge: h = heuristic_scale · |Δijk| (eq. 4 in voxel units)."""
        self.blocking_distance_m = blocking_distance_m(params, h)
        self.influence_m = max(params.shelter_max_m, self.blocking_distance_m)
        """Beyond this distance from every voxel that entered or left O, no weight can change."""
        self.weight = array("d", [INF]) * self.n_vertices
        """Per-vertex weight: κ(d2) of the voxel, +inf if blocked or padding."""
        self.weight_np = np.frombuffer(self.weight, dtype=np.float64)
        self._weight_3d = self.weight_np.reshape(self.padded_shape)
        self._weight_3d[1:-1, 1:-1, 1:-1] = 1.0
        self.obstacle = np.zeros(grid.shape, dtype=bool)
        """O as last seen by :meth:`update` (voxels at distance 0)."""
        self.version = 0
        """Incremented whenever a weight changes."""

    # ----------------------------------------------------------------------------------------
    # Index conversions
    # ----------------------------------------------------------------------------------------

    def vertex_of_ijk(self, ijk: np.ndarray) -> np.ndarray:
        """Vertex ids (N,) of in-grid voxel indices (N, 3)."""
        ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3) + 1
        return ijk[:, 0] * self.stride_x + ijk[:, 1] * self.stride_y + ijk[:, 2]

    def vertex_of_flat(self, flat: np.ndarray) -> np.ndarray:
        """Vertex ids (N,) of the map's flat C-order voxel indices (N,)."""
        return self.vertex_of_ijk(self.grid.unflat(np.asarray(flat, dtype=np.int64).reshape(-1)))

    def ijk_of_vertex(self, vertex: np.ndarray) -> np.ndarray:
        """Voxel indices (N, 3) of vertex ids (N,) (padding gives -1 or the grid's shape)."""
        v = np.asarray(vertex, dtype=np.int64).reshape(-1)
        i, rem = np.divmod(v, self.stride_x)
        j, k = np.divmod(rem, self.stride_y)
        return np.stack([i, j, k], axis=-1) - 1

    def vertex_of_point(self, point_m: np.ndarray) -> int | None:
        """Vertex id of the voxel holding ``point_m`` (3,) ENU [m]; ``None`` outside V."""
        ijk = self.grid.index_of(np.asarray(point_m, dtype=float).reshape(1, 3))
        if not bool(self.grid.in_bounds(ijk)[0]):
            return None
        return int(self.vertex_of_ijk(ijk)[0])

    def center_of_vertex(self, vertex: np.ndarray) -> np.ndarray:
        """Voxel centres (N, 3) ENU [m] of vertex ids (N,)."""
        return self.grid.center_of(self.ijk_of_vertex(vertex))

    # ----------------------------------------------------------------------------------------
    # Weights
    # ----------------------------------------------------------------------------------------

    def traversable_grid(self, lo: np.ndarray | None = None,
                         hi: np.ndarray | None = None) -> np.ndarray:
        """Bool (nx, ny, nz): the voxels the planner may enter (weight < inf), as of the last
        :meth:`update`; what ``GoalSelector.select`` takes as ``traversable``. With ``lo`` and
        ``hi`` (3,) voxel indices, only the box [lo, hi) of it (in the grid)."""
        if lo is None or hi is None:
            return np.asarray(self._weight_3d[1:-1, 1:-1, 1:-1] < INF)
        a = np.asarray(lo, dtype=np.int64) + 1
        b = np.asarray(hi, dtype=np.int64) + 1
        return np.asarray(self._weight_3d[a[0]:b[0], a[1]:b[1], a[2]:b[2]] < INF)

    def in_obstacle(self, vertex: int) -> bool:
        """Whether a vertex's voxel is in O (as of the last :meth:`update`)."""
        ijk = self.ijk_of_vertex(np.array([vertex]))[0]
        return bool(self.obstacle[ijk[0], ijk[1], ijk[2]])

    def blocked(self, vertex: int) -> bool:
        """Whether a vertex is blocked (in O, within the clearance, or padding)."""
        return self.weight[vertex] == INF

    def update(
        self, distance_m: np.ndarray, o_changed_flat: np.ndarray | None = None,
        shelter_m: np.ndarray | None = None,
        block: Callable[[np.ndarray, tuple[slice, ...]], np.ndarray] | None = None,
    ) -> np.ndarray:
        """Bring the weights to a distance field; return the vertex ids whose weight changed.

        ``distance_m``: d2(r̂_p, O) (nx, ny, nz) [m] (``VoxelMap.distance_grid()``).
        ``shelter_m``: the distance κ is taken of, if not ``distance_m`` (same shape; the
        distance to cover, :class:`tacflight.mapping.cover.CoverField`, whose obstacles are a
        subset of O, so the voxels of ``o_changed_flat`` bound its changes too).
        ``o_changed_flat``: the map's flat indices of the voxels that entered or left O since
        the last call (``MapUpdate.occupied_added`` and ``.occupied_removed``), or ``None`` to
        compare every voxel. With it only the box within :attr:`influence_m` of those voxels is
        recomputed, which is exact: adding or removing an O voxel changes d2 only where it becomes
        or was the nearest obstacle, and a weight only changes where d2 is, or was, within the
        shelter band or the clearance. ``block(d, sl)``: what the weights are taken of, given
        the part ``d`` = ``distance_m[sl]`` of the box ``sl`` recomputed (a transform done for
        that box only; the guidance's margin and height band); default ``d`` itself.
        """
        distance = np.asarray(distance_m, dtype=np.float64)
        if distance.shape != self.grid.shape:
            raise ValueError(
                f"distance grid has shape {distance.shape}, the graph {self.grid.shape}"
            )
        shelter = None if shelter_m is None else np.asarray(shelter_m, dtype=np.float64)
        if shelter is not None and shelter.shape != self.grid.shape:
            raise ValueError(
                f"shelter grid has shape {shelter.shape}, the graph {self.grid.shape}"
            )
        if o_changed_flat is None:
            lo = np.zeros(3, dtype=np.int64)
            hi = np.asarray(self.grid.shape, dtype=np.int64)
        else:
            flat = np.asarray(o_changed_flat, dtype=np.int64).reshape(-1)
            if flat.size == 0:
                return np.zeros(0, dtype=np.int64)
            ijk = self.grid.unflat(flat)
            reach = math.ceil(self.influence_m / self.grid.voxel_size_m) + 1
            lo = np.maximum(ijk.min(axis=0) - reach, 0)
            hi = np.minimum(ijk.max(axis=0) + reach + 1, np.asarray(self.grid.shape))
        sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
        psl = tuple(slice(int(a) + 1, int(b) + 1) for a, b in zip(lo, hi, strict=True))
        part = distance[sl] if block is None else block(distance[sl], sl)
        self.obstacle[sl] = part == 0.0
        new = node_weights(part, self.params, self.grid.voxel_size_m,
                           None if shelter is None else shelter[sl])
        old = self._weight_3d[psl]
        diff = np.nonzero(new != old)
        if diff[0].size == 0:
            return np.zeros(0, dtype=np.int64)
        old[diff] = new[diff]
        self.version += 1
        local = np.stack(diff, axis=-1) + lo
        return self.vertex_of_ijk(local)

    # ----------------------------------------------------------------------------------------
    # Costs
    # ----------------------------------------------------------------------------------------

    def edge_cost(self, a: int, b: int) -> float:
        """Cost (3) of moving from vertex ``a`` into its neighbour ``b``: κ(d2(b)) · |b - a|."""
        d = self.ijk_of_vertex(np.array([a, b]))
        step = np.abs(d[1] - d[0])
        if step.max() > 1 or step.sum() == 0:
            raise ValueError(f"vertices {a} and {b} are not neighbours")
        length = self.grid.voxel_size_m * math.sqrt(float(step @ step))
        return self.weight[b] * length

    def path_cost(self, path: list[int] | np.ndarray) -> float:
        """Cost-to-come (3) of a vertex path, first vertex to last: Σ κ(d2(r̂_p)) |r̂_p - r̂_{p-1}|.

        The first vertex's own weight does not count (the vehicle is already there). +inf if
        the path enters a blocked vertex. Raises ``ValueError`` for consecutive vertices that are
        not neighbours.
        """
        p = np.asarray(path, dtype=np.int64).reshape(-1)
        if p.size < 2:
            return 0.0
        ijk = self.ijk_of_vertex(p)
        step = np.abs(np.diff(ijk, axis=0))
        if np.any(step.max(axis=1) > 1) or np.any(step.sum(axis=1) == 0):
            raise ValueError("consecutive path vertices must be distinct neighbours")
        lengths = self.grid.voxel_size_m * np.sqrt(np.sum(step * step, axis=1))
        total = 0.0
        for w, length in zip(self.weight_np[p[1:]].tolist(), lengths.tolist(), strict=True):
            total += w * length
        return total

    def heuristic(self, a: int, b: int) -> float:
        """h of eq. (4) between two vertices: μ8 · |r̂_a - r̂_b| [m]."""
        d = self.ijk_of_vertex(np.array([a, b]))
        diff = (d[0] - d[1]).astype(float)
        return self.heuristic_scale * math.sqrt(float(diff @ diff))
