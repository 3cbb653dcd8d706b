"""Merge two maps built with the same grid and the same fitted encoders into one."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg import checks
from epg.errors import ConfigError, MapFileError
from epg.geometry.camera import transform_points
from epg.geometry.grid import Grid
from epg.geometry.points import SceneCloud, merge_clouds
from epg.geometry.poses import pose_problems, similarity_scale, transform_poses, translation
from epg.graph.assemble import assemble_graph
from epg.graph.epg import (
    EDGE_TRAVERSAL,
    HELD_OUT_BUNDLE,
    HELD_OUT_EMBEDDING,
    HELD_OUT_POSE,
    STORED_INDEX_PREFIX,
    EmbeddingPoseGraph,
)
from epg.graph.routes import ROUTE_PREFIX
from epg.graph.scene import graph_scene_cloud, scene_cloud_extras
from epg.mapping.sampler import POLICIES, Policy, one_per_cell


def check_compatible(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph) -> None:
    """Raise MapFileError unless both maps share grid, encoders and fitted encoder state."""
    if a.grid != b.grid:
        raise MapFileError(f"maps use different grids ({a.grid} vs {b.grid})")
    if set(a.encoders) != set(b.encoders):
        raise MapFileError(f"maps carry different embeddings ({sorted(a.encoders)} vs "
                           f"{sorted(b.encoders)})")
    for modality in a.encoders:
        check_comparable(a, b, modality)


def check_comparable(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph, modality: str) -> None:
    """Raise MapFileError unless both maps' `modality` embeddings come from one encoder with
    one fitted state (so a vector of one can be searched in the other)."""
    if modality not in a.encoders or modality not in b.encoders:
        raise MapFileError(f"both maps need {modality} embeddings ({sorted(a.encoders)} vs "
                           f"{sorted(b.encoders)})")
    da, db = a.encoders[modality], b.encoders[modality]
    if (da["name"], da.get("config")) != (db["name"], db.get("config")):
        raise MapFileError(f"{modality} encoders differ ({da['name']} {da.get('config')} vs "
                           f"{db['name']} {db.get('config')}); build both maps with the same "
                           "encoder settings")
    sa, sb = a.encoder_state.get(modality, {}), b.encoder_state.get(modality, {})
    differ = fitted_state_differences(sa, sb, int(da["dim"]), int(db["dim"]))
    if differ:
        raise MapFileError(
            f"{modality} encoder '{da['name']}' was fitted separately for each map ("
            + "; ".join(differ) + "), so their embeddings are not comparable. Fit one "
            "vocabulary and PCA for all of them once (epg fit-vocab DATASET... -o "
            "vocab.safetensors) and build every map to be merged with --vocab "
            "vocab.safetensors, or build them as one multi-dataset map")


def fitted_state_differences(a: dict[str, Any], b: dict[str, Any], dim_a: int, dim_b: int) -> list[str]:
    """What differs between two encoders' fitted states, in words (empty: nothing)."""
    out = []
    if dim_a != dim_b:
        out.append(f"the PCA keeps {dim_a} dimensions in the first map and {dim_b} in the second; "
                   "a map's PCA has at most nodes - 1")
    same_vocab = "centroids" in a and "centroids" in b and np.array_equal(a["centroids"], b["centroids"])
    if ("centroids" in a or "centroids" in b) and not same_vocab:
        out.append("the VLAD vocabularies differ")
    pca_a = {k: v for k, v in a.items() if k.startswith("pca_")}
    pca_b = {k: v for k, v in b.items() if k.startswith("pca_")}
    if dim_a == dim_b and (set(pca_a) != set(pca_b)
                           or any(not np.array_equal(pca_a[k], pca_b[k]) for k in pca_a)):
        out.append("the PCAs differ")
    rest = (set(a) | set(b)) - {"centroids"} - set(pca_a) - set(pca_b)
    if any(k not in a or k not in b or not np.array_equal(a[k], b[k]) for k in rest):
        out.append("the fitted states differ (" + ", ".join(sorted(rest)) + ")")
    return out


def arc_lengths(graph: EmbeddingPoseGraph) -> NDArray[np.float64]:
    """Distance travelled from its sequence's first node to each node, from traversal edges
    (straight-line distance where two consecutive nodes have none). Vectorised: linear in
    the nodes plus a sort."""
    n = len(graph)
    arc = np.zeros(n)
    if n < 2:
        return arc
    trav = graph.edge_kind == EDGE_TRAVERSAL
    pairs = np.sort(np.asarray(graph.edges[trav], np.int64), axis=1)
    codes = pairs[:, 0] * n + pairs[:, 1]
    sort = np.argsort(codes, kind="stable")
    codes, lengths = codes[sort], np.asarray(graph.edge_length[trav], np.float64)[sort]
    order = np.lexsort((graph.timestamps, graph.sequence))
    prev, cur = order[:-1], order[1:]
    want = np.minimum(prev, cur) * n + np.maximum(prev, cur)
    at = np.clip(np.searchsorted(codes, want), 0, max(len(codes) - 1, 0))
    found = (codes[at] == want) if len(codes) else np.zeros(len(want), bool)
    step = np.where(found, lengths[at] if len(codes) else 0.0,
                    np.linalg.norm(graph.positions[cur] - graph.positions[prev], axis=1))
    step[graph.sequence[prev] != graph.sequence[cur]] = 0.0
    along = np.concatenate(([0.0], np.cumsum(step)))
    seq_sorted = np.asarray(graph.sequence)[order]
    starts = np.flatnonzero(np.concatenate(([True], seq_sorted[1:] != seq_sorted[:-1])))
    group_start = np.repeat(along[starts], np.diff(np.concatenate((starts, [n]))))
    arc[order] = along - group_start
    return arc


def session_transform(offset: Sequence[float] = (0.0, 0.0, 0.0), transform: ArrayLike | None = None
                      ) -> NDArray[np.float64]:
    """The 4x4 transform (a similarity `[s R, t]`) that moves a map: `transform` (default the
    identity) followed by the translation `offset`."""
    moved = translation(checks.finite_vector("offset", offset, 3))
    if transform is None:
        return moved
    T = np.asarray(transform, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], (0, 0, 0, 1)) \
            or similarity_scale(T) <= 0 or pose_problems(transform_poses(T, np.eye(4)))[0] is not None:
        raise ConfigError("a map transform must be a finite 4x4 similarity [s R, t; 0 0 0 1] with s > 0")
    return moved @ T


def moved_cloud(cloud: SceneCloud, transform: NDArray[np.float64]) -> SceneCloud:
    """`cloud` moved by `transform` (its voxel scaled with it)."""
    s = similarity_scale(transform)
    return SceneCloud(points=transform_points(cloud.points, transform).astype(np.float32),
                      voxel=None if cloud.voxel is None else cloud.voxel * s, source=cloud.source)


def move_map(graph: EmbeddingPoseGraph, transform: ArrayLike) -> EmbeddingPoseGraph:
    """The same map in another world frame: nodes, held-out frames and scene cloud moved by
    `transform` (4x4 similarity), cells and edges recomputed on its grid (what a session
    recorded in another odometry frame looks like; `epg align` finds the inverse)."""
    T = session_transform(transform=transform)
    s = similarity_scale(T)
    extras = dict(graph.extras)
    cloud = graph_scene_cloud(graph)
    if cloud is not None:
        extras.update(scene_cloud_extras(moved_cloud(cloud, T)))
    if HELD_OUT_POSE in extras:
        extras[HELD_OUT_POSE] = transform_poses(T, extras[HELD_OUT_POSE])
    edge_angle = float(graph.build.get("config", {}).get(
        "edge_max_angle_deg", 2 * max(graph.grid.dtheta_deg, graph.grid.dphi_deg)))
    return assemble_graph(
        graph.grid, transform_poses(T, graph.poses), graph.timestamps, graph.frame_index, graph.sequence,
        arc_lengths(graph) * s, list(graph.frame_paths),
        {m: graph.embedding(m) for m in graph.modalities}, graph.encoders, graph.encoder_state,
        [seq | {"transform": (T @ translation(seq.get("offset", [0, 0, 0]))).tolist()}
         for seq in graph.sequences], graph.uncalibrated_build(), edge_angle, extras)


def merge_maps(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph,
               offset_b: tuple[float, float, float] = (0.0, 0.0, 0.0),
               policy: Policy = "latest", transform_b: ArrayLike | None = None,
               alignment: dict[str, Any] | None = None) -> EmbeddingPoseGraph:
    """One map of `a` and `b` (moved by `transform_b`, a 4x4 similarity such as `epg align`
    finds, then by `offset_b`). Where both hold the same cell, `latest` keeps b's node (b is
    the newer map) and `keep-best` the better-centred one. The merged map records the
    transform applied to b (`build.merged.transform_b`) and `alignment`, the report of the
    alignment that found it.

    Embeddings are merged as fp16: a modality a map stores only as product-quantised codes is
    decoded (its codec was trained on that map alone), so compress the merged map again
    (`epg compress`) to get codes trained on both; where both maps keep a modality only as
    codes of one codec (halves of one compressed map, a fleet sharing a codec) the codes are
    merged as they are (`merged_codes`), so a 10 M-node merge never decodes them."""
    if policy not in POLICIES:
        raise ConfigError(f"unknown policy '{policy}'")
    T_b = session_transform(offset_b, transform_b)
    check_compatible(a, b)
    grid = Grid(a.grid)
    poses_b = transform_poses(T_b, b.poses)
    keys_b = grid.pose_keys(poses_b).astype(np.int32) if len(b) else b.keys
    scores_b = grid.centering_scores(poses_b[:, :3, 3], poses_b[:, :3, 2], keys_b).astype(
        np.float32) if len(b) else b.scores

    keys = np.concatenate([a.keys, keys_b])
    scores = np.concatenate([a.scores, scores_b])
    from_b = np.concatenate([np.zeros(len(a), bool), np.ones(len(b), bool)])
    keep = one_per_cell(keys, scores if policy == "keep-best" else from_b.astype(np.float32))

    def both(x: Any, y: Any) -> Any:
        return np.concatenate([np.asarray(x), np.asarray(y)])[keep]

    seq_b = (np.asarray(b.sequence, np.int64) + len(a.sequences)).astype(np.int16)
    rigid_offset = np.allclose(T_b[:3, :3], np.eye(3))
    sequences_b = [s | {"offset": list(np.add(s.get("offset", [0, 0, 0]), T_b[:3, 3]))} if rigid_offset
                   else s | {"transform": (T_b @ translation(s.get("offset", [0, 0, 0]))).tolist()}
                   for s in b.sequences]
    poses = both(a.poses, poses_b)
    edge_angle = float(a.build.get("config", {}).get("edge_max_angle_deg",
                                                     2 * max(a.grid.dtheta_deg, a.grid.dphi_deg)))
    paths = [*a.frame_paths, *b.frame_paths]
    stats_a, stats_b = a.build.get("stats", {}), b.build.get("stats", {})
    stats = {k: stats_a.get(k, 0) + stats_b.get(k, 0) for k in set(stats_a) | set(stats_b)
             if isinstance(stats_a.get(k, 0), int | float)}
    extras, dropped = merged_extras(a, b, T_b)
    codes = merged_codes(a, b, keep)
    merged = {"policy": policy, "nodes_a": len(a), "nodes_b": len(b),
              "offset_b": [float(v) for v in offset_b], "transform_b": T_b.tolist(),
              "dropped_extras": dropped} | ({"alignment": alignment} if alignment else {})
    graph = assemble_graph(
        a.grid, poses, both(a.timestamps, b.timestamps), both(a.frame_index, b.frame_index),
        both(a.sequence, seq_b), both(arc_lengths(a), arc_lengths(b) * similarity_scale(T_b)),
        [paths[i] for i in keep.tolist()],
        {m: both(a.embedding(m), b.embedding(m)) for m in a.modalities if m not in codes},
        a.encoders, a.encoder_state, [*a.sequences, *sequences_b],
        {"config": a.build.get("config", {}), "stats": stats, "merged": merged},
        edge_angle, extras)
    return replace(graph, codes=codes, codecs={m: a.codecs[m] for m in codes}) if codes else graph


def shares_codec(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph, modality: str) -> bool:
    """Both maps keep `modality` only as codes, of the same codec (record and arrays)."""
    if any(modality in g.embeddings or modality not in g.codes for g in (a, b)):
        return False
    ca, cb = a.codecs[modality], b.codecs[modality]
    return ca.record() == cb.record() and all(np.array_equal(x, y) for x, y in zip(ca.state().values(),
                                                                                 cb.state().values()))


def merged_codes(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph, keep: NDArray[np.int64]
                 ) -> dict[str, NDArray[np.uint8]]:
    """The kept nodes' codes of each modality the maps share a codec for, copied once into the
    merged array (no [N, d] decode, no concatenated copy)."""
    out = {}
    from_a = keep < len(a)
    for modality in (m for m in a.modalities if shares_codec(a, b, m)):
        codes = np.empty((len(keep), a.codecs[modality].code_size), np.uint8)
        codes[from_a] = a.stored_codes(modality)[keep[from_a]]
        codes[~from_a] = b.stored_codes(modality)[keep[~from_a] - len(a)]
        out[modality] = codes
    return out


def merged_held_out(a: Mapping[str, NDArray[Any]], b: Mapping[str, NDArray[Any]],
                    transform_b: NDArray[np.float64]) -> dict[str, NDArray[Any]]:
    """Both maps' held-out frames (`epg.mapping.heldout`), or {} unless both have them alike.
    A run of b's that a already holds (every frame's embedding and pose equal: the same session
    merged or updated in again) is not added twice, so repeating a session cannot weigh its frames up."""
    names = (HELD_OUT_EMBEDDING, HELD_OUT_POSE, HELD_OUT_BUNDLE)
    if not all(n in a and n in b for n in names) or \
            a[HELD_OUT_EMBEDDING].shape[1:] != b[HELD_OUT_EMBEDDING].shape[1:]:
        return {}
    moved_b = transform_poses(transform_b, np.asarray(b[HELD_OUT_POSE]))
    keep = ~held_runs_already_in(a, b, moved_b)
    first_run = int(a[HELD_OUT_BUNDLE].max(initial=-1)) + 1
    runs_b = np.unique(np.asarray(b[HELD_OUT_BUNDLE])[keep], return_inverse=True)[1].reshape(-1)
    return {
        HELD_OUT_EMBEDDING: np.concatenate([a[HELD_OUT_EMBEDDING], np.asarray(b[HELD_OUT_EMBEDDING])[keep]]),
        HELD_OUT_POSE: np.concatenate([a[HELD_OUT_POSE], moved_b[keep]]),
        HELD_OUT_BUNDLE: np.concatenate([a[HELD_OUT_BUNDLE], runs_b + first_run]).astype(np.int32),
    }


def held_runs_already_in(a: Mapping[str, NDArray[Any]], b: Mapping[str, NDArray[Any]],
                         moved_b_poses: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Per held-out frame of b: it belongs to a run every frame of which a holds already (the
    same embedding at the same pose, b's moved into a's frame)."""
    def key(embedding: NDArray[Any], pose: NDArray[Any]) -> bytes:
        where = np.round(np.asarray(pose, np.float64)[:3], 6) + 0.0
        return bytes(np.ascontiguousarray(embedding).tobytes()) + where.tobytes()

    seen = {key(e, p) for e, p in zip(a[HELD_OUT_EMBEDDING], a[HELD_OUT_POSE])}
    held = np.asarray([key(e, p) in seen for e, p in zip(b[HELD_OUT_EMBEDDING], moved_b_poses)], bool)
    runs = np.asarray(b[HELD_OUT_BUNDLE])
    repeated = [r for r in np.unique(runs) if held[runs == r].all()]
    return np.isin(runs, repeated)


def merged_extras(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph, transform_b: NDArray[np.float64]
                  ) -> tuple[dict[str, NDArray[Any]], list[str]]:
    """The extras of the merged map and the names of those that could not be kept.

    Scene clouds are joined (b's moved by its transform, re-averaged on the finer voxel) so ICP
    and visible-point grouping keep working; stored search indexes describe the old node sets
    and are dropped (rebuild them with `epg index`), the stored route graph too (not listed:
    routes contract the merged edges, `epg index` stores them); held-out frames are joined (b's moved and
    its runs numbered after a's) so the merged map calibrates its verdict on both; other extras
    are kept only when both maps hold equal arrays.
    """
    ca, cb = graph_scene_cloud(a), graph_scene_cloud(b)
    extras: dict[str, NDArray[Any]] = {}
    if ca is not None and cb is not None:
        moved = moved_cloud(cb, transform_b)
        voxels = [v for v in (ca.voxel, moved.voxel) if v is not None]
        extras.update(scene_cloud_extras(merge_clouds([ca, moved], min(voxels) if voxels else None)))
    extras.update(merged_held_out(a.extras, b.extras, transform_b))
    dropped = []
    for name in sorted(set(a.extras) | set(b.extras)):
        if name in extras or name.startswith(ROUTE_PREFIX):
            continue
        va, vb = a.extras.get(name), b.extras.get(name)
        if (not name.startswith(STORED_INDEX_PREFIX) and va is not None and vb is not None
                and va.shape == vb.shape and np.array_equal(va, vb)):
            extras[name] = va
        else:
            dropped.append(name)
    return extras, dropped
