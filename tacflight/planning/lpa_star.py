"""Lifelong Planning A* (Koenig, Likhachev, Furcy 2004) with the tactical cost (2)-(5).

Paper II-C: the reference path {r̂_k} from the vehicle to the goal r̂_{P̃,q} minimises
f = g + h with the cost-to-come (3) weighted by κ (5) and the heuristic (4), over the graph of
26-connected voxels not in O (:mod:`tacflight.planning.graph`).

Search direction and the moving vehicle
---------------------------------------
The map grows and the vehicle moves while a goal stays fixed, so the search is rooted at the
*goal* and searches towards the vehicle, as D* Lite does (Koenig & Likhachev 2002): ``g(x)`` is
the cost (3) of the best path from voxel ``x`` to the goal, evaluated forward along the path
(each move costs κ of the voxel moved *into*, so the edge cost belongs to the head voxel, which
is the one nearer the goal), and

    rhs(x) = min over neighbours y of  κ(d2(r̂_y, O)) · |r̂_y - r̂_x| + g(y),   rhs(goal) = 0.

The heuristic is (4) measured to the vehicle, h(x) = μ8 · |r̂_x - r̂_vehicle|, consistent
because every edge costs at least μ8 times its length. When the vehicle moves from s to s' the
priority keys [min(g, rhs) + h + k_m; min(g, rhs)] stay valid lower bounds by adding
h(s, s') to the key modifier k_m instead of re-keying the queue (D* Lite's k_m). A new goal
starts a new search.

Incremental repair
------------------
:meth:`LpaStarPlanner.update_map` takes the map's distance field (and, optionally, the voxels
that entered or left O) and changes the weights that moved: new obstacles, obstacles that
vanished, and the κ and clearance changes their distance field causes
(:meth:`VoxelGraph.update`). The vertices whose edges changed get their rhs recomputed
(vectorised) on the next :meth:`plan`, which then re-expands only what those changes made
inconsistent.

Implementation: heapq with lazy deletion, one *live* entry per inconsistent vertex (its key is
kept in an array; older entries are dropped when they surface, stale ones re-keyed), g and rhs
in ``array('d')`` indexed by flat vertex ids (numpy views for the vectorised repair), the
optimised D* Lite update of predecessors (an rhs is only recomputed when the expanded vertex was
its minimiser), and a memo of the heuristic per vertex for the current vehicle voxel (cleared,
entry by entry, when the vehicle moves). The stopping test expands keys that tie with the
vehicle's within rounding: where κ = μ8 along a straight run the heuristic is exact and such
ties are the rule, and stopping on them in floating point left the vehicle with a too-cheap g.
The vehicle's own voxel may lie inside the clearance band (not in O): it is then a start vertex
with edges out into traversable voxels only.
"""

from __future__ import annotations

import heapq
import math
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tacflight.mapping.grid import VoxelGrid
from tacflight.params import PlanningParams
from tacflight.planning.errors import GoalUnreachable, PlanTimeout, StartOccupied
from tacflight.planning.graph import VoxelGraph
from tacflight.planning.waypoints import waypoints_from_path

if TYPE_CHECKING:
    from tacflight.mapping import MapUpdate, VoxelMap

INF = math.inf
_CLOCK_EVERY = 1024
"""Expansions between two reads of the injected clock."""
_REL_TOL = 1e-12
_KEY_SLACK = 1.0 + 1e-9
"""Relative slack of the stopping test (keys tie with the vehicle's within rounding)."""
_KEY_SLACK_ABS = 1e-12


@dataclass(frozen=True)
class Plan:
    """A planned path from the vehicle to the goal.

    ``waypoints_enu_m``: (K, 3) the reference path {r̂_k} [m], ENU: voxel centres from the
    vehicle's voxel to the goal's, collinear runs pruned and long segments split
    (:func:`waypoints_from_path`). ``vertices``: (N,) graph vertex ids of the full voxel path,
    vehicle first. ``voxels``: (N, 3) their voxel indices. ``cost``: eq. (3) along the voxel
    path. ``expansions``: vertices expanded by this call (0 when nothing had to be repaired).
    """

    waypoints_enu_m: np.ndarray
    vertices: np.ndarray
    voxels: np.ndarray
    cost: float
    expansions: int


def goal_vertex(graph: VoxelGraph, goal_enu_m: np.ndarray) -> int:
    """The goal's vertex. Raises :class:`GoalUnreachable` outside V, in O or in the clearance."""
    t = graph.vertex_of_point(goal_enu_m)
    if t is None:
        raise GoalUnreachable(f"goal {np.asarray(goal_enu_m).tolist()} is outside the map volume")
    if graph.weight[t] == INF:
        ijk = graph.ijk_of_vertex(np.array([t]))[0]
        raise GoalUnreachable(f"goal voxel {ijk.tolist()} is in O or within its clearance")
    return t


class LpaStarPlanner:
    """Incremental planner: LPA* rooted at the goal, searching towards the moving vehicle.

    ``grid``: the map's grid. ``params``: μ6-μ8, clearance and budgets. ``graph``: an existing
    :class:`VoxelGraph` to plan on (the stateless A* baseline reads this planner's graph in the
    benchmark); by default one is made. Only this planner may update its graph, since it must
    see every weight change. Usage per map update: :meth:`update_map` (or
    :meth:`update_from_map`), then :meth:`plan`.
    """

    def __init__(
        self, grid: VoxelGrid, params: PlanningParams, graph: VoxelGraph | None = None
    ) -> None:
        self.params = params
        self.graph = graph if graph is not None else VoxelGraph(grid, params)
        n = self.graph.n_vertices
        self._g = array("d", [INF]) * n
        self._rhs = array("d", [INF]) * n
        self._qk = array("d", [-1.0]) * n  # key1 of a vertex's live queue entry, -1 if none
        self._g_np = np.frombuffer(self._g, dtype=np.float64)
        self._rhs_np = np.frombuffer(self._rhs, dtype=np.float64)
        self._qk_np = np.frombuffer(self._qk, dtype=np.float64)
        # Memo of the heuristic h(x) = heuristic_scale · |x - start| in voxel units (-1: not
        # computed yet), valid for the start vertex _h_start; cleared when the vehicle moves.
        self._h = array("d", [-1.0]) * n
        self._h_np = np.frombuffer(self._h, dtype=np.float64)
        self._h_start = -1
        self._h_set: list[int] = []  # the vertices whose memo is set
        self._mark = np.zeros(n, dtype=bool)  # scratch of _repair, always all False
        self._heap: list[tuple[float, float, int]] = []
        self._root = -1
        self._start = -1
        self._km = 0.0
        self._pending: list[np.ndarray] = []

    # ----------------------------------------------------------------------------------------
    # Map changes
    # ----------------------------------------------------------------------------------------

    def update_map(self, distance_m: np.ndarray, o_changed_flat: np.ndarray | None = None,
                   shelter_m: np.ndarray | None = None,
                   block: Callable[[np.ndarray, tuple[slice, ...]], np.ndarray] | None = None,
                   ) -> int:
        """Take the map's distance field d2(·, O) (nx, ny, nz) [m] after a map update.

        ``o_changed_flat``: flat indices of the voxels that entered or left O in the update(s)
        since the last call (limits the comparison to their neighbourhood), or ``None`` to
        compare every voxel. ``shelter_m``: the distance κ (5) is taken of, if not
        ``distance_m``, and ``block``: a transform of the part of ``distance_m`` recomputed
        (:meth:`VoxelGraph.update`). Returns the number of vertices whose weight changed; they
        are repaired on the next :meth:`plan`.
        """
        changed = self.graph.update(distance_m, o_changed_flat, shelter_m, block)
        if changed.size and self._root >= 0:
            self._pending.append(changed)
        return int(changed.size)

    def update_from_map(self, voxel_map: VoxelMap, update: MapUpdate | None = None) -> int:
        """:meth:`update_map` from a ``VoxelMap`` and the ``MapUpdate`` it returned.

        With ``update`` and no voxel entering or leaving O nothing is recomputed (the weights
        depend on O only). Without it, every voxel is compared.
        """
        if update is not None:
            added = np.asarray(update.occupied_added)
            removed = np.asarray(update.occupied_removed)
            o_changed = np.concatenate([added, removed])
            if o_changed.size == 0:
                return 0
            return self.update_map(voxel_map.distance_grid(), o_changed)
        return self.update_map(voxel_map.distance_grid(), None)

    # ----------------------------------------------------------------------------------------
    # Planning
    # ----------------------------------------------------------------------------------------

    def plan(
        self,
        start_enu_m: np.ndarray,
        goal_enu_m: np.ndarray,
        *,
        max_expansions: int | None = None,
        deadline_s: float | None = None,
        clock: Callable[[], float] | None = None,
    ) -> Plan:
        """Plan from the vehicle's position to the goal, (3, ) ENU [m] each.

        Reuses the previous search when the goal's voxel is the same; the vehicle may have
        moved and the map changed. ``max_expansions``: budget of this call (default
        ``params.max_expansions``). ``deadline_s`` with ``clock`` (a function returning the
        time in the same unit, e.g. ``time.monotonic``): give up once ``clock() > deadline_s``,
        checked every 1024 expansions. A vehicle inside the clearance band but not in O may
        still plan out of it.

        Raises :class:`StartOccupied`, :class:`GoalUnreachable` or :class:`PlanTimeout` (the
        search state is kept and the next call continues it).
        """
        graph = self.graph
        s = self._start_vertex(start_enu_m)
        t = goal_vertex(graph, goal_enu_m)
        if t != self._root:
            self._new_search(t, s)
        elif s != self._start:
            self._km += graph.heuristic(self._start, s)
            old = self._start
            self._start = s
            self._pending.append(np.array([old, s], dtype=np.int64))
        if self._pending:
            self._repair(np.concatenate(self._pending))
            self._pending.clear()
        budget = self.params.max_expansions if max_expansions is None else int(max_expansions)
        expansions = self._compute_shortest_path(budget, deadline_s, clock)
        if self._g[s] == INF:
            raise GoalUnreachable(
                "no path of traversable voxels joins the vehicle's voxel "
                f"{graph.ijk_of_vertex(np.array([s]))[0].tolist()} to the goal's "
                f"{graph.ijk_of_vertex(np.array([t]))[0].tolist()}"
            )
        vertices = self._extract_path(s, t)
        return _make_plan(graph, vertices, expansions, self.params)

    def cost_to_goal(self, point_m: np.ndarray) -> float:
        """g of the voxel holding ``point_m`` in the current search (+inf if unknown)."""
        v = self.graph.vertex_of_point(point_m)
        return INF if v is None else self._g[v]

    # ----------------------------------------------------------------------------------------
    # Internals
    # ----------------------------------------------------------------------------------------

    def _start_vertex(self, start_enu_m: np.ndarray) -> int:
        graph = self.graph
        s = graph.vertex_of_point(start_enu_m)
        if s is None:
            raise StartOccupied(
                f"start {np.asarray(start_enu_m).tolist()} is outside the map volume"
            )
        if graph.in_obstacle(s):
            ijk = graph.ijk_of_vertex(np.array([s]))[0]
            raise StartOccupied(f"start voxel {ijk.tolist()} is in O")
        return s

    def _new_search(self, root: int, start: int) -> None:
        # A full reset costs about a millisecond per million vertices: cheaper than tracking.
        self._g_np[:] = INF
        self._rhs_np[:] = INF
        self._qk_np[:] = -1.0
        self._heap = []
        self._pending.clear()
        self._km = 0.0
        self._root = root
        self._start = start
        self._rhs[root] = 0.0
        self._push(root, 0.0)

    def _key1(self, x: int, m: float) -> float:
        graph = self.graph
        s = self._start
        sx, sy = graph.stride_x, graph.stride_y
        i, r = divmod(x, sx)
        j, k = divmod(r, sy)
        si, r = divmod(s, sx)
        sj, sk = divmod(r, sy)
        di, dj, dk = i - si, j - sj, k - sk
        return m + graph.heuristic_scale * math.sqrt(di * di + dj * dj + dk * dk) + self._km

    def _push(self, x: int, m: float) -> None:
        k1 = self._key1(x, m)
        heapq.heappush(self._heap, (k1, m, x))
        self._qk[x] = k1

    def _repair(self, changed: np.ndarray) -> None:
        """Recompute rhs of every vertex with a changed edge; queue the inconsistent ones."""
        graph = self.graph
        offsets = graph.offsets
        # The changed vertices and their neighbours, unique and sorted (through scratch marks
        # over the span they cover: cheaper than np.unique on 27 times as many ids).
        changed = np.asarray(changed, dtype=np.int64)
        if changed.size == 0:
            return
        around = (changed[:, None] + offsets[None, :]).reshape(-1)
        lo = min(int(changed.min()), int(around.min()))
        span = self._mark[lo : max(int(changed.max()), int(around.max())) + 1]
        span[changed - lo] = True
        span[around - lo] = True
        verts = np.flatnonzero(span)
        span[verts] = False
        verts += lo
        # Only voxels of V: padding vertices are blocked and never carry a value.
        ijk = graph.ijk_of_vertex(verts)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(graph.grid.shape)), axis=1)
        verts = verts[inside]
        nb = verts[:, None] + offsets[None, :]
        w = graph.weight_np
        cand = w[nb] * graph.lengths_m[None, :] + self._g_np[nb]
        new_rhs = cand.min(axis=1)
        blocked = w[verts] == INF
        blocked &= verts != self._start
        new_rhs[blocked] = INF
        new_rhs[verts == self._root] = 0.0
        old_rhs = self._rhs_np[verts]
        moved = np.flatnonzero(new_rhs != old_rhs)
        if moved.size == 0:
            return
        verts = verts[moved]
        new_rhs = new_rhs[moved]
        self._rhs_np[verts] = new_rhs
        g_now = self._g_np[verts]
        queue = g_now != new_rhs
        verts, m = verts[queue], np.minimum(g_now[queue], new_rhs[queue])
        if verts.size == 0:
            return
        s_ijk = graph.ijk_of_vertex(np.array([self._start]))[0]
        dist = np.sqrt(np.sum((graph.ijk_of_vertex(verts) - s_ijk) ** 2, axis=1))
        k1 = m + graph.heuristic_scale * dist + self._km
        heap = self._heap
        qk = self._qk
        entries = list(zip(k1.tolist(), m.tolist(), verts.tolist(), strict=True))
        for key, _, x in entries:
            qk[x] = key
        if 8 * len(entries) > len(heap):
            heap.extend(entries)
            heapq.heapify(heap)
        else:
            for entry in entries:
                heapq.heappush(heap, entry)

    def _compute_shortest_path(
        self, budget: int, deadline_s: float | None, clock: Callable[[], float] | None
    ) -> int:
        """LPA*'s ComputeShortestPath (D* Lite's, optimised form) over the lazy queue.

        Each inconsistent vertex has one *live* queue entry, whose key1 is kept in ``qk``;
        older entries of the vertex are skipped when they surface, and an entry whose key went
        stale (k_m grew, or the vehicle moved) is re-keyed in place.

        Hot loop, on Python floats and ints only: the heuristic of a vertex is computed once
        per start vertex (memo ``hm``, -1 = not yet), and the neighbours are visited in groups
        of equal edge length so that the cost through an edge is computed once per group. The
        visiting order within an expansion does not matter: each neighbour's update depends
        only on g, rhs of other vertices that the expansion does not change, and the queue pops
        its entries in key order whatever the order they were pushed in.
        """
        graph = self.graph
        g, rhs, w, qk = self._g, self._rhs, graph.weight, self._qk
        heap = self._heap
        nbrs = graph.neighbours
        groups = graph.neighbour_groups
        heappush, heappop, heapreplace = heapq.heappush, heapq.heappop, heapq.heapreplace
        sqrt = math.sqrt
        s, root = self._start, self._root
        km = self._km
        hs = graph.heuristic_scale
        sx, sy = graph.stride_x, graph.stride_y
        si, r0 = divmod(s, sx)
        sj, sk = divmod(r0, sy)
        if self._h_start != s:
            self._reset_heuristic_memo(s)
        hm = self._h
        memo_set = self._h_set.append
        shrink = 1.0 - _REL_TOL
        check_clock = deadline_s is not None and clock is not None
        limit = math.inf if deadline_s is None else float(deadline_s)
        tick: Callable[[], float] = clock if clock is not None else (lambda: -math.inf)
        expansions = 0
        while heap:
            k1, k2, u = heap[0]
            if k1 != qk[u]:
                heappop(heap)  # superseded by a later entry of the same vertex
                continue
            gu = g[u]
            ru = rhs[u]
            if gu == ru:
                heappop(heap)
                qk[u] = -1.0
                continue
            gs = g[s]
            if gs == rhs[s] and k1 > (gs + km) * _KEY_SLACK + _KEY_SLACK_ABS:
                # Stop once the smallest key exceeds the vehicle's. Stale keys are lower bounds
                # of the current ones, so stopping on one is safe. Keys within rounding of the
                # vehicle's are expanded, not treated as larger: where κ = μ8 along a straight
                # run the heuristic is exact, f is constant along the optimal path and its
                # vertices tie with the vehicle's key up to the last bit.
                break
            m = gu if gu < ru else ru
            hu = hm[u]
            if hu < 0.0:
                i, r = divmod(u, sx)
                j, k = divmod(r, sy)
                di, dj, dk = i - si, j - sj, k - sk
                hu = hs * sqrt(di * di + dj * dj + dk * dk)
                hm[u] = hu
                memo_set(u)
            nk1 = m + hu + km
            if k1 != nk1 or k2 != m:
                heapreplace(heap, (nk1, m, u))
                qk[u] = nk1
                continue
            if expansions >= budget:
                raise PlanTimeout(
                    f"LPA* used its budget of {budget} expansions", expansions=expansions
                )
            if check_clock and expansions % _CLOCK_EVERY == 0 and tick() > limit:
                raise PlanTimeout("LPA* passed its deadline", expansions=expansions)
            heappop(heap)
            qk[u] = -1.0
            expansions += 1
            wu = w[u]
            if gu > ru:
                # Over-consistent: settle g and relax the predecessors x (edges x -> u); a
                # blocked x is skipped unless it is the vehicle's.
                g[u] = ru
                for length, offsets in groups:
                    c = ru + wu * length
                    for off in offsets:
                        x = u + off
                        if c < rhs[x] and (w[x] != INF or x == s):
                            rhs[x] = c
                            gx = g[x]
                            mx = gx if gx < c else c
                            hx = hm[x]
                            if hx < 0.0:
                                i, r = divmod(x, sx)
                                j, k = divmod(r, sy)
                                di, dj, dk = i - si, j - sj, k - sk
                                hx = hs * sqrt(di * di + dj * dj + dk * dk)
                                hm[x] = hx
                                memo_set(x)
                            kx = mx + hx + km
                            heappush(heap, (kx, mx, x))
                            qk[x] = kx
            else:
                # Under-consistent: raise g to inf, recompute the rhs that went through u.
                g[u] = INF
                if ru != INF:
                    ku = ru + (nk1 - m)
                    heappush(heap, (ku, ru, u))
                    qk[u] = ku
                for length, offsets in groups:
                    via = (gu + wu * length) * shrink
                    for off in offsets:
                        x = u + off
                        if rhs[x] < via or x == root or (w[x] == INF and x != s):
                            continue
                        # rhs(x) = min over y of g(y) + κ(y) |y - x|; the edge term is >= 0,
                        # so a y whose g alone is no better is skipped without it.
                        best = INF
                        for off2, length2 in nbrs:
                            y = x + off2
                            gy = g[y]
                            if gy < best:
                                c = gy + w[y] * length2
                                if c < best:
                                    best = c
                        rhs[x] = best
                        gx = g[x]
                        if gx != best:
                            mx = gx if gx < best else best
                            hx = hm[x]
                            if hx < 0.0:
                                i, r = divmod(x, sx)
                                j, k = divmod(r, sy)
                                di, dj, dk = i - si, j - sj, k - sk
                                hx = hs * sqrt(di * di + dj * dj + dk * dk)
                                hm[x] = hx
                                memo_set(x)
                            kx = mx + hx + km
                            heappush(heap, (kx, mx, x))
                            qk[x] = kx
                        elif qk[x] >= 0.0:
                            qk[x] = -1.0  # consistent again: its entry is dead
        return expansions

    def _reset_heuristic_memo(self, start: int) -> None:
        """Clear the heuristic memo for a new start vertex: only the entries set, unless that
        is a good part of the graph (a small repair must not pay for a full clear)."""
        touched = self._h_set
        if 16 * len(touched) > self.graph.n_vertices:
            self._h_np.fill(-1.0)
        elif touched:
            self._h_np[np.array(touched, dtype=np.int64)] = -1.0
        touched.clear()
        self._h_start = start

    def _extract_path(self, s: int, t: int) -> list[int]:
        """Follow the minimiser of c(x, y) + g(y) from the vehicle to the goal (LPA*'s trace)."""
        g, w = self._g, self.graph.weight
        nbrs = self.graph.neighbours
        path = [s]
        seen = {s}
        x = s
        limit = self.graph.n_vertices
        while x != t:
            best = INF
            best_g = INF
            nxt = -1
            for off, length in nbrs:
                y = x + off
                wy = w[y]
                if wy == INF or y in seen:
                    continue
                gy = g[y]
                c = wy * length + gy
                if c < best or (c == best and gy < best_g):
                    best, best_g, nxt = c, gy, y
            if nxt < 0 or best == INF or len(path) > limit:
                raise GoalUnreachable("the search left no path to trace (inconsistent state)")
            path.append(nxt)
            seen.add(nxt)
            x = nxt
        return path


def _make_plan(
    graph: VoxelGraph, vertices: list[int], expansions: int, params: PlanningParams
) -> Plan:
    v = np.asarray(vertices, dtype=np.int64)
    voxels = graph.ijk_of_vertex(v)
    centres = graph.grid.center_of(voxels)
    return Plan(
        waypoints_enu_m=waypoints_from_path(centres, voxels, params.max_waypoint_spacing_m),
        vertices=v,
        voxels=voxels,
        cost=graph.path_cost(v),
        expansions=expansions,
    )
