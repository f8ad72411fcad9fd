"""A* from scratch on the planner's graph: the baseline LPA* is measured and tested against.

Same graph (:class:`VoxelGraph`), same edge costs (3) and same heuristic (4) as
:class:`LpaStarPlanner`, searching in the same direction (from the goal towards the vehicle),
so both return paths of the same optimal cost. It keeps nothing between calls.
"""

from __future__ import annotations

import heapq
import math
from array import array

import numpy as np

from tacflight.params import PlanningParams
from tacflight.planning.errors import GoalUnreachable, PlanTimeout, StartOccupied
from tacflight.planning.graph import VoxelGraph
from tacflight.planning.lpa_star import Plan, _make_plan, goal_vertex

INF = math.inf


def astar_plan(
    graph: VoxelGraph,
    start_enu_m: np.ndarray,
    goal_enu_m: np.ndarray,
    params: PlanningParams | None = None,
    max_expansions: int | None = None,
) -> Plan:
    """Plan from the vehicle (3,) [m] to the goal (3,) [m] with A* on ``graph``.

    Raises :class:`StartOccupied`, :class:`GoalUnreachable`, :class:`PlanTimeout` like
    :meth:`LpaStarPlanner.plan`.
    """
    params = graph.params if params is None else params
    s = graph.vertex_of_point(start_enu_m)
    if s is None:
        raise StartOccupied(f"start {np.asarray(start_enu_m).tolist()} is outside the map volume")
    if graph.in_obstacle(s):
        raise StartOccupied(f"start voxel {graph.ijk_of_vertex(np.array([s]))[0].tolist()} is in O")
    t = goal_vertex(graph, goal_enu_m)
    budget = params.max_expansions if max_expansions is None else int(max_expansions)
    n = graph.n_vertices
    g = array("d", [INF]) * n
    parent: dict[int, int] = {}
    closed = bytearray(n)
    w = graph.weight
    nbrs = graph.neighbours
    hs = graph.heuristic_scale
    sx, sy = graph.stride_x, graph.stride_y
    si, r0 = divmod(s, sx)
    sj, sk = divmod(r0, sy)
    sqrt = math.sqrt
    heappush, heappop = heapq.heappush, heapq.heappop
    g[t] = 0.0
    heap: list[tuple[float, float, int]] = [(0.0, 0.0, t)]
    expansions = 0
    found = False
    while heap:
        _, gu, u = heappop(heap)
        if closed[u] or gu != g[u]:
            continue
        if u == s:
            found = True
            break
        if expansions >= budget:
            raise PlanTimeout(f"A* used its budget of {budget} expansions", expansions=expansions)
        closed[u] = 1
        expansions += 1
        wu = w[u]
        for off, length in nbrs:
            x = u + off
            if closed[x] or (w[x] == INF and x != s):
                continue
            c = gu + wu * length
            if c < g[x]:
                g[x] = c
                parent[x] = u
                i, r = divmod(x, sx)
                j, k = divmod(r, sy)
                di, dj, dk = i - si, j - sj, k - sk
                heappush(heap, (c + hs * sqrt(di * di + dj * dj + dk * dk), c, x))
    if not found:
        raise GoalUnreachable("no path of traversable voxels joins the vehicle to the goal")
    path = [s]
    x = s
    while x != t:
        x = parent[x]
        path.append(x)
    return _make_plan(graph, path, expansions, params)
