"""Language-directed navigation over the node graph (paper Sec. IV-C, teach-and-repeat).

The goal is a stored node, a pose that was really visited and so reachable; the route is the
leg from the robot's position to the node nearest to it (a straight line the map never
walked, so it is warned about when longer than a cell) and then a shortest path (metres along
the edges) to the goal.

A start heading (yaw) is measured like every yaw of the map: in degrees on the horizontal
plane, from the map's yaw reference axis e1 (the world axis least aligned with up, projected
on the horizontal plane: +x for up = +z) towards e2 = up x e1 (+y for up = +z), in [0, 360).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from epg.errors import EpgError
from epg.graph.chains import ChainGraph, chain_route, node_components
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.routes import route_adjacency, route_chains
from epg.tasks.extract import unreadable_message
from epg.tasks.query import NO_NODES, MapSearch, QueryHit

YAW_METRES_PER_DEG = 0.01
"""When a start yaw is given, 1 deg of heading difference counts like 1 cm of distance."""
NEAREST_CHUNK = 1 << 18
"""Nodes compared at a time by `nearest_node`'s scan (no [N, 3] temporaries)."""
NEAREST_TREE_MIN = 100_000
"""Maps from this many nodes find the nearest node through a k-d tree of the positions, built
once per map (1.2 s at 10 M nodes), instead of a scan (0.25-0.30 s a request at 10 M)."""


def adjacency(graph: EmbeddingPoseGraph) -> csr_matrix:
    """Symmetric sparse matrix of edge lengths (metres; tiny positive for zero-length edges),
    built once per graph and kept with it."""
    return graph.derived("route-adjacency", route_adjacency, graph.edges, graph.edge_length)


def _components(graph: EmbeddingPoseGraph) -> tuple[int, NDArray[np.int32]]:
    return node_components(route_graph(graph))


def components(graph: EmbeddingPoseGraph) -> tuple[int, NDArray[np.int32]]:
    """Number of connected components and the component of each node (kept with the graph;
    computed on the contracted graph, a tenth of the nodes of a street map)."""
    return graph.derived("components", _components, graph.edges, graph.edge_length)


def nearest_node(search: MapSearch, position: ArrayLike, yaw_deg: float | None = None) -> int:
    """The node closest to `position` (and, when given, to heading `yaw_deg`): the first of
    the lowest cost, as a scan of every node finds it (on a large map the scan is of the
    nodes a k-d tree puts within reach of that cost)."""
    graph, target = search.graph, np.asarray(position, dtype=np.float64)
    if not len(graph):
        raise EpgError("the map has no nodes to start from")
    tree = position_tree(graph) if np.isfinite(target).all() else None
    if tree is not None:
        reach = float(tree.query(target)[0]) + (0.0 if yaw_deg is None else 180.0 * YAW_METRES_PER_DEG)
        near = np.sort(np.asarray(tree.query_ball_point(target, reach * (1 + 1e-9) + 1e-9), dtype=np.int64))
        cost = _start_costs(search, near, target, yaw_deg)
        return int(near[int(np.argmin(cost))])
    best, best_cost = 0, np.inf
    for a in range(0, len(graph), NEAREST_CHUNK):
        cost = _start_costs(search, slice(a, a + NEAREST_CHUNK), target, yaw_deg)
        i = int(np.argmin(cost))
        if cost[i] < best_cost:
            best, best_cost = a + i, float(cost[i])
    return best


def _start_costs(search: MapSearch, nodes: slice | NDArray[np.int64], target: NDArray[np.float64],
                 yaw_deg: float | None) -> NDArray[np.float64]:
    """Distance from `target` to each of `nodes` (a run of the scan, or the tree's picks;
    metres), plus the heading term."""
    offset = search.graph.positions[nodes] - target
    cost = np.sqrt(np.add.reduce(offset * offset, axis=1))
    if yaw_deg is not None:
        yaw = search.node_yaw_deg[nodes] if isinstance(nodes, slice) else search.yaw_pitch_deg(nodes)[0]
        cost = cost + YAW_METRES_PER_DEG * np.abs((yaw - yaw_deg + 180.0) % 360.0 - 180.0)
    return cost


def _position_tree(graph: EmbeddingPoseGraph) -> cKDTree:
    return cKDTree(np.asarray(graph.positions, dtype=np.float64), leafsize=32, balanced_tree=False,
                   compact_nodes=False)


def position_tree(graph: EmbeddingPoseGraph) -> cKDTree | None:
    """A k-d tree of the nodes' positions for `nearest_node` on a map of `NEAREST_TREE_MIN`
    nodes or more (None below: scanned), built once per graph (a map re-posed is a new graph)."""
    if len(graph) < NEAREST_TREE_MIN:
        return None
    return graph.derived("position-tree", _position_tree, graph.pose_table)


@dataclass
class Route:
    """A shortest path of nodes from `start` to `goal` and its length."""

    start: int
    goal: int
    nodes: list[int]
    length_m: float

    @property
    def reachable(self) -> bool:
        return bool(self.nodes)


def route_graph(graph: EmbeddingPoseGraph) -> ChainGraph:
    """The adjacency contracted to its junctions, one edge per chain of two-neighbour nodes
    (`epg.graph.chains`): what routes and components are computed on, kept with the graph
    (the full adjacency is not kept). The one stored in the map by `epg index` when it
    matches the map's edges (`epg.graph.routes`: a fresh process's first route then reads
    it instead of contracting), else contracted here."""
    return graph.derived("route-chains", route_chains, graph.edges, graph.edge_length)


def shortest_route(graph: EmbeddingPoseGraph, start: int, goal: int) -> Route:
    """Dijkstra over the contracted node graph (the full graph's shortest path, its chains
    expanded); an empty route when the goal is in another component.

    The search stops at a radius: twice the straight line to the goal (no path along the
    edges is shorter than it), then four times wider until the goal is reached, so a route
    to a nearby place costs its neighbourhood, not the whole map."""
    chains = route_graph(graph)
    if chains.component(start) != chains.component(goal):
        return Route(start, goal, [], float("inf"))
    straight = float(np.linalg.norm(graph.positions[goal] - graph.positions[start]))
    limit = max(2.0 * straight, 4.0 * float(graph.grid.dl))
    while True:
        unbounded = limit >= chains.total
        length, nodes = chain_route(chains, start, goal, np.inf if unbounded else limit)
        if unbounded or nodes:
            return Route(start, goal, nodes, length)
        limit *= 4.0


@dataclass
class Navigation:
    query: str
    goal: QueryHit | None
    """The goal node (not found: the best match; None when nothing was searched, `reason`)."""
    route: Route
    waypoints: list[QueryHit]
    """The route's nodes, from the node nearest the start to the goal."""
    alternative: QueryHit | None
    """When the best goal is unreachable: the best-scored goal that is reachable, if any."""
    start_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_deg: float | None = None
    start_leg_m: float = 0.0
    """Straight-line distance from the start to the route's first node (off the graph)."""
    cell_m: float = float("inf")
    """The map's position cell size: a longer start leg earns a warning."""
    found: bool = True
    """Whether the map holds what the goal text names (its best relevance reaches the semantic
    encoder's threshold); a goal that is not found gets no route unless `anyway`."""
    best_relevance: float | None = None
    threshold: float | None = None
    anyway: bool = False
    """Routed to the best match although the goal was not found (the caller asked)."""
    reason: str | None = None
    """Why the goal text was not searched at all (e.g. the encoder reads English only)."""

    @property
    def length_m(self) -> float:
        """The whole route: the start leg plus the path along the graph."""
        return self.start_leg_m + self.route.length_m

    @property
    def not_found_message(self) -> str:
        if self.reason is not None:
            return unreadable_message(self.query, self.reason)
        return (f'the map does not hold "{self.query}" (best relevance {self.best_relevance or 0.0:.2f}, '
                f"below the encoder's threshold {self.threshold or 0.0:.2f})")

    @property
    def warning(self) -> str | None:
        """Why the route should not be trusted: the goal was not found (routed anyway), or the
        start lies off the graph."""
        if self.route.start < 0:
            return NO_NODES
        notes = []
        if not self.found:
            then = ("routing to the best match anyway" if self.anyway
                    else "no route (ask with anyway to go to the best match)")
            notes.append(f"{self.not_found_message}; {then}")
        if self.start_leg_m > self.cell_m:
            notes.append(f"the start is {self.start_leg_m:.2f} m from the nearest map node (node "
                         f"{self.route.start}), farther than a cell ({self.cell_m:g} m): the first leg "
                         "leaves the places the map visited")
        return "; ".join(notes) or None

    def to_json(self) -> dict[str, Any]:
        start = {"node": None, "position": list(self.start_position), "yaw_deg": self.start_yaw_deg}
        out: dict[str, Any] = {
            "query": self.query, "found": self.found, "best_relevance": self.best_relevance,
            "threshold": self.threshold, "anyway": self.anyway,
            **({} if self.reason is None else {"reason": self.reason}),
            "goal": None if self.goal is None else self.goal.to_json(), "reachable": self.route.reachable,
            "start": {"position": list(self.start_position), "yaw_deg": self.start_yaw_deg,
                      "nearest_node": self.route.start, "leg_m": round(self.start_leg_m, 4)},
            "start_node": self.route.start,
            "waypoints": [start] + [{"node": w.node, "position": list(w.position), "yaw_deg": w.yaw_deg}
                                    for w in self.waypoints],
            "length_m": self.length_m if self.route.reachable else None,
            "graph_length_m": self.route.length_m if self.route.reachable else None,
            "warning": self.warning}
        if not self.route.reachable and self.found:
            out["alternative"] = None if self.alternative is None else self.alternative.to_json()
        if not self.route.nodes:
            out["waypoints"] = []
        return out


def navigate_to(search: MapSearch, goal: QueryHit, start_position: ArrayLike,
                start_yaw_deg: float | None = None, alternatives: Sequence[QueryHit] = (),
                query: str = "") -> Navigation:
    """The shortest route from the node nearest the robot to `goal` (e.g. the place the user
    picked after "which one?"); `alternatives` are offered when the goal is unreachable."""
    nav = _no_route(search, query, goal, start_position, start_yaw_deg)
    route = shortest_route(search.graph, nav.route.start, goal.node)
    alternative = None
    if not route.reachable:
        chains = route_graph(search.graph)
        home = chains.component(route.start)
        alternative = next((h for h in alternatives if chains.component(h.node) == home), None)
    return replace(nav, route=route, waypoints=search.hits(route.nodes, [0.0] * len(route.nodes)),
                   alternative=alternative)


def _no_route(search: MapSearch, query: str, goal: QueryHit | None, start_position: ArrayLike,
              start_yaw_deg: float | None, **answer: Any) -> Navigation:
    """A navigation from the node nearest the start with no route yet (the start leg measured)."""
    position = np.asarray(start_position, dtype=np.float64).reshape(3)
    if not len(search.graph):  # a live map's first seconds: start node -1, no leg
        start, leg = -1, 0.0
    else:
        start = nearest_node(search, position, start_yaw_deg)
        leg = float(np.linalg.norm(search.graph.positions[start] - position))
    return Navigation(query, goal, Route(start, -1 if goal is None else goal.node, [], float("inf")), [],
                      None, (float(position[0]), float(position[1]), float(position[2])),
                      None if start_yaw_deg is None else float(start_yaw_deg), leg,
                      float(search.graph.grid.dl), **answer)


def navigate(search: MapSearch, text: str, start_position: ArrayLike, start_yaw_deg: float | None = None,
             k: int = 10, anyway: bool = False) -> Navigation:
    """Goal = the best match of `text`; waypoints = the shortest path to it from the robot.

    When the map does not hold what `text` names (`MapSearch.answer`: the best relevance is
    below the encoder's threshold) there is no route (`found` False, no waypoints), unless
    `anyway`: then the route goes to the best match, with a warning."""
    answer = search.answer(text, k)
    relevance: dict[str, Any] = {"found": answer.found, "best_relevance": round(answer.best_relevance, 4),
                                 "threshold": answer.recipe.threshold, "reason": answer.reason}
    if not answer.found and (not anyway or not answer.hits):
        return _no_route(search, text, answer.hits[0] if answer.hits else None, start_position,
                         start_yaw_deg, **relevance)
    nav = navigate_to(search, answer.hits[0], start_position, start_yaw_deg, answer.hits[1:], text)
    return replace(nav, **relevance, anyway=anyway and not answer.found)


def navigate_to_node(search: MapSearch, node: int, start_position: ArrayLike,
                     start_yaw_deg: float | None = None) -> Navigation:
    """The route to stored node `node` (e.g. the place picked after "which one?"); its goal
    score is 0 (no query was scored)."""
    if not 0 <= node < len(search.graph):
        raise EpgError(f"the map has no node {node} (nodes 0..{len(search.graph) - 1})")
    return navigate_to(search, search.hit(node, 0.0), start_position, start_yaw_deg, query=f"node {node}")
