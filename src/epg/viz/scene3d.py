"""The 3-D scene of a map, as plain arrays, shared by the live viewer and the HTML export.

One description, built once by `build_scene`, so the live viewer (`epg.viz.viewer.serve`) and
the offline page (`epg.viz.viewer.export_html`) always show the same thing:

- one camera frustum per node (line segments, OpenCV camera axes, a small triangle on the
  image's top edge), coloured by a per-node score, or without one by time along the walk;
- the node images as small thumbnails (within a byte budget, so the offline page stays small);
- a floor grid under the map with a scale (its cell size in metres, a round number);
- the traversal and spatial edges, an optional path of nodes (highlighted) with its goal;
- the scene point cloud, subsampled to a point budget and coloured by height;
- the angular partition of the grid (paper Fig. 3): a sphere with its pitch-ring and yaw-cell
  boundaries and the cell centres, coloured by how many nodes look into each cell, placed
  beside the map and labelled; off by default (it is a diagram of directions, not a place).

The initial camera fits the map (nodes and cloud, not the diagram) in the view.

World units are metres; `up` is the map's gravity up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.geometry.camera import Intrinsics
from epg.geometry.grid import AngularPartition, GridConfig
from epg.geometry.poses import direction_from_yaw_pitch, horizontal_basis
from epg.graph.epg import EDGE_KINDS, EmbeddingPoseGraph
from epg.graph.views import NodeViews

if TYPE_CHECKING:
    from epg.tasks.query import MapSearch

FRUSTUM_SEGMENTS = 10
"""Segments per frustum: 4 apex-to-corner, 4 image border, 2 for the 'top' triangle."""
DEFAULT_MAX_POINTS = 200_000
NO_SCORE_RGB = (150, 150, 150)
EMPTY_CELL_RGB = (190, 190, 190)
PATH_RGB = (25, 25, 25)
GOAL_RGB = (230, 0, 190)
START_RGB = (20, 170, 70)
EDGE_RGB = {"traversal": (49, 130, 189), "spatial": (175, 175, 175)}
SCORE_COLORMAP = "turbo"
"""Dark blue (low) to red (high): both ends stay visible on viser's white background."""
SCORE_RANGE = (0.05, 0.95)
"""Part of the colormap used, leaving out its darkest and palest ends."""
TIME_COLORMAP = "viridis"
TIME_RANGE = (0.0, 0.9)
"""Without a query, frustums go from purple (start of the walk) to yellow-green (end)."""
THUMBNAIL_BUDGET_BYTES = 3_000_000
"""Encoded node thumbnails the scene may carry in all (the offline page embeds them)."""
THUMBNAIL_WIDTHS = (128, 96, 64, 48)
"""Thumbnail widths tried, largest first, until every node fits the budget (then fewer nodes)."""
VIEW_FOV_DEG = 50.0
"""Vertical field of view of the initial camera."""
HEIGHT_COLORMAP = "bone"
HEIGHT_RANGE = (0.45, 0.92)
"""The cloud is a muted blue-grey ramp by height, so the score colours stand out on it."""
ARC_STEPS_PER_TURN = 96
CEILING_MARGIN_M = 0.0
"""Cloud points higher than the highest camera by more than this are cut by default."""
FALLBACK_INTRINSICS = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
"""Used to draw nodes whose sequence records no intrinsics (60-degree-ish field of view)."""


def colormap_rgb(values: ArrayLike, name: str, span: tuple[float, float] = (0.0, 1.0)) -> NDArray[np.uint8]:
    """uint8 RGB [N, 3] of `values` in [0, 1] through the part `span` of matplotlib's colormap."""
    from matplotlib import colormaps

    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    return (colormaps[name](span[0] + v * (span[1] - span[0]))[..., :3] * 255.0 + 0.5).astype(np.uint8)


def normalize_scores(scores: ArrayLike) -> NDArray[np.float64]:
    """Scores mapped to [0, 1] (min to max); all ones when they are all equal."""
    s = np.asarray(scores, dtype=np.float64)
    lo, hi = float(s.min()), float(s.max())
    return np.ones_like(s) if hi - lo <= 1e-12 else (s - lo) / (hi - lo)


def score_colors(scores: ArrayLike | None, n: int) -> NDArray[np.uint8]:
    """Per-node colours: the score colormap over min..max, or grey without scores."""
    if scores is None:
        return np.tile(np.array(NO_SCORE_RGB, np.uint8), (n, 1))
    return colormap_rgb(normalize_scores(scores), SCORE_COLORMAP, SCORE_RANGE)


def time_order(graph: EmbeddingPoseGraph) -> NDArray[np.float64]:
    """[N] each node's place along the walk in [0, 1] (sequences one after the other, each in
    time order)."""
    n = len(graph)
    if n < 2:
        return np.zeros(n)
    order = np.lexsort((np.asarray(graph.timestamps), np.asarray(graph.sequence)))
    rank = np.empty(n)
    rank[order] = np.arange(n)
    return rank / (n - 1)


def time_colors(graph: EmbeddingPoseGraph) -> NDArray[np.uint8]:
    """[N, 3] frustum colours by time along the walk (TIME_COLORMAP)."""
    return colormap_rgb(time_order(graph), TIME_COLORMAP, TIME_RANGE)


def nice_step(length: float, cells: int = 10) -> float:
    """A round cell size (1, 2 or 5 x 10^k metres) that cuts `length` into about `cells`."""
    raw = max(length, 1e-6) / cells
    power = 10.0 ** math.floor(math.log10(raw))
    return float(next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw))


@dataclass
class FloorGrid:
    """A square grid on the floor plane under the map (normal = up)."""

    centre: NDArray[np.float64]
    size: float
    """Side length in metres."""
    cell: float
    """Cell size in metres (the scale)."""
    wxyz: NDArray[np.float64]
    """Rotation taking the grid's xy plane to the horizontal plane (z to up, x to e1)."""


def floor_grid(positions: NDArray[np.float64], cloud: NDArray[np.float32], up: NDArray[np.float64]
               ) -> FloorGrid:
    """The grid under the map: at the lowest node or the cloud's floor (1st percentile of its
    heights), centred under nodes and cloud bulk, a round number of round cells wide."""
    from scipy.spatial.transform import Rotation

    e1, e2 = horizontal_basis(up)
    p = positions.reshape(-1, 3)
    c = cloud.reshape(-1, 3).astype(np.float64)

    def span(axis: NDArray[np.float64]) -> tuple[float, float]:
        values = [p @ axis] + ([np.percentile(c @ axis, [1, 99])] if len(c) else [])
        joined = np.concatenate(values)
        return float(joined.min()), float(joined.max())

    (a0, a1), (b0, b1) = span(e1), span(e2)
    heights = ([float((p @ up).min())] if len(p) else []) + (
        [float(np.percentile(c @ up, 1))] if len(c) else [])
    height = min(heights or [0.0])
    width = max(a1 - a0, b1 - b0, 1.0) * 1.3
    cell = nice_step(width)
    size = cell * math.ceil(width / cell)
    centre = (a0 + a1) / 2 * e1 + (b0 + b1) / 2 * e2 + height * up
    x, y, z, w = Rotation.from_matrix(np.stack([e1, e2, up], axis=1)).as_quat()
    return FloorGrid(centre, float(size), cell, np.array([w, x, y, z]))


@dataclass
class Thumbnails:
    """Small JPEGs of node images for the viewers (node -> RGB array), within a byte budget."""

    images: dict[int, NDArray[np.uint8]]
    width: int
    nbytes: int


def node_thumbnails(graph: EmbeddingPoseGraph, budget_bytes: int = THUMBNAIL_BUDGET_BYTES,
                    data_root: str | None = None, jpeg_quality: int = 70) -> Thumbnails:
    """Thumbnails of the nodes' images (those that can be read), as large as `budget_bytes`
    allows for all of them; when even the smallest width does not fit, evenly spaced nodes."""
    import cv2

    def resized(image: NDArray[np.uint8], width: int) -> NDArray[np.uint8]:
        height = max(1, round(image.shape[0] * width / image.shape[1]))
        return np.asarray(cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA), np.uint8)

    n = len(graph)
    full: dict[int, NDArray[np.uint8]] = {}
    with NodeViews(graph, data_root) as views:
        for node in range(n):
            image = views.image_or_none(node)
            if image is not None:
                full[node] = resized(image, THUMBNAIL_WIDTHS[0])
    if not full or budget_bytes <= 0:
        return Thumbnails({}, 0, 0)

    def encoded_size(image: NDArray[np.uint8], width: int) -> int:
        return len(cv2.imencode(".jpg", resized(image, width), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])[1])

    sample = list(full)[:: max(1, len(full) // 20)]
    for width in THUMBNAIL_WIDTHS:
        per_image = float(np.mean([encoded_size(full[i], width) for i in sample])) * 4 / 3
        if per_image * len(full) <= budget_bytes or width == THUMBNAIL_WIDTHS[-1]:
            break
    keep = list(full)
    count = int(budget_bytes // max(per_image, 1.0))
    if count < len(keep):
        keep = [keep[int(i)] for i in np.unique(np.linspace(0, len(keep) - 1, max(count, 1)).astype(int))]
    images = {node: resized(full[node], width) for node in keep}
    return Thumbnails(images, width, int(per_image * len(images)))


def frustum_unit_segments(poses: ArrayLike, intrinsics: Sequence[Intrinsics]) -> NDArray[np.float32]:
    """[N, FRUSTUM_SEGMENTS, 2, 3] frustums of depth 1 (world-rotated, apex at the origin).

    A frustum of depth `s` at the node is `position + s * unit`.
    """
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    k = np.array([[K.fx, K.fy, K.cx, K.cy, K.width, K.height] for K in intrinsics], np.float64).reshape(-1, 6)
    x0, x1 = -k[:, 2] / k[:, 0], (k[:, 4] - k[:, 2]) / k[:, 0]
    y0, y1 = -k[:, 3] / k[:, 1], (k[:, 5] - k[:, 3]) / k[:, 1]
    one = np.ones_like(x0)
    corners = np.stack([np.stack(c, axis=1) for c in
                        ((x0, y0, one), (x1, y0, one), (x1, y1, one), (x0, y1, one))], axis=1)
    tip = np.stack([(x0 + x1) / 2, y0 - 0.25 * (y1 - y0), one], axis=1)
    apex = np.zeros_like(tip)
    ends = [(apex, corners[:, i]) for i in range(4)] + [
        (corners[:, i], corners[:, (i + 1) % 4]) for i in range(4)] + [
        (corners[:, 0], tip), (tip, corners[:, 1])]
    local = np.stack([np.stack(e, axis=1) for e in ends], axis=1)
    return np.einsum("nij,nsej->nsei", T[:, :3, :3], local).astype(np.float32)


def _node_intrinsics(graph: EmbeddingPoseGraph) -> list[Intrinsics]:
    per_sequence = [Intrinsics.from_dict(s["intrinsics"]) if "intrinsics" in s else FALLBACK_INTRINSICS
                    for s in graph.sequences]
    return [per_sequence[int(s)] if per_sequence else FALLBACK_INTRINSICS for s in graph.sequence]


def _arc(centre: NDArray[np.float64], radius: float, yaw: NDArray[np.float64],
         pitch: NDArray[np.float64], up: NDArray[np.float64]) -> NDArray[np.float64]:
    """Consecutive points of a curve on the sphere -> segments [K - 1, 2, 3]."""
    p = centre + radius * direction_from_yaw_pitch(yaw, pitch, up)
    return np.stack([p[:-1], p[1:]], axis=1)


@dataclass
class PartitionSphere:
    """The direction sphere of the grid (paper Fig. 3), drawn at `centre` with `radius`."""

    dtheta_deg: float
    dphi_deg: float
    centre: NDArray[np.float64]
    radius: float
    ring_segments: NDArray[np.float32]
    """[S, 2, 3] boundaries between pitch rings (circles of constant pitch)."""
    cell_segments: NDArray[np.float32]
    """[S, 2, 3] boundaries between yaw cells within rings (meridian arcs)."""
    axis_segments: NDArray[np.float32]
    """[2, 2, 3]: the up axis and the yaw reference direction (yaw 0)."""
    cell_rings: NDArray[np.int64]
    """[C] ring l of each cell."""
    cell_yaws: NDArray[np.int64]
    """[C] yaw cell m of each cell."""
    cell_centres: NDArray[np.float32]
    """[C, 3] central directions of the cells, on the sphere (caps: the poles)."""
    cell_counts: NDArray[np.int64]
    """[C] map nodes whose (l, m) key is this cell."""
    cell_colors: NDArray[np.uint8]
    num_meridians: int
    """Yaw boundary arcs drawn (one per cell of every ring divided in yaw)."""

    @property
    def num_cells(self) -> int:
        return int(self.cell_centres.shape[0])


def partition_sphere(grid: GridConfig, centre: ArrayLike = (0.0, 0.0, 0.0), radius: float = 1.0,
                     keys: ArrayLike | None = None) -> PartitionSphere:
    """The angular partition of `grid` as drawable segments and cell centres.

    `keys` ([N, 5] grid keys) colours each cell by the number of nodes looking into it.
    """
    up = np.asarray(grid.up, dtype=np.float64)
    c = np.asarray(centre, dtype=np.float64)
    angles = AngularPartition(grid.dphi, grid.dtheta)
    turn = np.linspace(0.0, 2 * math.pi, ARC_STEPS_PER_TURN + 1)
    rings = [_arc(c, radius, turn, np.full_like(turn, l * grid.dphi), up)
             for l in range(angles.l_min + 1, angles.l_max + 1)]
    meridians = []
    for l, count in zip(range(angles.l_min, angles.l_max + 1), angles.cells_per_ring.tolist()):
        if count < 2:
            continue
        lo, hi = max(l * grid.dphi, -math.pi / 2), min((l + 1) * grid.dphi, math.pi / 2)
        steps = max(2, math.ceil((hi - lo) / (2 * math.pi) * ARC_STEPS_PER_TURN))
        pitch = np.linspace(lo, hi, steps + 1)
        meridians += [_arc(c, radius, np.full_like(pitch, m * 2 * math.pi / count), pitch, up)
                      for m in range(count)]
    cell_l = np.repeat(np.arange(angles.l_min, angles.l_max + 1), angles.cells_per_ring)
    cell_m = np.concatenate([np.arange(n) for n in angles.cells_per_ring.tolist()])
    yaw, pitch = angles.centre_angles(cell_l, cell_m)
    centres = c + radius * direction_from_yaw_pitch(yaw, pitch, up)
    counts = np.zeros(cell_l.size, np.int64)
    if keys is not None:
        k = np.asarray(keys, dtype=np.int64).reshape(-1, 5)
        offsets = np.concatenate([[0], np.cumsum(angles.cells_per_ring)[:-1]])
        index = offsets[np.clip(k[:, 3], angles.l_min, angles.l_max) - angles.l_min] + k[:, 4]
        counts = np.bincount(index, minlength=cell_l.size)[:cell_l.size]
    colors = np.tile(np.array(EMPTY_CELL_RGB, np.uint8), (cell_l.size, 1))
    if counts.any():
        seen = counts > 0
        colors[seen] = colormap_rgb(counts[seen] / counts.max(), SCORE_COLORMAP, SCORE_RANGE)
    e1, _ = horizontal_basis(up)
    axes = np.array([[c - 1.25 * radius * up, c + 1.25 * radius * up], [c, c + 1.25 * radius * e1]])
    empty = np.zeros((0, 2, 3))
    return PartitionSphere(
        dtheta_deg=grid.dtheta_deg, dphi_deg=grid.dphi_deg, centre=c, radius=float(radius),
        ring_segments=np.concatenate(rings or [empty]).astype(np.float32),
        cell_segments=np.concatenate(meridians or [empty]).astype(np.float32),
        axis_segments=axes.astype(np.float32), cell_rings=cell_l, cell_yaws=cell_m,
        cell_centres=centres.astype(np.float32), cell_counts=counts, cell_colors=colors,
        num_meridians=len(meridians))


def below_ceiling(points: NDArray[np.float32], positions: ArrayLike, up: ArrayLike,
                  margin: float = CEILING_MARGIN_M) -> NDArray[np.float32]:
    """The points no higher (along `up`) than the highest camera plus `margin`: without the
    ceiling (and the top of the walls) the default view looks into the rooms, at the frustums
    and the route, instead of at a closed box."""
    cams = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if not len(cams) or not len(points):
        return points
    u = np.asarray(up, dtype=np.float64)
    return points[points.astype(np.float64) @ u <= float((cams @ u).max()) + margin]


def subsample_points(points: ArrayLike, max_points: int, seed: int = 0) -> NDArray[np.float32]:
    """At most `max_points` finite points, drawn uniformly without replacement (reproducible)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if p.shape[0] > max_points:
        keep = np.random.default_rng(seed).choice(p.shape[0], size=max_points, replace=False)
        p = p[np.sort(keep)]
    return p


def height_colors(points: NDArray[np.float32], up: ArrayLike) -> NDArray[np.uint8]:
    """Colours of points by their height along `up` (2nd to 98th percentile)."""
    if not len(points):
        return np.zeros((0, 3), np.uint8)
    h = points.astype(np.float64) @ np.asarray(up, dtype=np.float64)
    lo, hi = np.percentile(h, [2, 98])
    return colormap_rgb((h - lo) / max(hi - lo, 1e-9), HEIGHT_COLORMAP, HEIGHT_RANGE)


def point_size_for(points: NDArray[np.float32], up: ArrayLike) -> float:
    """Point size (metres) about the spacing of `points` spread over their horizontal extent,
    so a cloud reads as surfaces without merging into a slab."""
    if not len(points):
        return 0.02
    e1, e2 = horizontal_basis(up)
    p = points.astype(np.float64)
    area = max(float(np.ptp(p @ e1)) * float(np.ptp(p @ e2)), 1e-6)
    return float(np.clip(math.sqrt(area / len(points)), 0.005, 0.5))


@dataclass
class Scene3D:
    """Everything the viewers draw, in world coordinates (metres)."""

    up: NDArray[np.float64]
    positions: NDArray[np.float64]
    """[N, 3] node positions (frustum apexes)."""
    frustum_unit: NDArray[np.float32]
    """[N, FRUSTUM_SEGMENTS, 2, 3] frustums of depth 1 around the origin; see `frustums`."""
    frustum_scale: float
    """Default frustum depth in metres."""
    node_colors: NDArray[np.uint8]
    """[N, 3] frustum colours."""
    scores: NDArray[np.float32] | None
    """[N] the score the colours show, or None (grey)."""
    edges: dict[str, NDArray[np.float32]]
    """Edge kind name -> segments [E_k, 2, 3] between node positions."""
    path: list[int] = field(default_factory=list)
    """Nodes of a route, in order (empty: none)."""
    path_segments: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 2, 3), np.float32))
    """[len(path) - 1, 2, 3] between consecutive path nodes."""
    goal: int | None = None
    """Node drawn as the goal (larger frustum, own colour)."""
    start: NDArray[np.float64] | None = None
    """Where the robot starts (3,), or None."""
    points: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    """[M, 3] scene cloud, already subsampled."""
    point_colors: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    point_size: float = 0.02
    """Metres."""
    partition: PartitionSphere | None = None
    floor: FloorGrid | None = None
    thumbnails: Thumbnails | None = None
    color_meaning: str = "time"
    """`score` (the colours show `scores`) or `time` (time along the walk)."""
    score_label: str = "score"
    """What the scores are, for the colour scale (`relevance` for a text query)."""
    title: str = ""
    caption: str = ""
    """One line on what the colours mean (query, score range)."""

    @property
    def num_nodes(self) -> int:
        return int(self.positions.shape[0])

    def frustums(self, scale: float | None = None) -> NDArray[np.float32]:
        """All frustums as segments [N * FRUSTUM_SEGMENTS, 2, 3] at depth `scale` metres."""
        s = self.frustum_scale if scale is None else float(scale)
        seg = self.positions[:, None, None, :].astype(np.float32) + np.float32(s) * self.frustum_unit
        return seg.reshape(-1, 2, 3)

    def frustum_colors(self, node_colors: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
        """Colours [N * FRUSTUM_SEGMENTS, 2, 3] of `frustums` (each node's colour)."""
        c = self.node_colors if node_colors is None else node_colors
        return np.repeat(c[:, None, None, :], FRUSTUM_SEGMENTS, axis=1).repeat(2, axis=2).reshape(-1, 2, 3)

    def bounds(self, partition: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Axis-aligned box around the map: nodes, start and the cloud's bulk (1st to 99th
        percentile, so stray points do not shrink the map); with `partition`, the sphere too."""
        parts = [self.positions.reshape(-1, 3)]
        if len(self.points) >= 100:
            parts.append(np.percentile(self.points.astype(np.float64), [1, 99], axis=0))
        elif len(self.points):
            parts.append(self.points.astype(np.float64))
        if partition and self.partition is not None:
            c, r = self.partition.centre, self.partition.radius
            parts += [np.stack([c - 1.25 * r, c + 1.25 * r])]
        if self.start is not None:
            parts.append(self.start.reshape(1, 3))
        allp = np.concatenate([p for p in parts if len(p)] or [np.zeros((1, 3))])
        return allp.min(axis=0), allp.max(axis=0)

    def camera_view(self, fov_deg: float = VIEW_FOV_DEG) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(eye, target) of an oblique overview that fits the map's bounding sphere in a view
        of `fov_deg`: from above one side, looking down about 40 degrees at the middle."""
        lo, hi = self.bounds()
        target = (lo + hi) / 2
        radius = max(float(np.linalg.norm(hi - lo)) / 2, 0.5)
        distance = 1.05 * radius / math.sin(math.radians(fov_deg) / 2)
        e1, e2 = horizontal_basis(self.up)
        direction = 0.65 * self.up - 0.25 * e1 - 0.72 * e2
        return target + distance * direction / np.linalg.norm(direction), target


def _segments_between(positions: NDArray[np.float64], pairs: NDArray[np.int64]) -> NDArray[np.float32]:
    if not len(pairs):
        return np.zeros((0, 2, 3), np.float32)
    return positions[pairs].astype(np.float32)


def build_scene(graph: EmbeddingPoseGraph, scores: ArrayLike | None = None, path: Sequence[int] = (),
                goal: int | None = None, start: ArrayLike | None = None,
                points: ArrayLike | None = None, max_points: int = DEFAULT_MAX_POINTS,
                frustum_scale: float | None = None, partition: bool = False, title: str = "",
                caption: str = "", seed: int = 0, thumbnails: bool = False,
                thumbnail_budget: int = THUMBNAIL_BUDGET_BYTES, data_root: str | None = None,
                clip_ceiling: bool = True, score_label: str = "score") -> Scene3D:
    """The scene of `graph`: frustums coloured by `scores` ([N], e.g. a text query's relevance,
    named `score_label` in the colour scale;
    without them by time along the walk), edges, `path` (node indices, e.g. a navigation route)
    ending at `goal`, the robot's `start` position, `points` (default: the map's stored
    `scene_points`, if any), a floor grid, with `thumbnails` the node images (within
    `thumbnail_budget` bytes) and with `partition` the angular partition diagram. The cloud is
    cut above the highest camera unless `clip_ceiling` is False (`below_ceiling`)."""
    n = len(graph)
    up = np.asarray(graph.grid.up, dtype=np.float64)
    positions = np.asarray(graph.positions, dtype=np.float64)
    score_array = None
    if scores is not None:
        score_array = np.asarray(scores, dtype=np.float32).reshape(-1)
        if score_array.shape[0] != n:
            raise ValueError(f"{score_array.shape[0]} scores for {n} nodes")
    path = [int(p) for p in path]
    if any(not 0 <= p < n for p in path) or (goal is not None and not 0 <= goal < n):
        raise ValueError("path or goal refers to a node the map does not have")
    edges = {name: _segments_between(positions, np.asarray(graph.edges, np.int64)[graph.edge_kind == kind])
             for kind, name in EDGE_KINDS.items()}
    pairs = np.array([path[:-1], path[1:]], dtype=np.int64).T.reshape(-1, 2)
    if points is None:
        points = graph.extras.get("scene_points")  # epg.graph.scene.SCENE_POINTS_KEY
    cloud = np.asarray(points if points is not None else np.zeros((0, 3)), np.float32).reshape(-1, 3)
    if clip_ceiling:
        cloud = below_ceiling(cloud, positions, up)
    cloud = subsample_points(cloud, max_points, seed)
    node_lo = positions.min(axis=0) if n else np.zeros(3)
    node_hi = positions.max(axis=0) if n else np.zeros(3)
    lo = np.minimum(node_lo, cloud.min(axis=0)) if len(cloud) else node_lo
    hi = np.maximum(node_hi, cloud.max(axis=0)) if len(cloud) else node_hi
    extent = float(np.max(hi - lo)) if n or len(cloud) else 1.0
    sphere = None
    if partition:
        e1, _ = horizontal_basis(up)
        radius = max(0.18 * extent, graph.grid.dl)
        side = float((hi - lo) @ np.abs(e1)) / 2
        centre = (lo + hi) / 2 + (side + 1.6 * radius) * e1
        sphere = partition_sphere(graph.grid, centre, radius, graph.keys)
    return Scene3D(
        up=up, positions=positions, frustum_unit=frustum_unit_segments(graph.poses, _node_intrinsics(graph)),
        frustum_scale=float(frustum_scale) if frustum_scale else 0.5 * graph.grid.dl,
        node_colors=score_colors(score_array, n) if score_array is not None else time_colors(graph),
        scores=score_array, color_meaning="score" if score_array is not None else "time",
        score_label=score_label,
        edges=edges, path=path,
        path_segments=_segments_between(positions, pairs), goal=goal,
        start=None if start is None else np.asarray(start, dtype=np.float64).reshape(3),
        points=cloud, point_colors=height_colors(cloud, up),
        point_size=point_size_for(cloud, up), partition=sphere,
        floor=floor_grid(positions, cloud, up) if n or len(cloud) else None,
        thumbnails=node_thumbnails(graph, thumbnail_budget, data_root) if thumbnails else None,
        title=title or f"EPG: {n} nodes", caption=caption)


def text_scores(search: MapSearch, text: str) -> NDArray[np.float32]:
    """The relevance of every node to `text` ([N] in [0, 1], the encoder's `RelevanceRecipe`:
    the same scale for every query and map, found from 0.5), not the raw cosine."""
    cosines = search.text_scores(text)
    return search.relevance(range(len(cosines)), cosines.tolist())
