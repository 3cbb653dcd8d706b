"""Corrections from SLAM: a map re-posed by a corrected trajectory (docs/design.md section 26).

With the map's frames at hand (its datasets, `sources`) the grid is re-run on the corrected
poses (`RePosedSequence`), so the nodes are the frames the build from those poses picks; frames
that were nodes already keep their stored embeddings, only the others are encoded (with the
map's own fitted encoders, whose state is kept, so reused and new vectors share one space),
and the held-out frames and scene cloud are made again from the corrected poses. The result
is the map `epg build` makes from the corrected poses with the map's encoder state.

Without the frames, nodes move with their frames (poses by their stamps; every sequence of one
frame, such as a live map's sessions), nodes that now share a cell are resolved by the
sampler's rule (`latest`: the later visit; `keep-best`: the better centred), and the map
records that it is approximate; held-out frames (which have no stamps) and the scene cloud
cannot follow and are dropped. Either way edges are rebuilt; the caller recalibrates the
verdict (`calibrate_and_store`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.detect import open_sequence
from epg.data.frame import PosedSequence
from epg.data.trajectory import RePosedSequence, Trajectory
from epg.encoders.base import Encoder, encoder_from_saved
from epg.errors import EpgError
from epg.geometry.grid import Grid
from epg.geometry.poses import translation
from epg.geometry.trajectory import random_drift
from epg.graph.assemble import assemble_graph
from epg.graph.epg import HELD_OUT_PREFIX, EmbeddingPoseGraph
from epg.graph.routes import ROUTE_PREFIX
from epg.graph.scene import SCENE_POINTS_KEY, SCENE_VOXEL_KEY, scene_cloud_extras
from epg.mapping.builder import (
    BuildConfig,
    SequenceInput,
    assemble_build,
    held_out_extras,
    image_batches,
    inputs_scene_cloud,
    plan_nodes,
)
from epg.mapping.merge import arc_lengths
from epg.mapping.revisit import LIFE_PREFIX
from epg.mapping.sampler import one_per_cell

CORRECTED_KEY = "corrected"
"""`build` key of what a correction did (CorrectionReport)."""
MIN_COVERED_SHARE = 0.9
"""Share of the map's nodes whose stamps a correcting trajectory must cover: SLAM may start a
little late or lose the last seconds (those nodes are left out, or stay, and are counted), but a
trajectory of a part of the map would silently shrink or tear it."""


@dataclass
class CorrectionReport:
    """What `epg correct` did, stored in the map's `build.corrected`."""

    approximate: bool
    trajectory: str
    nodes_before: int
    nodes_after: int
    reencoded_frames: int = 0
    """Node frames encoded now (they were not nodes before)."""
    reused_frames: int = 0
    held_out_encoded: int = 0
    not_covered: int = 0
    """Frames (or nodes) whose stamps the trajectory does not cover: left out (exact) or kept
    where they were (approximate)."""
    merged_nodes: int = 0
    """Approximate: nodes dropped because another took their new cell."""
    dropped_extras: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_covers(trajectory: Trajectory, graph: EmbeddingPoseGraph) -> None:
    """Refuse a trajectory that cannot correct `graph`: one pose (nothing to interpolate), or
    stamps covering fewer than MIN_COVERED_SHARE of the map's nodes."""
    if len(trajectory.stamps) < 2:
        raise EpgError("the trajectory holds one pose; a correction needs the corrected trajectory of the "
                       "map's whole sequence (poses spanning its nodes' stamps)", trajectory.source or None)
    if not len(graph):
        return
    covered = int(trajectory.at(graph.timestamps)[1].sum())
    if covered < MIN_COVERED_SHARE * len(graph):
        first, last = float(graph.timestamps.min()), float(graph.timestamps.max())
        raise EpgError(f"the trajectory covers {covered} of the map's {len(graph)} nodes (its stamps "
                       f"{trajectory.stamps[0]:.3f}-{trajectory.stamps[-1]:.3f} s, the nodes' {first:.3f}-"
                       f"{last:.3f} s; at least {MIN_COVERED_SHARE:.0%} needed): is it this map's "
                       "trajectory, on the same clock?", trajectory.source or None)


def build_config_of(graph: EmbeddingPoseGraph) -> BuildConfig:
    """The configuration the map was built with (its grid and sampler settings)."""
    stored = graph.build.get("config", {})
    return BuildConfig(grid=graph.grid, min_revisit_s=float(stored.get("min_revisit_s", 10.0)),
                       policy=stored.get("policy", "latest"),
                       edge_max_angle_deg=stored.get("edge_max_angle_deg"),
                       prior_fit_frames=int(stored.get("prior_fit_frames", 200)),
                       environment=str(stored.get("environment", "indoor")))


def sequence_transform(description: Mapping[str, Any]) -> NDArray[np.float64]:
    """Where a map's sequence sits in its world: its `transform` (after a merge or a move), else
    its offset."""
    if "transform" in description:
        return np.asarray(description["transform"], dtype=np.float64)
    return translation(description.get("offset", [0.0, 0.0, 0.0]))


def correct_map(graph: EmbeddingPoseGraph, trajectory: Trajectory,
                sources: Sequence[PosedSequence] | None = None,
                encoders: Mapping[str, Encoder] | None = None, batch_size: int = 16
                ) -> tuple[EmbeddingPoseGraph, CorrectionReport]:
    """The map re-posed by a corrected trajectory of its (single) sequence: rebuilt from
    `sources` (the map's datasets, in its sequence order) when given, else approximate.
    `encoders`: the map's encoders (default: rebuilt from its description and fitted state).
    EpgError for a trajectory that does not cover the map (`check_covers`)."""
    check_covers(trajectory, graph)
    if sources is None:
        return _moved_nodes(graph, trajectory)
    if len(graph.sequences) != 1:
        raise EpgError(f"the map holds {len(graph.sequences)} sequences; re-running the grid corrects a "
                       "map of one (correct each session's map before merging them, or move the nodes "
                       "only)")
    if len(sources) != 1:
        raise EpgError(f"the map has one sequence but {len(sources)} sources were given")
    return _rebuilt(graph, trajectory, sources[0], encoders, batch_size)


def _rebuilt(graph: EmbeddingPoseGraph, trajectory: Trajectory, source: PosedSequence,
             encoders: Mapping[str, Encoder] | None, batch_size: int
             ) -> tuple[EmbeddingPoseGraph, CorrectionReport]:
    description = graph.sequences[0]
    start, stop = (list(description.get("frames") or [None, None]) + [None, None])[:2]
    T = sequence_transform(description)
    if not np.allclose(T[:3, :3], np.eye(3)):
        raise EpgError("the map's sequence was turned by a merge or a move; correct the map it came from")
    reposed = RePosedSequence(source, trajectory)
    inputs = [SequenceInput(reposed, str(description.get("name", "")), slice(start, stop),
                            tuple(float(v) for v in T[:3, 3]))]  # type: ignore[arg-type]
    config = build_config_of(graph)
    plan = plan_nodes(inputs, config)
    if not len(plan.poses):
        raise EpgError("the corrected trajectory covers none of the map's frames", trajectory.source)
    encoders = dict(encoders) if encoders is not None else {
        m: encoder_from_saved(graph.encoders[m], graph.encoder_state.get(m, {})) for m in graph.modalities}
    row_of = {int(f): r for r, f in enumerate(graph.frame_index.tolist())}
    old_rows = np.array([row_of.get(int(f), -1) for f in plan.frame_index], np.int64)
    new_rows = np.flatnonzero(old_rows < 0)
    loaders = [reposed.frame(int(plan.frame_index[r])).image for r in new_rows.tolist()]
    embeddings = {}
    for modality, encoder in encoders.items():
        fresh = [np.asarray(encoder.encode(images), np.float32)
                 for images in image_batches(loaders, batch_size)]
        vectors = np.zeros((len(plan.poses), int(graph.embedding(modality).shape[1])), np.float32)
        vectors[old_rows >= 0] = graph.embedding(modality)[old_rows[old_rows >= 0]]
        if fresh:
            vectors[new_rows] = np.concatenate(fresh)
        embeddings[modality] = vectors.astype(np.float16)
    extras = held_out_extras(inputs, plan, encoders, batch_size) if any(
        k.startswith(HELD_OUT_PREFIX) for k in graph.extras) else {}
    if SCENE_POINTS_KEY in graph.extras:
        voxel = graph.extras.get(SCENE_VOXEL_KEY)
        extras |= scene_cloud_extras(inputs_scene_cloud(inputs, 0.05 if voxel is None else float(voxel[0])))
    corrected = assemble_build(inputs, plan, config, encoders, embeddings, extras,
                               {"frames_encoded": len(new_rows), "prior_fit_frames": 0})
    report = CorrectionReport(False, trajectory.source, len(graph), len(corrected), len(new_rows),
                              int((old_rows >= 0).sum()), len(extras.get(HELD_OUT_PREFIX + "bundle", ())),
                              reposed.uncovered)
    corrected.build[CORRECTED_KEY] = report.to_dict()
    return corrected, report


def reachable_sources(graph: EmbeddingPoseGraph) -> list[PosedSequence] | None:
    """The map's datasets opened where it was built from, or None when one is not there (a
    live map's session keeps only its nodes' pixels: never a dataset)."""
    sources = []
    for description in graph.sequences:
        root = Path(str(description.get("root", "")))
        if not description.get("root") or not root.exists() or description.get("format") == "live":
            return None
        sources.append(open_sequence(root, str(description.get("format", "auto"))))
    return sources


def drifting_trajectory(source: PosedSequence, translation_pct: float, yaw_deg_per_m: float,
                        seed: int = 0, scale_pct: float = 0.0) -> Trajectory:
    """The source's poses with seeded odometry drift (`random_drift`, `scale_pct`: its
    systematic scale error): what `epg correct --drift` re-poses a map by, to test and measure
    loop closure."""
    table = source.pose_table()
    order = np.argsort(table.timestamps, kind="stable")
    poses = random_drift(table.poses[order], seed, translation_pct, yaw_deg_per_m,
                         source.up if source.up is not None else (0.0, 0.0, 1.0), scale_pct)
    scale = f", scale {scale_pct:g} %" if scale_pct else ""
    return Trajectory(table.timestamps[order], poses,
                      f"drift {translation_pct:g} %, {yaw_deg_per_m:g} deg/m{scale}, seed {seed}")


def shared_frame(graph: EmbeddingPoseGraph) -> NDArray[np.float64]:
    """The one transform every sequence of the map sits at (a live map's sessions, a merge
    without an offset); EpgError when a merge or a move put them in different frames, where one
    trajectory cannot correct them all."""
    transforms = [sequence_transform(d) for d in graph.sequences] or [np.eye(4)]
    if any(not np.allclose(T, transforms[0]) for T in transforms[1:]):
        raise EpgError(f"the map's {len(transforms)} sequences lie in different frames (a merge moved "
                       "one): one trajectory cannot correct them (correct each session's map before "
                       "merging them)")
    return transforms[0]


def _moved_nodes(graph: EmbeddingPoseGraph, trajectory: Trajectory
                 ) -> tuple[EmbeddingPoseGraph, CorrectionReport]:
    T = shared_frame(graph)
    found, covered = trajectory.at(graph.timestamps)
    poses = graph.poses.copy()
    poses[covered] = T @ found[covered]
    return move_nodes(graph, poses, trajectory.source, int((~covered).sum()))


def move_nodes(graph: EmbeddingPoseGraph, poses: NDArray[np.float64], source: str,
               not_covered: int = 0) -> tuple[EmbeddingPoseGraph, CorrectionReport]:
    """The map with its nodes at `poses` [N, 4, 4] (world frame), approximate as a correction
    without the frames: nodes now sharing a cell resolved by the sampler's rule, edges rebuilt,
    held-out frames, the scene cloud and the stored route graph (of the old edges) dropped.
    Any number of sequences (a merged map's loops)."""
    grid = Grid(graph.grid)
    keys = grid.pose_keys(poses)
    config = build_config_of(graph)
    rank = (grid.centering_scores(poses[:, :3, 3], poses[:, :3, 2], keys) if config.policy == "keep-best"
            else graph.timestamps)
    keep = one_per_cell(keys, np.asarray(rank, np.float64))
    dropped = sorted(k for k in graph.extras if k.startswith(HELD_OUT_PREFIX) or k.startswith("scene_")
                     or k.startswith("index/"))
    extras = {k: v[keep] if k.startswith(LIFE_PREFIX) and len(v) == len(graph) else v
              for k, v in graph.extras.items() if k not in dropped and not k.startswith(ROUTE_PREFIX)}
    moved = assemble_graph(
        graph.grid, poses[keep], graph.timestamps[keep], graph.frame_index[keep], graph.sequence[keep],
        _arc_along(poses, graph)[keep], [graph.frame_paths[i] for i in keep.tolist()],
        {m: graph.embedding(m)[keep] for m in graph.modalities}, graph.encoders, graph.encoder_state,
        graph.sequences, graph.uncalibrated_build(), config.edge_angle_deg, extras)
    report = CorrectionReport(True, source, len(graph), len(moved),
                              not_covered=not_covered, merged_nodes=len(graph) - len(keep),
                              dropped_extras=dropped)
    moved.build[CORRECTED_KEY] = report.to_dict()
    return moved, report


def _arc_along(poses: NDArray[np.float64], graph: EmbeddingPoseGraph) -> NDArray[np.float64]:
    """Distance travelled to each node, scaled per step by how the correction stretched it
    (the straight-line distance between consecutive nodes, before and after)."""
    arc = arc_lengths(graph)
    out = np.empty_like(arc)
    for seq in np.unique(graph.sequence).tolist():
        order = np.flatnonzero(graph.sequence == seq)
        order = order[np.argsort(graph.timestamps[order], kind="stable")]
        before = np.linalg.norm(np.diff(graph.poses[order, :3, 3], axis=0), axis=1)
        after = np.linalg.norm(np.diff(poses[order, :3, 3], axis=0), axis=1)
        steps = np.diff(arc[order]) * np.where(before > 1e-9, after / np.maximum(before, 1e-9), 1.0)
        out[order] = arc[order[0]] + np.concatenate(([0.0], np.cumsum(steps)))
    return out
