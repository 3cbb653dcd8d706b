"""Session alignment from the nodes' images, for maps without scene clouds (docs/design.md
section 27).

Each of up to MAX_SESSION_VIEWS session nodes (`chosen_views`) is paired with its
VIEW_CANDIDATES nearest map nodes in the localization space (the first step of the map's own
re-localization), and each pair's essential matrix (`epg.geometry.twoview`) gives the session
camera's rotation in the map's world and the line its centre lies on. The transform is the
rotation most pairs agree on (within VIEW_AGREE_DEG, averaged by scipy) and the translation
(and scale) closest to those pairs' lines. It is accepted when the agreeing pairs come from at
least MIN_VIEW_NODES session nodes and as many map nodes, MIN_OFF_PLANE_PAIRS of them match
off a single plane (a photograph hung in two worlds makes a few pairs agree, all on its plane;
the same place seen again makes many, on several surfaces), and the transform's predictions
come true (`confirm_prediction`): where it puts a session node beside a map node facing the
same way, their images must match and agree with it, for at least MIN_CONFIRMED_SHARE of those
nodes. Two rooms that look alike turned by 180 deg make a few neighbouring nodes agree on a
wrong transform, but the transform then puts the rest of the session beside map nodes whose
images do not match theirs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import pose_errors, rotation_angle, similarity_scale, transform_poses
from epg.geometry.twoview import RelativeView, ViewFeatures, relative_view, view_features
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.views import NodeViews
from epg.mapping.heldout import spread_indices
from epg.presets import environment_of_build
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import facing_nodes, pose_matrices

MAX_SESSION_VIEWS = 60
"""Session nodes matched (`chosen_views`)."""
SCORED_VIEWS = 20_000
"""Session nodes (spread evenly) whose nearest map node is looked up to choose the rest."""
VIEW_CANDIDATES = 6
VIEW_AGREE_DEG = 3.0
"""Pairs agree on a rotation within this angle (matched pairs' rotations scatter 1-4 deg)."""
VIEW_TRIM_M = 0.05
"""Pairs farther than max(3 x the median, this) from the fitted point leave the fit."""
MIN_VIEW_NODES = 4
"""Distinct session nodes, and distinct map nodes, the agreeing pairs must come from."""
OFF_PLANE_SHARE = 0.8
MIN_OFF_PLANE_PAIRS = 2
"""Agreeing pairs whose inliers one homography explains at most OFF_PLANE_SHARE of: a picture
hung in two worlds matches on its plane alone (0.93-1.0), a place seen again off it too
(RedKitchen 0.3-0.4; the generated walks 0.0-0.8). Figures: docs/design.md section 27."""
PREDICT_M = 1.0
PREDICT_DEG = 30.0
"""A session node the transform puts within this distance of a map node, viewing within this
angle of its direction, sees what that node sees (`predicted_pairs`)."""
CONFIRM_DEG = 2 * VIEW_AGREE_DEG
CONFIRM_M = 0.25
"""A predicted pair confirms the transform when its images' rotation is within CONFIRM_DEG of
it and its line passes within CONFIRM_M of the moved session node."""
MIN_CONFIRMED_SHARE = 0.5
"""Predicted pairs that must confirm the transform (one world's two walks 0.70-0.75, RedKitchen's
halves 0.96, two look-alike rooms 0.11-0.21: docs/design.md section 27)."""
MAX_PREDICTED = MAX_SESSION_VIEWS
"""Predicted pairs matched at most (spread evenly over the session's time)."""
BUNDLE_NODES_PER_FRAME = 2
"""Map nodes each frame of a bundle is matched with (`bundle_views`): the nearest beside it. Two,
not one: a short stretch stands beside few nodes, and 4 distinct ones must agree (seeds 30-33:
own correct bundles known 68/74 with one, 71/74 with two, nothing else changed; docs/design.md
section 30)."""
ACCURACY_M = 0.25
ACCURACY_DEG = 3.0
"""The accuracy an accepted alignment must reach (`accuracy_bounds`): issue 32's target."""
BOUND_SIGMAS = 3.0
"""Standard errors an accuracy bound spans."""
MIN_LINE_SIGMA_M = 0.01
"""Floor of the lines' scatter (a few pairs can fit their lines exactly)."""


@dataclass(frozen=True)
class ViewPair:
    """A session node matched to a map node, in the map's world."""

    session_node: int
    map_node: int
    view: RelativeView
    rotation: NDArray[np.float64]
    """The session-to-map rotation this pair alone implies."""
    centre: NDArray[np.float64]
    """The map node's camera centre: the session camera lies on `centre + l * direction`."""
    direction: NDArray[np.float64]
    session_centre: NDArray[np.float64]

    @classmethod
    def between(cls, seen: NDArray[np.float64], there: NDArray[np.float64], node: int, map_node: int,
                view: RelativeView) -> ViewPair:
        """The pair of a session node at pose `seen` and a map node at pose `there` (4x4, each in
        its map's world) whose images gave `view` (the session camera seen from the map's)."""
        return cls(node, map_node, view, there[:3, :3] @ view.rotation @ seen[:3, :3].T,
                   there[:3, 3].copy(), there[:3, :3] @ view.direction, seen[:3, 3].copy())


@dataclass
class ViewAlignment:
    """The transform the node images agree on, and how well."""

    transform: NDArray[np.float64]
    pairs: int
    agreeing: int
    session_nodes: int
    map_nodes: int
    residual_m: float
    residual_deg: float
    accepted: bool
    reason: str
    members: list[ViewPair] = field(default_factory=list)
    """The agreeing pairs."""
    off_plane: int = 0
    """Agreeing pairs whose matches do not lie on one plane (`RelativeView.plane`)."""
    predicted: int = 0
    """Pairs of nodes the transform says see one place (`predicted_pairs`), when checked."""
    confirmed: int = 0
    """Of those, the pairs whose images match and agree with the transform."""
    bound_m: float = float("nan")
    bound_deg: float = float("nan")
    """How far off the transform may be (`accuracy_bounds`), NaN when not reached."""

    def to_json(self) -> dict[str, Any]:
        return {"pairs": self.pairs, "agreeing_pairs": self.agreeing, "off_plane_pairs": self.off_plane,
                "predicted_pairs": self.predicted, "confirmed_pairs": self.confirmed,
                "session_nodes": self.session_nodes,
                "map_nodes": self.map_nodes, "residual_m": _rounded(self.residual_m, 4),
                "residual_deg": _rounded(self.residual_deg, 3), "bound_m": _rounded(self.bound_m, 4),
                "bound_deg": _rounded(self.bound_deg, 3), "accepted": self.accepted,
                "reason": self.reason}


def _rounded(value: float, digits: int) -> float | None:
    return round(value, digits) if np.isfinite(value) else None


class _Features:
    """Each node's features, computed once (None when its image is not here)."""

    def __init__(self, graph: EmbeddingPoseGraph) -> None:
        self.graph, self.views = graph, NodeViews(graph)
        self._done: dict[int, ViewFeatures | None] = {}

    def __call__(self, node: int) -> ViewFeatures | None:
        if node not in self._done:
            image = self.views.image_or_none(node)
            self._done[node] = None if image is None else view_features(image, self.graph.intrinsics(node))
        return self._done[node]

    def found(self) -> bool:
        """Whether any node's image was here."""
        return any(f is not None for f in self._done.values())

    def close(self) -> None:
        self.views.close()


def chosen_views(session: EmbeddingPoseGraph, search: MapSearch, max_views: int = MAX_SESSION_VIEWS
                 ) -> NDArray[np.int64]:
    """The session nodes to match: half spread evenly over time, half those most like some map
    node (where a session overlapping the map in part overlaps it), all when there are few."""
    order = np.argsort(session.timestamps, kind="stable").astype(np.int64)
    if len(order) <= max_views:
        return order
    even = order[spread_indices(len(order), max_views // 2)]
    rest = np.setdiff1d(order[spread_indices(len(order), SCORED_VIEWS)], even)
    vectors = np.asarray(session.embedding("localization"), dtype=np.float32)[rest]
    best = np.array([hits[0].score if hits else -1.0 for hits in search.search("localization", vectors, 1)])
    liked = rest[np.argsort(-best, kind="stable")[:max_views - len(even)]]
    return np.sort(np.concatenate([even, liked]))


def view_pairs(session: EmbeddingPoseGraph, target: EmbeddingPoseGraph, search: MapSearch,
               max_views: int = MAX_SESSION_VIEWS, candidates: int = VIEW_CANDIDATES,
               progress: bool = False) -> list[ViewPair]:
    """Session nodes matched to their nearest map nodes by two-view geometry; EpgError when
    either map's node images are not here (neither source nor thumbnails)."""
    ours, theirs = _Features(session), _Features(target)
    try:
        return _matched_pairs(session, target, search, ours, theirs, max_views, candidates, progress)
    finally:
        ours.close()
        theirs.close()


def _matched_pairs(session: EmbeddingPoseGraph, target: EmbeddingPoseGraph, search: MapSearch,
                   ours: _Features, theirs: _Features, max_views: int, candidates: int,
                   progress: bool) -> list[ViewPair]:
    chosen = chosen_views(session, search, max_views)
    vectors = np.asarray(session.embedding("localization"), dtype=np.float32)[chosen]
    found = search.search("localization", vectors, candidates)
    pairs: list[ViewPair] = []
    for node, hits in tqdm(list(zip(chosen.tolist(), found)), desc="matching node images",
                           unit="node", disable=not progress, leave=False):
        pairs.extend(p for p in (_pair(session, target, ours, theirs, node, hit.node) for hit in hits)
                     if p is not None)
    if not (ours.found() and theirs.found()):
        raise EpgError("the node images of " + ("the session" if not ours.found() else "the map") +
                       " are not here")
    return pairs


def _pair(session: EmbeddingPoseGraph, target: EmbeddingPoseGraph, ours: _Features, theirs: _Features,
          node: int, map_node: int) -> ViewPair | None:
    """Session node `node` matched to map node `map_node`, None when their images do not match."""
    mine = ours(node)
    features = None if mine is None else theirs(map_node)
    view = None if mine is None or features is None else relative_view(features, mine)
    return None if view is None else ViewPair.between(session.poses[node], target.poses[map_node], node,
                                                      map_node, view)


def predicted_pairs(session: EmbeddingPoseGraph, target: EmbeddingPoseGraph, T: NDArray[np.float64],
                    max_pairs: int = MAX_PREDICTED) -> list[tuple[int, int]]:
    """(session node, map node) pairs that `T` says see one place (`beside_nodes` of the session's
    nodes moved by `T`, in time order); at most `max_pairs`, spread evenly over the session's time."""
    if not len(session) or not len(target):
        return []
    order = np.argsort(session.timestamps, kind="stable")
    placed = beside_nodes(target, transform_poses(T, session.poses[order]), similarity_scale(T))
    out = [(int(order[row]), node) for row, node in placed]
    return [out[i] for i in spread_indices(len(out), max_pairs)] if len(out) > max_pairs else out


def beside_nodes(target: EmbeddingPoseGraph, poses: NDArray[np.float64], scale: float = 1.0,
                 per_pose: int = 1) -> list[tuple[int, int]]:
    """(row, map node) for each of `poses` [n, 4, 4] (in the map's world) and the map nodes within
    PREDICT_M (times `scale`) viewing within PREDICT_DEG of its direction (`facing_nodes`): the
    `per_pose` nearest."""
    if not len(poses) or not len(target):
        return []
    out = []
    for row, candidates in enumerate(facing_nodes(target, poses, PREDICT_M * scale, PREDICT_DEG)):
        if len(candidates):
            distance = np.linalg.norm(target.positions[candidates] - poses[row, :3, 3], axis=1)
            out += [(row, int(c)) for c in candidates[np.argsort(distance, kind="stable")[:per_pose]]]
    return out


def confirm_prediction(alignment: ViewAlignment, session: EmbeddingPoseGraph, target: EmbeddingPoseGraph,
                       ours: _Features, theirs: _Features, matched: list[ViewPair]) -> None:
    """Check an accepted `alignment` where it predicts what the images show (`predicted_pairs`):
    it stays accepted when at least MIN_CONFIRMED_SHARE of those pairs (and MIN_VIEW_NODES)
    match and agree with it (`confirms`); `matched` are the pairs already matched."""
    known = {(p.session_node, p.map_node): p for p in matched}
    predicted = predicted_pairs(session, target, alignment.transform)
    checked = [known[pair] if pair in known else _pair(session, target, ours, theirs, *pair)
               for pair in predicted]
    alignment.predicted = len(predicted)
    alignment.confirmed = sum(p is not None and confirms(p, alignment.transform) for p in checked)
    needed = max(MIN_VIEW_NODES, int(np.ceil(MIN_CONFIRMED_SHARE * len(predicted))))
    if alignment.confirmed < needed:
        alignment.accepted = False
        alignment.reason = (f"the transform puts {len(predicted)} session nodes beside map nodes facing the "
                            f"same way, but only {alignment.confirmed} of those pairs' images match there "
                            f"({needed} needed): the views do not support it (look-alike places?)")


def confirms(pair: ViewPair, T: NDArray[np.float64]) -> bool:
    """Whether `pair`'s images agree with transform `T` (CONFIRM_DEG, CONFIRM_M)."""
    R = T[:3, :3] / similarity_scale(T)
    angle = float(np.degrees(rotation_angle((pair.rotation @ R.T)[None]))[0])
    return angle <= CONFIRM_DEG and float(_line_distances([pair], T)[0]) <= CONFIRM_M * similarity_scale(T)


def _line_fit(pairs: list[ViewPair], R: NDArray[np.float64], scale: bool
              ) -> tuple[NDArray[np.float64], float]:
    """Translation (and scale) putting each rotated session centre nearest its pair's line."""
    rows, rhs = [], []
    for p in pairs:
        across = np.eye(3) - np.outer(p.direction, p.direction)
        moved = across @ R @ p.session_centre
        rows.append(np.column_stack([moved, across]) if scale else across)
        rhs.append(across @ (p.centre - (0 if scale else R @ p.session_centre)))
    A, b = np.vstack(rows), np.concatenate(rhs)
    solution, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    solution = solution.astype(np.float64)
    if scale and rank < 4:
        return _line_fit(pairs, R, False)
    return (solution[1:], float(solution[0])) if scale else (solution, 1.0)


def _line_distances(pairs: list[ViewPair], T: NDArray[np.float64]) -> NDArray[np.float64]:
    out = []
    for p in pairs:
        offset = T[:3, :3] @ p.session_centre + T[:3, 3] - p.centre
        out.append(np.linalg.norm(offset - (offset @ p.direction) * p.direction))
    return np.asarray(out)


def view_consensus(pairs: list[ViewPair], scale: bool = False) -> ViewAlignment:
    """The transform most pairs agree on (see the module), accepted or not."""
    if not pairs:
        return ViewAlignment(np.eye(4), 0, 0, 0, 0, float("nan"), float("nan"), False,
                             "no session node image matched a map node image")
    rotations = np.stack([p.rotation for p in pairs])
    spread = np.degrees(rotation_angle(rotations[:, None] @ np.swapaxes(rotations, 1, 2)[None]))
    members = np.flatnonzero(spread[int(np.argmax((spread <= VIEW_AGREE_DEG).sum(axis=1)))] <= VIEW_AGREE_DEG)
    T = np.eye(4)
    for attempt in range(3):
        chosen = [pairs[i] for i in members]
        weights = np.array([p.view.inliers for p in chosen], dtype=np.float64)
        R = Rotation.from_matrix(np.stack([p.rotation for p in chosen])).mean(weights=weights).as_matrix()
        t, s = _line_fit(chosen, R, scale)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = s * R, t
        distances = _line_distances(chosen, T)
        keep = distances <= max(3 * float(np.median(distances)), VIEW_TRIM_M)
        if keep.all() or keep.sum() < 2 or attempt == 2:
            break
        members = members[keep]
    chosen = [pairs[i] for i in members]
    angles = np.degrees(rotation_angle(np.stack([p.rotation for p in chosen]) @ R.T))
    nodes = (len({p.session_node for p in chosen}), len({p.map_node for p in chosen}))
    off_plane = sum(p.view.plane <= OFF_PLANE_SHARE for p in chosen)
    bounds = accuracy_bounds(chosen, T)
    return ViewAlignment(T, len(pairs), len(chosen), nodes[0], nodes[1], rms(_line_distances(chosen, T)),
                         rms(angles), *_judged(nodes, off_plane), chosen, off_plane,
                         bound_m=bounds[0], bound_deg=bounds[1])


def accuracy_bounds(members: list[ViewPair], T: NDArray[np.float64],
                    positions: NDArray[np.float64] | None = None) -> tuple[float, float]:
    """How far off (metres, over the session `positions` [n, 3], default the members' session
    centres; degrees) the transform fitted to `members` may be: BOUND_SIGMAS standard errors of
    the rotation (the members' scatter, over the session nodes they come from) and of the
    translation (the line fit's covariance: lines that all run one way, as along a road, leave
    the translation along them unfixed), plus the rotation's error carried from the members'
    centre to the session's nodes."""
    nodes = len({p.session_node for p in members})
    if len(members) < 2 or nodes < 2:
        return float("inf"), float("inf")
    R = T[:3, :3] / similarity_scale(T)
    angles = np.degrees(rotation_angle(np.stack([p.rotation for p in members]) @ R.T))
    degrees = BOUND_SIGMAS * rms(angles) / np.sqrt(nodes - 1)
    normal = sum(np.eye(3) - np.outer(p.direction, p.direction) for p in members)
    scatter = max(float(np.sum(_line_distances(members, T) ** 2)) / max(2 * len(members) - 3, 1),
                  MIN_LINE_SIGMA_M ** 2)
    smallest = float(np.linalg.eigvalsh(normal)[0])
    along = BOUND_SIGMAS * np.sqrt(scatter / smallest) if smallest > 1e-9 else float("inf")
    centres = np.stack([p.session_centre for p in members])
    spots = centres if positions is None else np.asarray(positions, np.float64).reshape(-1, 3)
    extent = float(np.sqrt(np.mean(np.sum((spots - centres.mean(axis=0)) ** 2, axis=1))))
    return float(along + np.radians(degrees) * similarity_scale(T) * extent), float(degrees)


def require_accuracy(alignment: ViewAlignment, positions: NDArray[np.float64]) -> None:
    """Refuse an accepted `alignment` whose `accuracy_bounds` over the session's node
    `positions` exceed ACCURACY_M / ACCURACY_DEG, saying so: an alignment that may be off by
    more than that is not given as known."""
    bounds = accuracy_bounds(alignment.members, alignment.transform, positions)
    alignment.bound_m, alignment.bound_deg = bounds
    if alignment.accepted and (alignment.bound_m > ACCURACY_M or alignment.bound_deg > ACCURACY_DEG):
        alignment.accepted = False
        alignment.reason = (f"the node images fix the transform only to {alignment.bound_m:.2f} m / "
                            f"{alignment.bound_deg:.1f} deg ({ACCURACY_M:g} m / {ACCURACY_DEG:g} deg "
                            f"needed; {BOUND_SIGMAS:g} standard errors)")


def _judged(nodes: tuple[int, int], off_plane: int) -> tuple[bool, str]:
    """Accepted, or why not (see the module)."""
    if min(nodes) < MIN_VIEW_NODES:
        return False, (f"the node images agree on one transform from only {nodes[0]} session and "
                       f"{nodes[1]} map nodes ({MIN_VIEW_NODES} of each needed)")
    if off_plane < MIN_OFF_PLANE_PAIRS:
        return False, (f"the agreeing node images match on one plane only ({off_plane} of their pairs "
                       f"off a plane, {MIN_OFF_PLANE_PAIRS} needed): a picture or a wall both places have")
    return True, ""


def rms(values: NDArray[np.float64]) -> float:
    """Root mean square, NaN for none."""
    return float(np.sqrt(np.mean(values ** 2))) if len(values) else float("nan")


def align_by_views(session: EmbeddingPoseGraph, target: EmbeddingPoseGraph, search: MapSearch,
                   scale: bool = False, progress: bool = False) -> ViewAlignment | None:
    """The node images' alignment, or None when either map's node images are not here."""
    ours, theirs = _Features(session), _Features(target)
    try:
        try:
            pairs = _matched_pairs(session, target, search, ours, theirs, MAX_SESSION_VIEWS,
                                   VIEW_CANDIDATES, progress)
        except EpgError:
            return None
        alignment = view_consensus(pairs, scale)
        if alignment.accepted:
            confirm_prediction(alignment, session, target, ours, theirs, pairs)
        if alignment.accepted:
            require_accuracy(alignment, session.positions)
        return alignment
    finally:
        ours.close()
        theirs.close()


def bundle_views(target: EmbeddingPoseGraph, images: Sequence[NDArray[np.uint8]],
                 intrinsics: Sequence[Intrinsics], odometry: ArrayLike, pose: NDArray[np.float64],
                 middle: int) -> ViewAlignment | None:
    """Do the map's node images confirm a bundle's estimate `pose` (of frame `middle`)? Each frame
    the estimate and `odometry` put beside a map node (`beside_nodes`) is matched with that
    node's image, and the pairs' consensus (`view_consensus`, the rules that accept a session
    alignment) must hold, confirm at least MIN_CONFIRMED_SHARE of those frames, and put the
    middle frame within the map's coarse threshold and PREDICT_DEG of `pose`. The alignment's
    `transform` takes the bundle's odometry into the map (its pose of the middle frame is
    `transform @ odometry[middle]`); None when the map's node images are not here. A stretch
    the map saw only in part is checked on the part it saw, where the frames' embeddings cannot
    tell a part seen from a place that resembles it (docs/design.md section 30)."""
    T = np.asarray(odometry, dtype=np.float64)
    estimate = pose @ np.linalg.inv(T[middle])
    placed = beside_nodes(target, transform_poses(estimate, T), per_pose=BUNDLE_NODES_PER_FRAME)
    theirs, ours = _Features(target), _FrameFeatures(images, intrinsics)
    try:
        pairs = [p for p in (_frame_pair(target, theirs, ours, T, row, node) for row, node in placed)
                 if p is not None]
        if placed and not theirs.found():
            return None
    finally:
        theirs.close()
    alignment = view_consensus(pairs)
    alignment.predicted = len({row for row, _ in placed})
    alignment.confirmed = len({p.session_node for p in pairs if confirms(p, alignment.transform)})
    if not alignment.accepted:
        return alignment
    needed = int(np.ceil(MIN_CONFIRMED_SHARE * alignment.predicted))
    dxyz, dang = pose_errors(alignment.transform @ T[middle], pose)
    coarse = environment_of_build(target.build, target.grid.dl).coarse_m
    if alignment.confirmed < needed:
        alignment.accepted = False
        alignment.reason = (f"the estimate puts {alignment.predicted} frames beside map nodes facing the "
                            f"same way, but only {alignment.confirmed} of them match there ({needed} needed)")
    elif dxyz[0] > coarse or dang[0] > PREDICT_DEG:
        alignment.accepted = False
        alignment.reason = (f"the node images agree on a pose {dxyz[0]:.2f} m / {dang[0]:.0f} deg from the "
                            f"estimate ({coarse:g} m / {PREDICT_DEG:g} deg allowed)")
    return alignment


class _FrameFeatures:
    """Each bundle frame's features, computed once (a frame is matched with several nodes)."""

    def __init__(self, images: Sequence[NDArray[np.uint8]], intrinsics: Sequence[Intrinsics]) -> None:
        self.images, self.intrinsics = images, intrinsics
        self._done: dict[int, ViewFeatures] = {}

    def __call__(self, row: int) -> ViewFeatures:
        if row not in self._done:
            self._done[row] = view_features(self.images[row], self.intrinsics[row])
        return self._done[row]


def _frame_pair(target: EmbeddingPoseGraph, theirs: _Features, ours: _FrameFeatures,
                odometry: NDArray[np.float64], row: int, node: int) -> ViewPair | None:
    """Bundle frame `row` matched with map node `node`'s image, None when they do not match."""
    features = theirs(node)
    view = None if features is None else relative_view(features, ours(row))
    if view is None:
        return None
    return ViewPair.between(odometry[row], pose_matrices(target, node), row, node, view)
