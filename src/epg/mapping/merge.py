"""Merge two maps built with the same grid and the same fitted encoders into one."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.errors import MapFileError
from epg.geometry.grid import Grid
from epg.geometry.poses import translation
from epg.graph.edges import build_edges
from epg.graph.epg import EDGE_TRAVERSAL, EmbeddingPoseGraph
from epg.mapping.sampler import POLICIES, Policy


def check_compatible(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph) -> None:
    """Raise MapFileError unless both maps share grid, encoders and fitted encoder state."""
    if a.grid != b.grid:
        raise MapFileError(f"maps use different grids ({a.grid} vs {b.grid})")
    if set(a.encoders) != set(b.encoders):
        raise MapFileError(f"maps carry different embeddings ({sorted(a.encoders)} vs "
                           f"{sorted(b.encoders)})")
    for modality in a.encoders:
        da, db = a.encoders[modality], b.encoders[modality]
        if (da["name"], da.get("config"), da["dim"]) != (db["name"], db.get("config"), db["dim"]):
            raise MapFileError(f"{modality} encoders differ ({da['name']} {da.get('config')} vs "
                               f"{db['name']} {db.get('config')})")
        sa, sb = a.encoder_state.get(modality, {}), b.encoder_state.get(modality, {})
        if set(sa) != set(sb) or any(not np.array_equal(sa[k], sb[k]) for k in sa):
            raise MapFileError(
                f"{modality} encoder '{da['name']}' was fitted separately for each map "
                "(different vocabulary/PCA), so their embeddings are not comparable; build "
                "both with the same --vocab or as one multi-sequence build")


def arc_lengths(graph: EmbeddingPoseGraph) -> NDArray[np.float64]:
    """Distance travelled from its sequence's first node to each node, from traversal edges."""
    arc = np.zeros(len(graph))
    trav = graph.edge_kind == EDGE_TRAVERSAL
    length = {(int(i), int(j)): float(d)
              for (i, j), d in zip(graph.edges[trav], graph.edge_length[trav])}
    order = np.lexsort((graph.timestamps, graph.sequence))
    for prev, cur in itertools.pairwise(order.tolist()):
        if graph.sequence[prev] != graph.sequence[cur]:
            continue
        pair = (min(prev, cur), max(prev, cur))
        step = length.get(pair, float(np.linalg.norm(graph.positions[cur] - graph.positions[prev])))
        arc[cur] = arc[prev] + step
    return arc


def merge_maps(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph,
               offset_b: tuple[float, float, float] = (0.0, 0.0, 0.0),
               policy: Policy = "latest") -> EmbeddingPoseGraph:
    """One map of `a` and `b` (moved by `offset_b`). Where both hold the same cell, `latest`
    keeps b's node (b is the newer map) and `keep-best` the better-centred one."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy '{policy}'")
    check_compatible(a, b)
    grid = Grid(a.grid)
    poses_b = translation(offset_b) @ b.poses
    keys_b = grid.pose_keys(poses_b).astype(np.int32) if len(b) else b.keys
    scores_b = grid.centering_scores(poses_b[:, :3, 3], poses_b[:, :3, 2], keys_b).astype(
        np.float32) if len(b) else b.scores

    keys = np.concatenate([a.keys, keys_b])
    scores = np.concatenate([a.scores, scores_b])
    from_b = np.concatenate([np.zeros(len(a), bool), np.ones(len(b), bool)])
    rank = scores if policy == "keep-best" else from_b.astype(np.float32)
    order = np.lexsort((-rank, *keys.T[::-1]))
    sorted_keys = keys[order]
    first = np.ones(len(order), bool)
    first[1:] = np.any(sorted_keys[1:] != sorted_keys[:-1], axis=1)
    keep = np.sort(order[first])

    def both(x: Any, y: Any) -> Any:
        return np.concatenate([np.asarray(x), np.asarray(y)])[keep]

    seq_b = (np.asarray(b.sequence, np.int64) + len(a.sequences)).astype(np.int16)
    sequences_b = [s | {"offset": list(np.add(s.get("offset", [0, 0, 0]), offset_b))}
                   for s in b.sequences]
    poses = both(a.poses, poses_b)
    sequence = both(a.sequence, seq_b)
    timestamps = both(a.timestamps, b.timestamps)
    arc = both(arc_lengths(a), arc_lengths(b))
    edge_angle = float(a.build.get("config", {}).get("edge_max_angle_deg",
                                                     2 * max(a.grid.dtheta_deg, a.grid.dphi_deg)))
    edges, kind, length = build_edges(sequence, timestamps, arc, keys[keep], poses[:, :3, 3],
                                      poses[:, :3, 2], edge_angle)
    paths = [*a.frame_paths, *b.frame_paths]
    stats_a, stats_b = a.build.get("stats", {}), b.build.get("stats", {})
    stats = {k: stats_a.get(k, 0) + stats_b.get(k, 0) for k in set(stats_a) | set(stats_b)
             if isinstance(stats_a.get(k, 0), int | float)}
    return EmbeddingPoseGraph(
        grid=a.grid, poses=poses, keys=keys[keep], timestamps=timestamps,
        frame_index=both(a.frame_index, b.frame_index), sequence=sequence,
        scores=scores[keep], frame_paths=[paths[i] for i in keep.tolist()],
        embeddings={m: both(a.embeddings[m], b.embeddings[m]).astype(np.float16)
                    for m in a.embeddings},
        encoders=a.encoders, encoder_state=a.encoder_state, edges=edges, edge_kind=kind,
        edge_length=length, sequences=[*a.sequences, *sequences_b],
        build={"config": a.build.get("config", {}), "stats": stats,
               "merged": {"policy": policy, "nodes_a": len(a), "nodes_b": len(b),
                          "offset_b": list(offset_b)}},
        extras={}, software=a.software)
