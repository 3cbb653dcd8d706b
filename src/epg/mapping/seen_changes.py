"""Changes seen from other viewpoints: a later session's depth against each map node's depth
(docs/design.md section 31).

A session on another route looks at a map node's place from elsewhere, so its view cannot be
compared with the node's (the embeddings lose their similarity within a cell, section 26). Its
geometry can: each map node's depth, put in the world by its pose, is projected into every
session camera that may see it, and each session node's depth into the map node's camera.

- A map point the session sees through (the session's nearest depth around the pixel lies
  beyond it by more than the tolerance) is gone; one it sees where it was is confirmed.
- A session point in front of what the map node saw (in space the node saw as empty) is new.
- Points behind something the session sees are not looked at (an occluder from another
  viewpoint is not a change); depth edges are handled by comparing against the nearest and
  farthest depth of a small window.

A node is `changed` when gone or new points cover CHANGED_SHARE of its pixels, `unchanged`
when the session looked at MIN_SEEN_SHARE of them and found less, otherwise `undetermined`
(with the reason: no depth, nothing in the session looks at it, or too little of it was seen).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import fit_similarity, rotation_angle
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.views import NodeViews
from epg.mapping.heldout import spread_indices

DEPTH_COLUMNS = 160
"""Depth images are compared at most this wide (larger ones are shrunk, nearest pixel first),
so the edge window spans the same share of every camera's view."""
SAMPLE_COLUMNS = 80
"""Map pixels judged per row (the depth is sampled on a grid this wide)."""
MAX_DEPTH_M = 8.0
NEAR_M = 0.1
DEPTH_TOLERANCE_M = 0.05
DEPTH_TOLERANCE_SHARE = 0.03
"""A depth differs when it is off by more than this many metres plus this share of it."""
EDGE_WINDOW = 5
"""Pixels a side of the window whose nearest and farthest depth are compared (depth edges)."""
VIEW_RANGE_M = MAX_DEPTH_M
VIEW_ANGLE_DEG = 90.0
"""Session cameras farther than this from a map node, or turned further from it, are not tried."""
CHANGED_SHARE = 0.01
"""Share of a node's pixels that must be gone or new (more than this, and more than the map's
own floor, `change_floor`) for it to count as changed."""
FLOOR_SAMPLES = 30
FLOOR_QUANTILE = 0.98
"""The map's floor: this quantile of the changed shares of FLOOR_SAMPLES of its nodes against
its other nodes (nothing changed between them)."""
MAX_VIEWS = 24
"""Session cameras tried per map node, nearest first."""
MIN_SEEN_SHARE = 0.3
"""Share of a node's pixels the session must look at to call it unchanged."""
MIN_NEW_VIEWS = 3
"""Session views that must see something in front of a map pixel, and at least half of those
that look there, for it to be new: a depth sensor's stray pixels at edges put points in
front of surfaces in one view at a time (RedKitchen: 1-6 % of every node's pixels, all of
them new, when one view sufficed)."""
SETTLE_CORRESPONDENCE_M = 0.15
SETTLE_ITERATIONS = 20
SETTLE_POINTS = 20_000
SETTLE_MIN_POINTS = 500
SETTLE_MAX = (0.3, 3.0)
"""`settled`: correspondences within this many metres, at most this many iterations and
points a side, at least this many pairs, a move of at most this many metres / degrees."""
CHANGE_STATES = ("changed", "unchanged", "undetermined")


@dataclass(frozen=True)
class NodeChange:
    """What a session saw of one map node's place."""

    node: int
    state: str
    seen: float
    """Share of the node's pixels some session view looked at."""
    changed: float
    """Share of the node's pixels gone or new."""
    views: int
    """Session nodes that looked at it."""
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"node": self.node, "state": self.state, "seen": round(self.seen, 3),
                "changed": round(self.changed, 3), "views": self.views, "reason": self.reason}


def _sample_stride(width: int) -> int:
    """Pixels between the sampled pixels of a depth image `width` wide (SAMPLE_COLUMNS a row)."""
    return max(1, round(width / SAMPLE_COLUMNS))


@dataclass
class _DepthView:
    """A node's depth for the comparisons: the image, its window minimum and maximum, its
    camera and pose, and its sampled world points."""

    depth: NDArray[np.float32]
    nearest: NDArray[np.float32]
    farthest: NDArray[np.float32]
    camera: Intrinsics
    pose: NDArray[np.float64]
    rows: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    """Sampled pixels (flat indices into the depth image) with a valid depth."""
    points: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))

    @classmethod
    def of(cls, depth: NDArray[np.float32], camera: Intrinsics, pose: NDArray[np.float64]) -> _DepthView:
        usable = np.isfinite(depth) & (depth > NEAR_M) & (depth <= MAX_DEPTH_M)
        d = np.where(usable, depth, 0).astype(np.float32)
        if d.shape[1] > DEPTH_COLUMNS:
            size = (DEPTH_COLUMNS, max(1, round(d.shape[0] * DEPTH_COLUMNS / d.shape[1])))
            d = np.asarray(cv2.resize(d, size, interpolation=cv2.INTER_NEAREST), np.float32)
        kernel = np.ones((EDGE_WINDOW, EDGE_WINDOW), np.uint8)
        height, width = d.shape
        camera = camera.scaled(width, height)
        stride = _sample_stride(width)
        v, u = np.mgrid[0:height:stride, 0:width:stride]
        flat = (v * width + u).ravel()
        flat = flat[d.ravel()[flat] > 0]
        z = d.ravel()[flat].astype(np.float64)
        uu, vv = flat % width, flat // width
        local = np.column_stack([(uu - camera.cx) * z / camera.fx, (vv - camera.cy) * z / camera.fy, z])
        nearest = np.asarray(cv2.erode(d, kernel), np.float32)
        farthest = np.asarray(cv2.dilate(d, kernel), np.float32)
        return cls(d, nearest, farthest, camera, pose, flat.astype(np.int64),
                   local @ pose[:3, :3].T + pose[:3, 3])

    def moved(self, T: NDArray[np.float64]) -> _DepthView:
        """The same view with its camera moved by `T` (4x4 rigid, in the world)."""
        return _DepthView(self.depth, self.nearest, self.farthest, self.camera, T @ self.pose, self.rows,
                          self.points @ T[:3, :3].T + T[:3, 3])

    def project(self, points: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Flat pixel index (-1 outside the image or behind the camera) and depth of world points."""
        local = (points - self.pose[:3, 3]) @ self.pose[:3, :3]
        z = local[:, 2]
        safe = np.where(z > NEAR_M, z, 1.0)
        u = np.round(self.camera.fx * local[:, 0] / safe + self.camera.cx).astype(np.int64)
        v = np.round(self.camera.fy * local[:, 1] / safe + self.camera.cy).astype(np.int64)
        height, width = self.depth.shape
        inside = (z > NEAR_M) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        return np.where(inside, v * width + u, -1), z

    def compare(self, points: NDArray[np.float64]
                ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
        """For world points: which this view sees where they are (`same`), which lie in front
        of what it sees (`before`: in space this view saw as empty), and which fall where it
        has a depth (`looked`)."""
        pixel, z = self.project(points)
        looked = pixel >= 0
        at = np.where(looked, pixel, 0)
        looked &= self.depth.ravel()[at] > 0
        tolerance = DEPTH_TOLERANCE_M + DEPTH_TOLERANCE_SHARE * z
        before = looked & (self.nearest.ravel()[at] > z + tolerance)
        same = looked & ~before & (self.farthest.ravel()[at] >= z - tolerance)
        return same, before, looked


def _depth_views(graph: EmbeddingPoseGraph, nodes: list[int]) -> dict[int, _DepthView]:
    """The nodes' depth views (those whose source has depth)."""
    out = {}
    with NodeViews(graph) as views:
        for node in nodes:
            try:
                depth = views.depth(node)
            except EpgError:  # a missing or unreadable source: no depth
                depth = None
            if depth is not None and depth.ndim == 2:
                out[node] = _DepthView.of(np.asarray(depth, np.float32), graph.intrinsics(node),
                                          graph.poses[node])
    return out


def _facing(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, nodes: list[int]
            ) -> dict[int, list[int]]:
    """For each of `nodes` (map nodes), the nearest MAX_VIEWS session cameras that may see its
    place (within VIEW_RANGE_M, turned less than VIEW_ANGLE_DEG), nearest first."""
    if not len(session):
        return {i: [] for i in nodes}
    out = {}
    cos = np.cos(np.radians(VIEW_ANGLE_DEG))
    for i in nodes:
        apart = np.linalg.norm(session.positions - graph.positions[i], axis=1)
        turned = session.poses[:, :3, 2] @ graph.poses[i, :3, 2]
        ok = np.flatnonzero((apart <= VIEW_RANGE_M) & (turned >= cos))
        out[i] = ok[np.argsort(apart[ok], kind="stable")][:MAX_VIEWS].tolist()
    return out


@dataclass(frozen=True)
class ChangeFloor:
    """The changed share above which a node counts as changed: CHANGED_SHARE, or what the
    map's own nodes show of each other where nothing changed (their depth noise and pose
    error), whichever is larger."""

    share: float
    source: str


def change_floor(graph: EmbeddingPoseGraph, samples: int = FLOOR_SAMPLES) -> ChangeFloor:
    """The map's own floor (`ChangeFloor`): up to `samples` of its nodes, spread over it, each
    judged against the map's other nodes; the FLOOR_QUANTILE of their changed shares."""
    nodes = spread_indices(len(graph), samples).tolist()
    facing = _facing(graph, graph, nodes)
    wanted = sorted({j for i in nodes for j in facing[i]} | set(nodes))
    views = _depth_views(graph, wanted)
    shares = [_judged(i, views[i], [views[j] for j in facing[i] if j != i and j in views]).changed
              for i in nodes if i in views]
    if not shares:
        return ChangeFloor(CHANGED_SHARE, "default (the map has no depth to measure its own noise)")
    measured = float(np.quantile(shares, FLOOR_QUANTILE))
    return ChangeFloor(max(CHANGED_SHARE, measured), f"measured on {len(shares)} of the map's nodes "
                       f"against its others ({measured:.3f}; at least {CHANGED_SHARE:g})")


def seen_changes(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, nodes: list[int] | None = None,
                 floor: ChangeFloor | None = None) -> list[NodeChange]:
    """Each map node's place (or those of `nodes`) as the session's depth saw it: changed,
    unchanged or undetermined (why), from wherever the session looked (see the module), with
    the map's `change_floor` unless `floor` is given. Both maps must be in one frame (align
    the session first)."""
    chosen = list(range(len(graph))) if nodes is None else [int(n) for n in nodes]
    facing = _facing(graph, session, chosen)
    wanted = sorted({j for i in chosen for j in facing[i]})
    theirs = _depth_views(session, wanted)
    if not theirs:
        why = "the session has no depth" if wanted else "no session camera looks at it"
        return [NodeChange(i, "undetermined", 0.0, 0.0, 0, why) for i in chosen]
    ours = _depth_views(graph, chosen)
    share = (floor or change_floor(graph)).share
    snap = settled(list(ours.values()), list(theirs.values()))
    theirs = {j: v.moved(snap) for j, v in theirs.items()}
    return [_judged(i, ours.get(i), [theirs[j] for j in facing[i] if j in theirs], share) for i in chosen]


def settled(ours: list[_DepthView], theirs: list[_DepthView]) -> NDArray[np.float64]:
    """The small rigid move (4x4) that settles the session's depth onto the map's (trimmed
    point-to-point ICP, scipy's cKDTree and Kabsch): an alignment a few centimetres and a
    fraction of a degree off puts every depth edge beside itself (world 1's walk2 aligned by its
    node images, 5.5 cm / 0.55 deg off: 2 of 6 nodes called changed were not). The identity when
    too few points correspond or the move would exceed SETTLE_MAX (then the alignment is not
    one this refines)."""
    if not ours or not theirs:
        return np.eye(4)
    target = _thinned(np.concatenate([v.points for v in ours]))
    source = _thinned(np.concatenate([v.points for v in theirs]))
    tree, T = cKDTree(target), np.eye(4)
    for _ in range(SETTLE_ITERATIONS):
        moved = source @ T[:3, :3].T + T[:3, 3]
        distance, nearest = tree.query(moved, distance_upper_bound=SETTLE_CORRESPONDENCE_M)
        paired = np.isfinite(distance)
        if paired.sum() < SETTLE_MIN_POINTS:
            return np.eye(4)
        step = fit_similarity(moved[paired], target[nearest[paired]])
        T = step @ T
        if np.linalg.norm(step[:3, 3]) < 1e-4:
            break
    angle = float(np.degrees(rotation_angle(T[:3, :3])))
    return T if np.linalg.norm(T[:3, 3]) <= SETTLE_MAX[0] and angle <= SETTLE_MAX[1] else np.eye(4)


def _thinned(points: NDArray[np.float64]) -> NDArray[np.float64]:
    step = max(1, len(points) // SETTLE_POINTS)
    return points[::step]


def _judged(node: int, mine: _DepthView | None, views: list[_DepthView], share: float = CHANGED_SHARE
            ) -> NodeChange:
    """One map node against the session views that may see it."""
    if mine is None:
        return NodeChange(node, "undetermined", 0.0, 0.0, 0, "the map node has no depth")
    if not len(mine.rows):
        return NodeChange(node, "undetermined", 0.0, 0.0, 0, "the map node's depth has no valid pixel")
    same, gone = np.zeros(len(mine.rows), bool), np.zeros(len(mine.rows), bool)
    ahead_votes, looked_votes = np.zeros(len(mine.rows), np.int64), np.zeros(len(mine.rows), np.int64)
    index = {int(r): k for k, r in enumerate(mine.rows)}
    looking = 0
    for view in views:
        agree, through, _ = view.compare(mine.points)
        _, ahead, looked = mine.compare(view.points)
        if agree.any() or through.any() or ahead.any():
            looking += 1
        same |= agree
        gone |= through
        ahead_votes[np.unique(_sampled(mine, view.points[ahead], index))] += 1
        looked_votes[np.unique(_sampled(mine, view.points[looked], index))] += 1
    new = (ahead_votes >= MIN_NEW_VIEWS) & (2 * ahead_votes >= looked_votes)
    changed = float(np.mean((gone & ~same) | new))
    seen = float(np.mean(same | gone | new))
    if changed > share:
        return NodeChange(node, "changed", seen, changed, looking)
    if seen >= MIN_SEEN_SHARE:
        return NodeChange(node, "unchanged", seen, changed, looking)
    why = ("no session camera looks at it" if not looking else
           f"the session looked at too little of it ({seen:.0%} of its pixels, {MIN_SEEN_SHARE:.0%} needed)")
    return NodeChange(node, "undetermined", seen, changed, looking, why)


def _sampled(mine: _DepthView, points: NDArray[np.float64], index: dict[int, int]) -> NDArray[np.int64]:
    """The sampled pixels of `mine` nearest where world points fall in its image."""
    pixel, _ = mine.project(points)
    width = mine.depth.shape[1]
    stride = _sample_stride(width)
    u, v = pixel % width, pixel // width
    snapped = (v // stride * stride) * width + u // stride * stride
    found = [index.get(int(p), -1) for p in snapped[pixel >= 0].tolist()]
    return np.asarray([k for k in found if k >= 0], np.int64)
