"""View redundancy of a map (paper Sec. V-B, eq. 5, Table I).

Each node sees a set of scene points: the points that project inside its image, in front of
the camera and within `max_range`, and that are not occluded. Occlusion is tested against a
coarse z-buffer of the cloud itself rendered from the node: cells of about the size a point
spacing covers at `reference_depth` (6 px for a 2 cm cloud at fx 585, 15 px for 5 cm) hold the
nearest depth, and a point is visible when its depth is at most the cell's + `tolerance` +
`relative_tolerance` * depth. With the node's own depth image (`depths=`), the point must
instead lie within that tolerance of the measured depth. On RedKitchen the two agree on the
overlaps within about 0.02 IoU on average (z-buffer R_50 / R_25 up to ~20 % higher).

The overlap of two nodes is the IoU of their point sets, and
`R_o = 1/N_p * sum_v1 sum_{v2 != v1} [O(v1, v2) > o / 100]`. The sets form a sparse boolean
matrix (nodes x points); all intersections are one sparse product.

Table I sizes are `N_p * 2560` bytes ((768 + 512) fp16 values per node) in MiB (what the
paper's "MB" are: 2610 nodes -> 6.4).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import sparse
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree

from epg.data.frame import Intrinsics
from epg.errors import EpgError
from epg.geometry.cloud import (
    SceneCloud,
    depth_intrinsics,
    key_centres,
    merge_clouds,
    project,
    scene_cloud_for,
    voxel_keys,
)
from epg.mapping.builder import BuildConfig, SequenceInput, plan_nodes
from epg.mapping.grid import GridConfig

PAPER_BYTES_PER_NODE = (768 + 512) * 2
"""Embedding bytes per node in the paper's Table I (OpenCLIP 768 + PCA-VLAD 512, fp16)."""
PAPER_SETTINGS: tuple[tuple[float, float, float], ...] = (
    (0.2, 30.0, 30.0), (0.4, 30.0, 30.0), (0.8, 30.0, 30.0), (0.8, 60.0, 60.0))
"""The indoor (ScanNet) rows of Table I: (dl metres, dtheta degrees, dphi degrees)."""
MIB = float(1 << 20)


@dataclass(frozen=True)
class VisibilityConfig:
    """How a node's visible point set is decided (see the module docstring)."""

    max_range: float = 10.0
    """Points farther than this from the camera (metres, along the view axis) are not seen."""
    near: float = 0.05
    zbuffer_cell: int | None = None
    """Z-buffer cell size in image pixels; default: the point spacing seen at
    `reference_depth`, so a surface there fills its cells without gaps."""
    reference_depth: float = 2.0
    splat: int = 0
    """Radius (cells) of a minimum filter over the z-buffer that closes remaining gaps."""
    tolerance: float = 0.05
    relative_tolerance: float = 0.03

    def cell_pixels(self, intrinsics: Intrinsics, spacing: float | None) -> int:
        """The z-buffer cell size for a cloud whose points are `spacing` metres apart."""
        if self.zbuffer_cell is not None:
            return max(1, int(self.zbuffer_cell))
        if spacing is None:
            return 8
        focal = min(intrinsics.fx, intrinsics.fy)
        return int(np.clip(round(focal * spacing / self.reference_depth), 2, 32))


def point_spacing(points: ArrayLike, sample: int = 2000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (on a random sample)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    probe = p[rng.choice(p.shape[0], min(sample, p.shape[0]), replace=False)]
    dist, _ = cKDTree(p).query(probe, k=2)
    return float(np.median(dist[:, 1]))


class PointBlocks:
    """Points bucketed in cubic blocks, so a view only projects the blocks within its range."""

    def __init__(self, points: ArrayLike, block: float) -> None:
        self.points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        self.block = float(block)
        keys, inverse = np.unique(voxel_keys(self.points, block), return_inverse=True)
        self.order = np.argsort(inverse, kind="stable")
        counts = np.bincount(inverse, minlength=keys.size)
        self.starts = np.concatenate(([0], np.cumsum(counts)))
        self.centres = key_centres(keys, block)
        self.tree = cKDTree(self.centres) if keys.size else None

    def near(self, position: NDArray[np.float64], direction: NDArray[np.float64],
             radius: float) -> NDArray[np.int64]:
        """Indices of points in blocks within `radius` of `position`, not behind the camera."""
        if self.tree is None:
            return np.zeros(0, np.int64)
        half = self.block * math.sqrt(3) / 2
        blocks = np.asarray(self.tree.query_ball_point(position, radius + half), dtype=np.int64)
        if not blocks.size:
            return blocks
        blocks = blocks[(self.centres[blocks] - position) @ direction > -half]
        lengths = self.starts[blocks + 1] - self.starts[blocks]
        offsets = np.repeat(self.starts[blocks] - np.cumsum(lengths) + lengths, lengths)
        return self.order[np.arange(int(lengths.sum())) + offsets]


def _in_view(points: NDArray[np.float64], pose: NDArray[np.float64], intr: Intrinsics,
             config: VisibilityConfig) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                                NDArray[np.float64]]:
    uv, z = project(points, intr, pose)
    inside = ((z > config.near) & (z <= config.max_range) & (uv[:, 0] >= 0)
              & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height))
    keep = np.flatnonzero(inside)
    return keep, uv[keep], z[keep]


def visible_points(points: ArrayLike, pose: ArrayLike, intrinsics: Intrinsics,
                   config: VisibilityConfig = VisibilityConfig(),
                   depth: NDArray[np.float32] | None = None,
                   depth_camera: Intrinsics | None = None,
                   spacing: float | None = None) -> NDArray[np.int64]:
    """Sorted indices of the `points` [M, 3] (world) that a camera at `pose` sees.

    Occlusion: the cloud's own z-buffer (cells sized from the point `spacing`, metres), or
    the measured `depth` image (metres, NaN invalid; `depth_camera` its intrinsics, default
    `intrinsics` scaled to its size) when given.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(pose, dtype=np.float64)
    keep, uv, z = _in_view(p, T, intrinsics, config)
    tol = config.tolerance + config.relative_tolerance * z
    if depth is not None:
        cam = depth_camera or (intrinsics if (intrinsics.width, intrinsics.height)
                               == (depth.shape[1], depth.shape[0])
                               else intrinsics.scaled(depth.shape[1], depth.shape[0]))
        duv, dz = project(p[keep], cam, T)
        col = np.clip(np.floor(duv[:, 0]).astype(np.int64), 0, depth.shape[1] - 1)
        row = np.clip(np.floor(duv[:, 1]).astype(np.int64), 0, depth.shape[0] - 1)
        measured = depth[row, col]
        with np.errstate(invalid="ignore"):
            ok = np.abs(dz - measured) <= tol
        return keep[ok]
    cell = config.cell_pixels(intrinsics, spacing)
    width = -(-intrinsics.width // cell)
    height = -(-intrinsics.height // cell)
    flat = (uv[:, 1] // cell).astype(np.int64) * width + (uv[:, 0] // cell).astype(np.int64)
    zbuf = np.full(width * height, np.inf)
    np.minimum.at(zbuf, flat, z)
    if config.splat > 0:
        zbuf = minimum_filter(zbuf.reshape(height, width), size=2 * config.splat + 1,
                              mode="nearest").reshape(-1)
    return keep[z <= zbuf[flat] + tol]


def visibility_matrix(points: ArrayLike, poses: ArrayLike,
                      intrinsics: Intrinsics | Sequence[Intrinsics],
                      config: VisibilityConfig = VisibilityConfig(),
                      depths: Sequence[NDArray[np.float32] | None] | None = None,
                      depth_cameras: Sequence[Intrinsics | None] | None = None,
                      blocks: PointBlocks | None = None,
                      spacing: float | None = None) -> sparse.csr_matrix:
    """Sparse boolean [N, M]: which of the M points each of the N poses sees.

    `depths` (one depth image or None per pose) switch occlusion to the measured depth;
    `depth_cameras` are their intrinsics (default: the pose's, scaled to the image size).
    `spacing` (metres between points; the cloud's voxel) defaults to `point_spacing`.
    """
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    n = T.shape[0]
    intr = [intrinsics] * n if isinstance(intrinsics, Intrinsics) else list(intrinsics)
    if len(intr) != n:
        raise ValueError(f"{len(intr)} intrinsics for {n} poses")
    index = blocks or PointBlocks(points, max(config.max_range / 4, 0.5))
    if spacing is None and config.zbuffer_cell is None:
        spacing = point_spacing(index.points)
    rows: list[NDArray[np.int64]] = []
    for k in range(n):
        position, direction = T[k, :3, 3], T[k, :3, 2]
        candidates = index.near(position, direction, config.max_range
                                * math.hypot(1.0, _half_diagonal_slope(intr[k])))
        depth = None if depths is None else depths[k]
        camera = None if depth_cameras is None else depth_cameras[k]
        seen = visible_points(index.points[candidates], T[k], intr[k], config, depth, camera,
                              spacing)
        rows.append(np.sort(candidates[seen]))
    indptr = np.concatenate(([0], np.cumsum([r.size for r in rows]))).astype(np.int64)
    indices = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    data = np.ones(indices.size, dtype=bool)
    return sparse.csr_matrix((data, indices, indptr), shape=(n, index.points.shape[0]))


def _half_diagonal_slope(intr: Intrinsics) -> float:
    """tan of the angle between the optical axis and the image corner farthest from it."""
    dx = max(intr.cx, intr.width - intr.cx) / intr.fx
    dy = max(intr.cy, intr.height - intr.cy) / intr.fy
    return math.hypot(dx, dy)


def overlap_matrix(visibility: sparse.spmatrix, chunk: int = 1024) -> sparse.csr_matrix:
    """IoU of the visible point sets of every pair of views, sparse [N, N], zero diagonal."""
    V = sparse.csr_matrix(visibility, dtype=np.int32)
    n = V.shape[0]
    sizes = np.asarray(V.sum(axis=1)).reshape(-1).astype(np.float64)
    Vt = V.T.tocsc()
    parts = []
    for a in range(0, max(n, 1), chunk):
        inter = (V[a:a + chunk] @ Vt).tocoo()
        rows = inter.row + a
        keep = rows != inter.col
        rows, cols, counts = rows[keep], inter.col[keep], inter.data[keep].astype(np.float64)
        iou = counts / (sizes[rows] + sizes[cols] - counts)
        parts.append((rows, cols, iou.astype(np.float32)))
    if not parts:
        return sparse.csr_matrix((n, n), dtype=np.float32)
    rows, cols, iou = (np.concatenate(x) for x in zip(*parts))
    return sparse.csr_matrix((iou, (rows, cols)), shape=(n, n))


def redundancy_index(overlaps: sparse.spmatrix | NDArray[np.floating[Any]], o: float) -> float:
    """`R_o` (paper eq. 5): mean over views of the number of other views with IoU > o / 100."""
    n = overlaps.shape[0]
    if n == 0:
        return 0.0
    threshold = o / 100.0
    if sparse.issparse(overlaps):
        M = sparse.coo_matrix(overlaps)
        count = int(np.count_nonzero((M.data > threshold) & (M.row != M.col)))
    else:
        dense = np.asarray(overlaps) > threshold
        count = int(dense.sum() - np.trace(dense))
    return count / n


def graph_overlaps(graph: Any, cloud: SceneCloud,
                   config: VisibilityConfig = VisibilityConfig()) -> sparse.csr_matrix:
    """IoU of the visible point sets of all nodes of a map (`EmbeddingPoseGraph`)."""
    V = visibility_matrix(cloud.points, graph.poses, [graph.intrinsics(n) for n in range(len(graph))],
                          config, spacing=cloud.voxel)
    return overlap_matrix(V)


def inputs_scene_cloud(inputs: Sequence[SequenceInput], voxel: float = 0.05,
                       **fuse: Any) -> SceneCloud:
    """One scene cloud of a map's inputs (each sequence's mesh or fused depth, at its offset)."""
    clouds = [scene_cloud_for(item.sequence, voxel=voxel, offset=item.offset, frames=item.frames,
                              **fuse) for item in inputs]
    return clouds[0] if len(clouds) == 1 else merge_clouds(clouds, voxel)


@dataclass
class SweepRow:
    """One row of Table I."""

    dl: float
    dtheta_deg: float
    dphi_deg: float
    nodes: int
    size_bytes: int
    """`nodes * bytes_per_node` (the paper's 2560 by default)."""
    encoder_size_bytes: int | None
    """`nodes * ` the chosen encoders' bytes per node, when given."""
    r: dict[float, float]
    """o -> R_o."""
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"r": {str(k): v for k, v in self.r.items()}}


def _resolve_up(inputs: Sequence[SequenceInput], up: ArrayLike | None) -> tuple[float, float, float]:
    if up is not None:
        return tuple(float(v) for v in np.asarray(up).reshape(3))  # type: ignore[return-value]
    for item in inputs:
        if item.sequence.up is not None:
            return tuple(float(v) for v in item.sequence.up)  # type: ignore[return-value]
    return (0.0, 0.0, 1.0)


def redundancy_sweep(inputs: Sequence[SequenceInput], cloud: SceneCloud,
                     settings: Sequence[tuple[float, float, float]] = PAPER_SETTINGS,
                     base: BuildConfig | None = None, up: ArrayLike | None = None,
                     levels: Sequence[float] = (50, 25),
                     bytes_per_node: int = PAPER_BYTES_PER_NODE,
                     encoder_bytes_per_node: int | None = None,
                     config: VisibilityConfig = VisibilityConfig(),
                     use_depth: bool = False) -> list[SweepRow]:
    """Plan the nodes for each (dl, dtheta_deg, dphi_deg) and measure N_p, size and R_o.

    Only the pose pass runs (no encoder); `base` gives the revisit rule and policy. `cloud`
    must be in the map's world frame (the inputs' offsets applied, e.g.
    `inputs_scene_cloud`). `up` defaults to the first sequence's. With `use_depth`, occlusion
    is tested against each node's depth image.
    """
    base = base or BuildConfig()
    grid_up = _resolve_up(inputs, up)
    blocks = PointBlocks(cloud.points, max(config.max_range / 4, 0.5))
    spacing = cloud.voxel if cloud.voxel is not None else point_spacing(cloud.points)
    rows = []
    for dl, dtheta, dphi in settings:
        start = time.perf_counter()
        plan = plan_nodes(inputs, BuildConfig(
            grid=GridConfig(float(dl), float(dtheta), float(dphi), grid_up),
            min_revisit_s=base.min_revisit_s, policy=base.policy))
        intr = [inputs[int(s)].sequence.intrinsics for s in plan.sequence]
        depths: list[NDArray[np.float32] | None] | None = None
        cameras: list[Intrinsics | None] | None = None
        if use_depth:
            depths, cameras = [], []
            for s, i in zip(plan.sequence, plan.frame_index):
                frame = inputs[int(s)].sequence.frame(int(i))
                depth = frame.depth()
                depths.append(depth)
                cameras.append(None if depth is None else depth_intrinsics(frame, depth.shape))
        V = visibility_matrix(cloud.points, plan.poses, intr, config, depths, cameras, blocks,
                              spacing)
        overlaps = overlap_matrix(V)
        n = int(plan.poses.shape[0])
        rows.append(SweepRow(
            dl=float(dl), dtheta_deg=float(dtheta), dphi_deg=float(dphi), nodes=n,
            size_bytes=n * bytes_per_node,
            encoder_size_bytes=None if encoder_bytes_per_node is None else n * encoder_bytes_per_node,
            r={float(o): redundancy_index(overlaps, o) for o in levels},
            seconds=time.perf_counter() - start))
    return rows


def _angle(deg: float) -> str:
    k = 180.0 / deg
    return f"π/{round(k)}" if abs(k - round(k)) < 1e-9 and round(k) > 1 else (
        "π" if abs(deg - 180) < 1e-9 else f"{deg:g}°")


def table_markdown(rows: Sequence[SweepRow], title: str = "") -> str:
    """Table I layout: (dl, dθ, dφ) | N_p | Size | R_50 | R_25 (and the encoders' size)."""
    levels = list(rows[0].r) if rows else [50.0, 25.0]
    extra = rows and rows[0].encoder_size_bytes is not None
    head = ["(dl, dθ, dφ)", "N_p", "Size (MiB)"] + (["Encoders (MiB)"] if extra else []) + [
        f"R_{o:g}" for o in levels]
    lines = ([f"**{title}**", ""] if title else []) + [
        "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [f"({row.dl:g}, {_angle(row.dtheta_deg)}, {_angle(row.dphi_deg)})", str(row.nodes),
                 f"{row.size_bytes / MIB:.2f}"]
        if extra:
            cells.append(f"{(row.encoder_size_bytes or 0) / MIB:.2f}")
        cells += [f"{row.r[o]:.2f}" for o in levels]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_sweep(rows: Sequence[SweepRow], path: str | Path, title: str = "") -> Path:
    """PNG: map size and R_o against dl, one line per angular cell size."""
    try:
        import matplotlib
    except ImportError:
        raise EpgError("plots need matplotlib: pip install 'epg[viz]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, (ax_size, ax_r) = plt.subplots(1, 2, figsize=(10, 4))
    angular = sorted({(r.dtheta_deg, r.dphi_deg) for r in rows})
    levels = list(rows[0].r) if rows else []
    for dtheta, dphi in angular:
        group = sorted((r for r in rows if (r.dtheta_deg, r.dphi_deg) == (dtheta, dphi)),
                       key=lambda r: r.dl)
        dl = [r.dl for r in group]
        label = f"dθ {_angle(dtheta)}, dφ {_angle(dphi)}"
        ax_size.plot(dl, [r.size_bytes / MIB for r in group], "o-", label=label)
        for o, style in zip(levels, ("o-", "s--", "^:", "d-.")):
            ax_r.plot(dl, [r.r[o] for r in group], style, label=f"R_{o:g}, {label}")
    ax_size.set_xlabel("dl (m)")
    ax_size.set_ylabel("embedding size (MiB)")
    ax_r.set_xlabel("dl (m)")
    ax_r.set_ylabel("redundancy index R_o")
    for ax in (ax_size, ax_r):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _setting(text: str) -> tuple[float, float, float]:
    try:
        dl, dtheta, dphi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DL,DTHETA_DEG,DPHI_DEG, got '{text}'") from None
    return dl, dtheta, dphi


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options of `epg eval redundancy` (also `python -m epg.eval.redundancy`)."""
    from epg.cli.args import existing_path, frame_range, output_path

    parser.add_argument("datasets", nargs="+", type=existing_path, metavar="DATASET")
    parser.add_argument("--setting", type=_setting, action="append", metavar="DL,DTHETA,DPHI",
                        help="grid cell sizes (metres, degrees, degrees); repeat; "
                             "default: the paper's four indoor rows")
    parser.add_argument("--frames", type=frame_range, metavar="A:B")
    parser.add_argument("--cloud", type=existing_path, metavar="CLOUD.ply|.npz",
                        help="scene cloud (default: the dataset mesh, else fused from depth)")
    parser.add_argument("--voxel", type=float, default=0.05,
                        help="voxel of the scene cloud used for visibility (0.05 m)")
    parser.add_argument("--max-range", type=float, default=VisibilityConfig.max_range)
    parser.add_argument("--use-depth", action="store_true",
                        help="occlusion against each node's depth image instead of a z-buffer")
    parser.add_argument("--plot", type=output_path, metavar="PNG")
    parser.add_argument("--json", action="store_true", help="machine-readable rows")
    return parser


def run(args: argparse.Namespace) -> int:
    """Print Table I for the datasets (one map of all of them, offsets not applied)."""
    from epg.cli.args import print_json
    from epg.data.detect import open_sequence
    from epg.geometry.cloud import load_scene_cloud

    inputs = [SequenceInput(open_sequence(p), name=Path(p).name, frames=args.frames)
              for p in args.datasets]
    cloud = (load_scene_cloud(args.cloud, args.voxel) if args.cloud
             else inputs_scene_cloud(inputs, args.voxel))
    print(f"scene cloud: {cloud.describe()}", file=sys.stderr)
    config = VisibilityConfig(max_range=args.max_range)
    rows = redundancy_sweep(inputs, cloud, args.setting or PAPER_SETTINGS, config=config,
                            use_depth=args.use_depth)
    if args.json:
        print_json([r.to_dict() for r in rows])
    else:
        print(table_markdown(rows, ", ".join(i.name for i in inputs)))
    if args.plot:
        plot_sweep(rows, args.plot)
        print(f"plot: {args.plot}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m epg.eval.redundancy DATASET...`: Table I for one map of the datasets."""
    parser = add_arguments(argparse.ArgumentParser(prog="epg eval redundancy",
                                                   description=__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    try:
        return run(args)
    except EpgError as exc:
        print(f"epg eval redundancy: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
