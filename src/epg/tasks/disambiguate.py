""""Which one?": group a query's top results by field-of-view overlap (paper Sec. IV-B).

Results whose views overlap show the same thing; results in groups that do not overlap show
different instances, so the user is asked to pick one representative per group.

Overlap between two views is the share of the smaller view that the other one also sees
(|A & B| / min(|A|, |B|): views of one object from two sides share little of the room, so IoU
would split them):
- with a scene point cloud (`graph.extras["scene_points"]`): the visible point sets;
- otherwise: the view frustums (up to `max_range`), estimated by sampling each frustum
  uniformly in volume and testing the samples against the other camera.
The paper asks "which one?" when views do not overlap; a small threshold (0.1) says that.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.geometry.visibility import (
    VisibilityConfig,
    frustum_samples,
    in_view,
    shared_fraction,
    visibility_matrix,
)
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import SCENE_POINTS_KEY, SCENE_VOXEL_KEY
from epg.tasks.extract import unreadable_message
from epg.tasks.query import MapSearch, QueryHit

OverlapFn = Callable[[EmbeddingPoseGraph, NDArray[np.int64]], NDArray[np.float64]]


def frustum_overlaps(graph: EmbeddingPoseGraph, nodes: NDArray[np.int64], max_range: float = 3.0,
                     near: float = 0.1) -> NDArray[np.float64]:
    """Symmetric matrix of frustum overlaps (shared share of the smaller frustum; the frustums
    of one camera model have equal volumes)."""
    n = len(nodes)
    samples = []
    for node in nodes:
        local = frustum_samples(graph.intrinsics(int(node)), near, max_range, seed=int(node))
        T = graph.poses[node]
        samples.append(local @ T[:3, :3].T + T[:3, 3])
    inside = np.zeros((n, n))
    for a in range(n):
        for b in range(n):
            if a != b:
                inside[a, b] = in_view(samples[a], graph.poses[nodes[b]],
                                       graph.intrinsics(int(nodes[b])), near, max_range)[0].mean()
    overlap = (inside + inside.T) / 2
    np.fill_diagonal(overlap, 1.0)
    return overlap


@dataclass
class Group:
    """Results that see the same place; `representative` is the best-scored of them."""

    representative: QueryHit
    members: list[QueryHit]

    def to_json(self) -> dict[str, Any]:
        return {"representative": self.representative.to_json(),
                "members": [m.node for m in self.members],
                "best_score": self.representative.score}


@dataclass
class Disambiguation:
    query: str
    groups: list[Group]
    """Empty when the map does not hold what the query names (`found` False)."""
    overlap_method: str
    candidates: list[QueryHit] = field(default_factory=list)
    found: bool = True
    best_relevance: float = 1.0
    threshold: float = 0.5
    reason: str | None = None
    """Why nothing was searched: the encoder cannot read the query (`MapSearch.unreadable`)."""

    @property
    def ambiguous(self) -> bool:
        return len(self.groups) > 1

    def to_json(self) -> dict[str, Any]:
        """`reason` only when nothing was searched."""
        reason = {} if self.reason is None else {"reason": self.reason}
        return {"query": self.query, "found": self.found, "best_relevance": round(self.best_relevance, 4),
                "threshold": self.threshold, "ambiguous": self.ambiguous,
                "overlap": self.overlap_method, "groups": [g.to_json() for g in self.groups]} | reason

    def not_found_message(self) -> str:
        if self.reason is not None:
            return unreadable_message(self.query, self.reason)
        return (f"I did not find {_with_article(self.query)} in this map (best relevance "
                f"{self.best_relevance:.2f}, below the threshold {self.threshold:.2f})")


def _with_article(phrase: str) -> str:
    """'red backpack' -> 'a red backpack' (phrases that have an article keep theirs)."""
    words = phrase.split()
    if not words or words[0].lower() in {"a", "an", "the", "my", "your", "some", "any"}:
        return phrase
    return ("an " if phrase[0].lower() in "aeiou" else "a ") + phrase


def visible_point_overlaps(graph: EmbeddingPoseGraph, nodes: NDArray[np.int64], points: NDArray[np.float32],
                           max_range: float) -> NDArray[np.float64]:
    """Shared share of the smaller visible point set, for each pair of nodes."""
    voxel = graph.extras.get(SCENE_VOXEL_KEY)
    spacing = None if voxel is None else float(np.asarray(voxel).reshape(-1)[0])
    config = replace(VisibilityConfig(), max_range=float(max_range))
    V = visibility_matrix(points, graph.poses[nodes], [graph.intrinsics(int(n)) for n in nodes], config,
                          spacing=spacing)
    return shared_fraction(V)

def group_hits(graph: EmbeddingPoseGraph, hits: list[QueryHit], overlap_threshold: float = 0.1,
               overlap: OverlapFn | None = None) -> list[Group]:
    """Connected components of the 'views overlap' graph over `hits`, best group first."""
    if not hits:
        return []
    nodes = np.array([h.node for h in hits], dtype=np.int64)
    matrix = (overlap or frustum_overlaps)(graph, nodes)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    count, labels = connected_components(csr_matrix(matrix > overlap_threshold), directed=False)
    groups = []
    for label in range(count):
        members = [h for h, lab in zip(hits, labels) if lab == label]
        members.sort(key=lambda h: -h.score)
        groups.append(Group(members[0], members))
    groups.sort(key=lambda g: -g.representative.score)
    return groups


def relevant_hits(search: MapSearch, text: str, k: int, margin: float) -> list[QueryHit]:
    """The top-k hits that stand out: score >= best - margin * (best - median score of all
    nodes), so only results nearly as good as the best can start a group of their own."""
    hits = search.text(text, k)
    if not hits:
        return []
    floor = hits[0].score - margin * (hits[0].score - float(np.median(search.text_scores(text))))
    return [h for h in hits if h.score >= floor]


def disambiguate(search: MapSearch, text: str, k: int = 10, margin: float = 0.7,
                 overlap_threshold: float = 0.1, max_range: float | None = None) -> Disambiguation:
    """Group the relevant results of a text query by what their views see; a text the
    encoder cannot read is not found, with the reason, and not searched."""
    graph = search.graph
    reason = search.unreadable(text)
    if reason is not None:
        return Disambiguation(text, [], "none", [], False, 0.0, search.relevance_recipe.threshold, reason)
    hits = relevant_hits(search, text, k, margin)
    threshold = search.relevance_recipe.threshold if hits else 0.5
    best = max((h.relevance or 0.0 for h in hits), default=0.0)
    if not hits or best < threshold:
        return Disambiguation(text, [], "none", hits, False, best, threshold)
    scene = graph.extras.get(SCENE_POINTS_KEY)
    reach = max_range if max_range is not None else max(3.0, 7.5 * graph.grid.dl)
    if scene is not None:
        def fn(g: EmbeddingPoseGraph, nodes: NDArray[np.int64]) -> NDArray[np.float64]:
            return visible_point_overlaps(g, nodes, np.asarray(scene), reach)
        method = "visible-points"
    else:
        def fn(g: EmbeddingPoseGraph, nodes: NDArray[np.int64]) -> NDArray[np.float64]:
            return frustum_overlaps(g, nodes, max_range=reach)
        method = "frustum"
    return Disambiguation(text, group_hits(graph, hits, overlap_threshold, fn), method, hits,
                          True, best, threshold)
