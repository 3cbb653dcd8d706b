"""View redundancy of a map (paper Sec. V-B, eq. 5, Table I).

Each node sees a set of scene points (`epg.geometry.visibility`). The overlap of two nodes is
the IoU of their point sets, and
`R_o = 1/N_p * sum_v1 sum_{v2 != v1} [O(v1, v2) > o / 100]`. The sets form a sparse boolean
matrix (nodes x points); all intersections are one sparse product.

Table I sizes are `N_p * 2560` bytes ((768 + 512) fp16 values per node) in MiB (what the
paper's "MB" are: 2610 nodes -> 6.4).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import sparse

from epg.data.cloudfile import load_scene_cloud
from epg.data.detect import open_sequence
from epg.data.fusion import depth_intrinsics
from epg.data.options import ReaderOptions
from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.grid import GridConfig
from epg.geometry.points import SceneCloud
from epg.geometry.visibility import (
    PointBlocks,
    VisibilityConfig,
    overlap_matrix,
    point_spacing,
    visibility_matrix,
)
from epg.mapping.builder import BuildConfig, SequenceInput, inputs_scene_cloud, inputs_up, plan_nodes

PAPER_BYTES_PER_NODE = (768 + 512) * 2
"""Embedding bytes per node in the paper's Table I (OpenCLIP 768 + PCA-VLAD 512, fp16)."""
PAPER_SETTINGS: tuple[tuple[float, float, float], ...] = (
    (0.2, 30.0, 30.0), (0.4, 30.0, 30.0), (0.8, 30.0, 30.0), (0.8, 60.0, 60.0))
"""The indoor (ScanNet) rows of Table I: (dl metres, dtheta degrees, dphi degrees)."""
MIB = float(1 << 20)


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
    grid_up = inputs_up(inputs, up)[0]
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
    from epg.io.atomic import atomic_output
    from epg.io.images import PLOT_SUFFIXES

    try:
        with atomic_output(path, suffixes=PLOT_SUFFIXES) as tmp:
            fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".").lower())
    finally:
        plt.close(fig)
    return path


def main(datasets: Sequence[str | Path], settings: Sequence[tuple[float, float, float]] = PAPER_SETTINGS,
         frames: slice | None = None, cloud: str | Path | None = None, voxel: float = 0.05,
         config: VisibilityConfig = VisibilityConfig(), use_depth: bool = False,
         plot: str | Path | None = None, reader_options: ReaderOptions | None = None,
         ) -> tuple[list[SweepRow], SceneCloud]:
    """Table I for one map of the datasets (offsets not applied): the sweep rows and the scene
    cloud they were measured on (`cloud` file, else each dataset's mesh or fused depth)."""
    inputs = [SequenceInput(open_sequence(p, reader_options=reader_options), name=Path(p).name,
                            frames=frames) for p in datasets]
    scene = load_scene_cloud(cloud, voxel) if cloud else inputs_scene_cloud(inputs, voxel)
    rows = redundancy_sweep(inputs, scene, settings, config=config, use_depth=use_depth)
    if plot:
        plot_sweep(rows, plot)
    return rows, scene
