"""Graph assembly: the one place that turns chosen node frames into an `EmbeddingPoseGraph`.

The offline build, the live (online) build and merging all end here, so a map's keys, centering
scores, edges and provenance are computed the same way whichever way its nodes were chosen.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

import epg
from epg.geometry.grid import Grid, GridConfig
from epg.graph.edges import build_edges
from epg.graph.epg import EmbeddingPoseGraph


def assemble_graph(grid: GridConfig, poses: ArrayLike, timestamps: ArrayLike, frame_index: ArrayLike,
                   sequence: ArrayLike, arc_length: ArrayLike, frame_paths: Sequence[str],
                   embeddings: Mapping[str, ArrayLike], encoders: Mapping[str, dict[str, Any]],
                   encoder_state: Mapping[str, dict[str, NDArray[Any]]],
                   sequences: Sequence[dict[str, Any]], build: dict[str, Any], edge_angle_deg: float,
                   extras: Mapping[str, NDArray[Any]] | None = None) -> EmbeddingPoseGraph:
    """A map of N nodes in time order within each sequence.

    Grid keys and centering scores are computed from the poses on `grid`; edges join
    consecutive nodes of a sequence (length: `arc_length` travelled between them) and nodes in
    touching cells whose directions differ by at most `edge_angle_deg`.
    """
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    cells = Grid(grid)
    keys = cells.pose_keys(P)
    seq = np.asarray(sequence, dtype=np.int16)
    times = np.asarray(timestamps, dtype=np.float64)
    edges, kind, length = build_edges(seq, times, np.asarray(arc_length, dtype=np.float64), keys,
                                      P[:, :3, 3], P[:, :3, 2], edge_angle_deg)
    return EmbeddingPoseGraph(
        grid=grid, poses=P, keys=keys.astype(np.int32), timestamps=times,
        frame_index=np.asarray(frame_index, dtype=np.int32), sequence=seq,
        scores=cells.centering_scores(P[:, :3, 3], P[:, :3, 2], keys).astype(np.float32),
        frame_paths=list(frame_paths),
        embeddings={m: np.asarray(e, dtype=np.float16) for m, e in embeddings.items()},
        encoders=dict(encoders), encoder_state={m: s for m, s in encoder_state.items() if s},
        edges=edges, edge_kind=kind, edge_length=length, sequences=list(sequences), build=build,
        extras=dict(extras or {}), software=f"epg {epg.__version__}")
