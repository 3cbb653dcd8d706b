"""Top-down plot of a map: nodes with their viewing directions, edges, a path and its goal."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.geometry.poses import horizontal_basis
from epg.graph.epg import EDGE_TRAVERSAL, EmbeddingPoseGraph
from epg.io.atomic import atomic_output
from epg.io.images import PLOT_SUFFIXES


def horizontal(graph: EmbeddingPoseGraph, points: ArrayLike) -> NDArray[np.float64]:
    """World points [N, 3] -> 2-D coordinates on the horizontal plane of the map's up vector."""
    e1, e2 = horizontal_basis(graph.grid.up)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.stack([p @ e1, p @ e2], axis=1)


def plot_topdown(graph: EmbeddingPoseGraph, path: str | Path, route: Sequence[int] = (),
                 goal: int | None = None, start_position: ArrayLike | None = None,
                 scores: ArrayLike | None = None, title: str = "") -> Path:
    """Save a PNG of the map seen from above (matplotlib, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy = horizontal(graph, graph.positions)
    d = horizontal(graph, graph.directions)
    extent = np.ptp(xy, axis=0) + 1.0 if len(xy) else np.ones(2)
    width = 9.0
    height = float(np.clip(width * extent[1] / extent[0], 3.0, 9.0))
    fig, ax = plt.subplots(figsize=(width, height + 0.8), dpi=100)
    for (a, b), kind in zip(graph.edges, graph.edge_kind):
        ax.plot(*xy[[a, b]].T, color="#9ecae1" if kind == EDGE_TRAVERSAL else "#e0e0e0",
                lw=0.8 if kind == EDGE_TRAVERSAL else 0.5, zorder=1)
    arrows: dict[str, Any] = {"angles": "xy", "scale_units": "xy",
                              "scale": 1 / max(0.25, graph.grid.dl * 0.6), "width": 0.003, "zorder": 2}
    if scores is None:
        ax.quiver(xy[:, 0], xy[:, 1], d[:, 0], d[:, 1], color="#3182bd", **arrows)
    else:
        ax.quiver(xy[:, 0], xy[:, 1], d[:, 0], d[:, 1], np.asarray(scores), cmap="viridis", **arrows)
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c="#08519c", zorder=3)
    if len(route):
        r = xy[list(route)]
        ax.plot(r[:, 0], r[:, 1], color="#e6550d", lw=2.5, zorder=4, label="path")
    if start_position is not None:
        sx, sy = horizontal(graph, start_position)[0]
        ax.scatter(sx, sy, marker="o", s=120, facecolor="none", edgecolor="#31a354", lw=2.5, zorder=5,
                   label="start")
    if goal is not None:
        ax.scatter(xy[goal, 0], xy[goal, 1], marker="*", s=320, c="#de2d26", zorder=6, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("horizontal axis 1 (m)")
    ax.set_ylabel("horizontal axis 2 (m)")
    ax.set_title(title or f"{len(graph)} nodes")
    if len(route) or goal is not None:
        # beside the axes, never over a node: loc="best" scored every edge and arrow, 3 s of
        # the demo's CPU (docs/design.md section 23)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    out = Path(path)
    try:
        with atomic_output(out, suffixes=PLOT_SUFFIXES) as tmp:
            fig.savefig(tmp, format=out.suffix.lstrip(".").lower())
    finally:
        plt.close(fig)
    return out
