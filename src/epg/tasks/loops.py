"""Loop closure from the map's own embeddings (docs/design.md section 29).

The settings and their defaults (`LoopSettings`, CANDIDATES_PER_NODE, MIN_FITNESS, the drift
bound's constants) are declared with their `epg loops` flags in `epg.tasks.settings`.

1. Candidates (`loop_candidates`): for each node, its CANDIDATES_PER_NODE nearest nodes in the
   localization space (the map's index, `MapSearch`) that came earlier in the same sequence and
   at least `min_travel_m` back along the trajectory.
2. Verification (`verify_candidate`): ICP of the later node's depth cloud onto the earlier
   one's (GICP, small_gicp, coarse to fine), from the odometry's relative pose, and when that
   fails also from the identity (a revisit sees the place from about where it was seen),
   keeping the better fit; accepted when the fit
   covers MIN_FITNESS of the points and the correction it implies is one the odometry could
   have drifted (`drift_bound`: DRIFT_FRACTION of the distance travelled between the two
   visits plus DRIFT_FLOOR_M, DRIFT_DEG_PER_M per metre plus DRIFT_FLOOR_DEG): a look-alike
   room elsewhere fits its cloud as well, but not where the odometry says the robot could be.
3. The pose graph (`epg.mapping.loops`): odometry chains and the accepted loops, solved by
   Levenberg-Marquardt; loops the solution still disagrees with (residual above
   MAX_RESIDUAL_M / MAX_RESIDUAL_DEG) are rejected and the graph is solved again.
4. The optimised node poses re-pose the map through `correct_map` (with the map's dataset:
   the grid is re-run on the corrected trajectory; without it the nodes move), thumbnails and
   stored indexes are made again and the verdict is recalibrated, as after `epg correct`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.frame import PosedSequence
from epg.data.fusion import auto_stride
from epg.data.trajectory import Trajectory
from epg.errors import EpgError
from epg.geometry.camera import backproject
from epg.geometry.points import voxel_downsample
from epg.geometry.poses import pose_errors
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.views import NodeViews, attach_thumbnails, has_thumbnails
from epg.mapping.correct import correct_map, move_nodes, reachable_sources, sequence_transform
from epg.mapping.loops import (
    IncrementalPoseGraph,
    LoopEdge,
    correction_at,
    optimise_poses,
    pose_changes,
    sequence_chains,
)
from epg.mapping.merge import arc_lengths
from epg.tasks.icp import IcpRefiner, PreparedCloud
from epg.tasks.index import store_indexes
from epg.tasks.query import MapSearch
from epg.tasks.schema import LoopEntry, LoopsAnswer
from epg.tasks.settings import (
    ACROSS_MIN_FITNESS,
    DRIFT_FLOOR_DEG,
    DRIFT_FLOOR_M,
    INLIER_M,
    LoopSettings,
)
from epg.tasks.verdict import calibrate_and_store, stored_thresholds

LOOPS_KEY = "loops"
"""`build` key of the last loop closure's summary."""
SEARCHED_PER_CANDIDATE = 6
"""Nearest nodes searched per candidate kept: most of a node's look-alikes are the nodes just
before it, which the travel rule drops."""
MAX_RESIDUAL_M = 0.3
MAX_RESIDUAL_DEG = 10.0
CLOUD_VOXEL = 0.04
MAX_DEPTH_M = 4.0
ICP_STAGES = ((0.2, 0.8), (0.1, 0.3), (0.04, 0.1))
IDENTITY_REACH_DEG = 30.0
ACROSS_FLOOR_M = 0.5
ACROSS_FLOOR_DEG = 10.0
"""Across sequences: the merge's placement may be off by this much beyond both walks' drift."""
ACROSS_AGREEING = 2
"""Loops between two sequences accepted only in groups this large whose cycles through both
sequences' odometry close within the drift bound."""
NO_LOOPS = "no loops found"
NOT_CHECKED = "not checked: the node closed a loop already"
NEEDS_DEPTH = ("needs depth: two-view geometry would give the turn and the direction but not the "
               "distance, and the odometry's distance is the drifting one this loop should correct")


@dataclass
class LoopCandidate:
    """One candidate closure and its evidence (a report row)."""

    earlier: int
    later: int
    travelled_m: float
    appearance: float
    """Cosine of the two nodes' localization embeddings."""
    appearance_margin: float | None
    """`appearance` minus the map's verdict threshold (None: the map has none)."""
    across: bool = False
    """Between two sequences of a merged map: judged against the merge's placement and the
    other loops between them (`agree_across`), not against odometry."""
    accepted: bool = False
    reason: str | None = None
    fitness: float | None = None
    rmse_m: float | None = None
    relative: list[list[float]] | None = None
    """Measured T_earlier^-1 T_later (4x4)."""
    correction_m: float | None = None
    correction_deg: float | None = None
    """How far the measured relative pose is from the odometry's."""
    moved_m: float | None = None
    turned_deg: float | None = None
    """How much the optimisation changed the later node's pose relative to the earlier one."""
    residual_m: float | None = None
    residual_deg: float | None = None

    def edge(self) -> LoopEdge:
        assert self.relative is not None
        return LoopEdge(self.earlier, self.later, np.asarray(self.relative, np.float64))


@dataclass
class LoopReport:
    """What a loop closure found and did (`epg loops --report`)."""

    nodes_before: int
    nodes_after: int
    candidates: int
    accepted: int
    message: str
    loops: list[LoopCandidate] = field(default_factory=list)
    max_moved_m: float = 0.0
    mean_moved_m: float = 0.0
    optimiser: str = "levenberg-marquardt"
    seconds: float = 0.0
    correction: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def travelled(graph: EmbeddingPoseGraph, sources: Sequence[PosedSequence] | None = None
              ) -> NDArray[np.float64]:
    """Distance travelled to each node: along every frame of its sequence's source when that
    is at hand (the nodes alone cut corners), else along the nodes (`arc_lengths`)."""
    if sources is None:
        return arc_lengths(graph)
    out = np.zeros(len(graph))
    for seq, source in enumerate(sources):
        table = source.pose_table()
        order = np.argsort(table.indices, kind="stable")
        steps = np.linalg.norm(np.diff(table.poses[order, :3, 3], axis=0), axis=1)
        path = np.concatenate(([0.0], np.cumsum(steps)))
        nodes = np.flatnonzero(graph.sequence == seq)
        rows = np.clip(np.searchsorted(table.indices[order], graph.frame_index[nodes]), 0, len(order) - 1)
        out[nodes] = path[rows]
    return out


def loop_candidates(graph: EmbeddingPoseGraph, settings: LoopSettings = LoopSettings(),
                    search: MapSearch | None = None, arc: NDArray[np.float64] | None = None,
                    one_stream: bool = False) -> list[LoopCandidate]:
    """Earlier nodes near in the localization space and far back along the trajectory
    (`arc`: the distance travelled to each node, default `travelled(graph)`); of the same
    sequence, or of any (`one_stream`: a live map's sessions are one robot's stream). Nodes of
    an earlier sequence of a merged map are candidates too (`across`; their travel is both
    nodes' distance from their sequences' starts, over which both walks may have drifted)."""
    if len(graph) < 3:
        return []
    search = search or MapSearch(graph)
    arc = travelled(graph) if arc is None else arc
    vectors = np.asarray(graph.embedding("localization"), dtype=np.float32)
    thresholds = stored_thresholds(graph)
    line = None if thresholds is None else (thresholds.appearance if thresholds.appearance is not None
                                            else thresholds.simple)
    found = search.search("localization", vectors, SEARCHED_PER_CANDIDATE * settings.candidates_per_node + 1)
    out = []
    for later, hits in enumerate(found):
        kept = 0
        for hit in hits:
            if kept == settings.candidates_per_node:
                break
            earlier = int(hit.node)
            across = not one_stream and bool(graph.sequence[earlier] != graph.sequence[later])
            if across:
                if graph.sequence[earlier] > graph.sequence[later]:
                    continue
                travel = float(arc[later] + arc[earlier])
            elif (graph.timestamps[earlier] >= graph.timestamps[later]
                    or arc[later] - arc[earlier] < settings.min_travel_m):
                continue
            else:
                travel = float(arc[later] - arc[earlier])
            kept += 1
            out.append(LoopCandidate(earlier, later, round(travel, 3), round(float(hit.score), 4),
                                     None if line is None else round(float(hit.score) - line, 4), across))
    return out


DepthOf = Callable[[EmbeddingPoseGraph, int], "NDArray[np.float32] | None"]
"""A node's depth in metres where the map's own views cannot read it (a live map's node files)."""


class NodeClouds:
    """Each node's depth as a camera-frame cloud, read once (None without depth): from the
    map's datasets (`sources`), else `depth_of`, else the map's node views."""

    def __init__(self, graph: EmbeddingPoseGraph, sources: Sequence[PosedSequence] | None = None,
                 depth_of: DepthOf | None = None) -> None:
        self.graph, self.sources, self.depth_of = graph, sources, depth_of
        self.views = NodeViews(graph)
        self._clouds: dict[int, NDArray[np.float64] | None] = {}
        self._refiners: dict[int, IcpRefiner] = {}
        self._prepared: dict[int, PreparedCloud] = {}

    def _depth(self, node: int) -> tuple[NDArray[np.float32] | None, Any]:
        if self.sources is not None:
            frame = self.sources[int(self.graph.sequence[node])].frame(int(self.graph.frame_index[node]))
            depth = frame.depth()
            intr = frame.depth_intrinsics or frame.intrinsics
        else:
            depth = (self.depth_of(self.graph, node) if self.depth_of is not None
                     else self.views.depth(node))
            intr = self.graph.intrinsics(node)
        if depth is not None and (intr.width, intr.height) != depth.shape[1::-1]:
            intr = intr.scaled(depth.shape[1], depth.shape[0])
        return depth, intr

    def __call__(self, node: int) -> NDArray[np.float64] | None:
        if node not in self._clouds:
            depth, intr = self._depth(node)
            self._clouds[node] = None if depth is None else voxel_downsample(backproject(
                depth, intr, None, auto_stride(intr, CLOUD_VOXEL, MAX_DEPTH_M), MAX_DEPTH_M), CLOUD_VOXEL)
        return self._clouds[node]

    def present(self, node: int) -> NDArray[np.float64]:
        cloud = self(node)
        if cloud is None:
            raise EpgError(f"node {node} has no depth")
        return cloud

    def refiner(self, node: int, settings: LoopSettings) -> IcpRefiner:
        """An ICP refiner onto node `node`'s cloud (made once)."""
        if node not in self._refiners:
            self._refiners[node] = IcpRefiner(self.present(node), stages=ICP_STAGES, inlier_distance=INLIER_M,
                                              min_fitness=settings.min_fitness, max_jump_m=np.inf,
                                              max_jump_deg=360.0, max_iterations=30)
        return self._refiners[node]

    def prepared(self, node: int, settings: LoopSettings) -> PreparedCloud:
        """Node `node`'s cloud prepared as an ICP query (once)."""
        if node not in self._prepared:
            self._prepared[node] = self.refiner(node, settings).prepare(self.present(node))
        return self._prepared[node]

    def close(self) -> None:
        self.views.close()


def drift_bound(travelled_m: float, settings: LoopSettings, across: bool = False) -> tuple[float, float]:
    """The most (metres, degrees) odometry can have drifted over `travelled_m` (`across`: plus
    how far a merge may have misplaced one sequence against the other)."""
    floor_m, floor_deg = (ACROSS_FLOOR_M, ACROSS_FLOOR_DEG) if across else (DRIFT_FLOOR_M, DRIFT_FLOOR_DEG)
    return floor_m + settings.drift_fraction * travelled_m, floor_deg + settings.drift_deg_per_m * travelled_m


def identity_in_reach(odometry: NDArray[np.float64], bound_m: float, bound_deg: float) -> bool:
    """Whether ICP from the identity could end within the drift bound of the odometry: the
    identity is no farther from it than the bound plus ICP's reach (the coarse stage's
    correspondence distance, IDENTITY_REACH_DEG); farther, its fit could not be accepted."""
    dt, da = (float(v[0]) for v in pose_errors(np.eye(4), odometry))
    return dt <= bound_m + ICP_STAGES[0][1] and da <= bound_deg + IDENTITY_REACH_DEG


def verify_candidate(candidate: LoopCandidate, poses: NDArray[np.float64], clouds: NodeClouds,
                     settings: LoopSettings = LoopSettings()) -> LoopCandidate:
    """Check one candidate by ICP of the two nodes' depth clouds (fills its evidence)."""
    target, source = clouds(candidate.earlier), clouds(candidate.later)
    if target is None or source is None or len(target) < 50 or len(source) < 50:
        candidate.reason = NEEDS_DEPTH
        return candidate
    odometry = np.linalg.inv(poses[candidate.earlier]) @ poses[candidate.later]
    refiner = clouds.refiner(candidate.earlier, settings)
    prepared = clouds.prepared(candidate.later, settings)
    bound_m, bound_deg = drift_bound(candidate.travelled_m, settings, candidate.across)
    best = refiner.refine(prepared, odometry)
    dt, da = (float(v[0]) for v in pose_errors(best.T, odometry))
    failed = not best.accepted or dt > bound_m or da > bound_deg
    if failed and identity_in_reach(odometry, bound_m, bound_deg):
        best = max(best, refiner.refine(prepared, np.eye(4)), key=lambda r: (r.fitness, -r.rmse))
        dt, da = (float(v[0]) for v in pose_errors(best.T, odometry))
    candidate.fitness, candidate.rmse_m = round(best.fitness, 4), round(best.rmse, 4)
    candidate.relative = np.round(best.T, 9).tolist()
    candidate.correction_m, candidate.correction_deg = round(dt, 4), round(da, 3)
    if not best.accepted:
        candidate.reason = f"ICP: {best.reason}"
    elif candidate.across and best.fitness < ACROSS_MIN_FITNESS:
        candidate.reason = f"ICP: fitness {best.fitness:.2f} < {ACROSS_MIN_FITNESS:.2f} (across sequences)"
    elif dt > bound_m or da > bound_deg:
        against = "the merge's placement" if candidate.across else "odometry"
        candidate.reason = (f"inconsistent with {against}: {dt:.2f} m / {da:.1f} deg from it, more than "
                            f"{bound_m:.2f} m / {bound_deg:.1f} deg can drift over "
                            f"{candidate.travelled_m:.1f} m")
    else:
        candidate.accepted = True
    return candidate


def verify_in_turn(candidates: list[LoopCandidate], poses: NDArray[np.float64], clouds: NodeClouds,
                   settings: LoopSettings, progress: Callable[[int, int], None] | None = None) -> None:
    """Verify the candidates, most alike first for each node, until one of the node's is
    accepted: the rest of that node's are left unchecked (one loop per node is what the pose
    graph needs; its neighbours close their own)."""
    closed: set[int] = set()
    for i, candidate in enumerate(candidates):
        if candidate.later in closed:
            candidate.reason = NOT_CHECKED
        elif verify_candidate(candidate, poses, clouds, settings).accepted:
            closed.add(candidate.later)
        if progress is not None:
            progress(i + 1, len(candidates))


def cycle_closes(a: LoopCandidate, b: LoopCandidate, poses: NDArray[np.float64],
                 arc: NDArray[np.float64], settings: LoopSettings) -> bool:
    """Whether two loops between the same two sequences agree: going out by one, along the
    later sequence's odometry, back by the other and along the earlier's odometry ends within
    the drift bound of both stretches of odometry."""
    odometry_earlier = np.linalg.inv(poses[a.earlier]) @ poses[b.earlier]
    odometry_later = np.linalg.inv(poses[a.later]) @ poses[b.later]
    cycle = (np.asarray(a.relative) @ odometry_later @ np.linalg.inv(np.asarray(b.relative))
             @ np.linalg.inv(odometry_earlier))
    dt, da = (float(v[0]) for v in pose_errors(cycle, np.eye(4)))
    bound_m, bound_deg = drift_bound(abs(arc[a.earlier] - arc[b.earlier]) + abs(arc[a.later] - arc[b.later]),
                                     settings)
    return dt <= bound_m and da <= bound_deg


def agree_across(candidates: list[LoopCandidate], graph: EmbeddingPoseGraph, arc: NDArray[np.float64],
                 settings: LoopSettings) -> None:
    """Keep a verified loop between two sequences only if ACROSS_AGREEING - 1 others between
    the same two, at other nodes, close a cycle with it (`cycle_closes`): no odometry links
    the sequences, so one ICP fit (a look-alike room) is not evidence enough."""
    groups: dict[tuple[int, int], list[LoopCandidate]] = {}
    for c in candidates:
        if c.across and c.accepted:
            groups.setdefault((int(graph.sequence[c.earlier]), int(graph.sequence[c.later])), []).append(c)
    for group in groups.values():
        changed = True
        while changed:
            kept = [c for c in group if c.accepted]
            changed = False
            for c in kept:
                partners = sum(o is not c and o.earlier != c.earlier and o.later != c.later
                               and cycle_closes(c, o, graph.poses, arc, settings) for o in kept)
                if partners + 1 < ACROSS_AGREEING:
                    c.accepted, changed = False, True
                    c.reason = (f"across sequences: {partners} of the {len(kept) - 1} other loops between "
                                f"them agree with it, {ACROSS_AGREEING - 1} needed")


def solve_loops(poses: NDArray[np.float64], chains: list[NDArray[np.int64]],
                candidates: list[LoopCandidate]) -> NDArray[np.float64]:
    """Optimise with the accepted loops; reject those the solution disagrees with and solve
    again (until none is left to reject). Fills each loop's residual and pose change."""
    optimised = poses
    while True:
        loops = [c for c in candidates if c.accepted]
        optimised = optimise_poses(poses, chains, [c.edge() for c in loops]) if loops else poses
        worst: LoopCandidate | None = None
        for c in loops:
            achieved = np.linalg.inv(optimised[c.earlier]) @ optimised[c.later]
            dt, da = (float(v[0]) for v in pose_errors(achieved, np.asarray(c.relative)))
            c.residual_m, c.residual_deg = round(dt, 4), round(da, 3)
            before = np.linalg.inv(poses[c.earlier]) @ poses[c.later]
            mt, md = (float(v[0]) for v in pose_errors(achieved, before))
            c.moved_m, c.turned_deg = round(mt, 4), round(md, 3)
            excess = max(dt / MAX_RESIDUAL_M, da / MAX_RESIDUAL_DEG)
            if excess > 1 and (worst is None or excess > max(worst.residual_m / MAX_RESIDUAL_M,  # type: ignore[operator]
                                                             worst.residual_deg / MAX_RESIDUAL_DEG)):  # type: ignore[operator]
                worst = c
        if worst is None:
            return optimised
        worst.accepted = False
        worst.reason = (f"inconsistent with the other loops: {worst.residual_m:.2f} m / "
                        f"{worst.residual_deg:.1f} deg off after optimisation")


def find_loops(graph: EmbeddingPoseGraph, sources: Sequence[PosedSequence] | None = None,
               settings: LoopSettings = LoopSettings(), progress: Callable[[int, int], None] | None = None
               ) -> tuple[NDArray[np.float64], list[LoopCandidate]]:
    """The optimised node poses and every candidate with its verdict (the map is not changed)."""
    arc = travelled(graph, sources)
    candidates = loop_candidates(graph, settings, arc=arc)
    clouds = NodeClouds(graph, sources)
    try:
        verify_in_turn(candidates, graph.poses, clouds, settings, progress)
    finally:
        clouds.close()
    agree_across(candidates, graph, arc, settings)
    return solve_loops(graph.poses, sequence_chains(graph), candidates), candidates


def corrected_trajectory(graph: EmbeddingPoseGraph, optimised: NDArray[np.float64],
                         source: PosedSequence | None) -> Trajectory:
    """The trajectory (in the sequence's own frame) that puts the nodes at `optimised`: every
    frame of `source` moved by the correction interpolated between the nodes around it (the
    correction of a node takes its frame's pose in the source to its optimised pose, so a map
    corrected before, whose poses are not its dataset's, is re-posed right), or just the
    nodes' poses when there is no source."""
    T = sequence_transform(graph.sequences[0]) if len(graph.sequences) == 1 else np.eye(4)
    if source is None:
        order = np.argsort(graph.timestamps, kind="stable")
        stamps = graph.timestamps[order]
        if len(stamps) > 1 and np.any(np.diff(stamps) <= 0):
            raise EpgError("two of the map's nodes share a stamp: their corrected poses cannot be told apart")
        return Trajectory(stamps, np.linalg.inv(T) @ optimised[order], "loop closure")
    table = source.pose_table()
    row_of = {int(f): r for r, f in enumerate(table.indices.tolist())}
    rows = np.array([row_of.get(int(f), -1) for f in graph.frame_index], np.int64)
    if (rows < 0).any():
        missing = int(graph.frame_index[rows < 0][0])
        raise EpgError(f"the map's dataset no longer has the pose of frame {missing}")
    C = correction_at(table.timestamps, table.timestamps[rows], T @ table.poses[rows], optimised)
    return Trajectory(table.timestamps, np.linalg.inv(T) @ C @ T @ table.poses, "loop closure")


def close_loops(graph: EmbeddingPoseGraph, sources: Sequence[PosedSequence] | None = None,
                settings: LoopSettings = LoopSettings(),
                progress: Callable[[int, int], None] | None = None) -> tuple[EmbeddingPoseGraph, LoopReport]:
    """The map with its loops closed, and the report. `sources`: the map's datasets (exact
    re-posing, as `epg correct` with the dataset), else the nodes move. A map with no
    verified loop comes back unchanged (the same object), its report saying NO_LOOPS."""
    start = time.perf_counter()
    optimised, candidates = find_loops(graph, sources, settings, progress)
    accepted = [c for c in candidates if c.accepted]
    report = LoopReport(len(graph), len(graph), len(candidates), len(accepted),
                        f"{len(accepted)} loops closed" if accepted else NO_LOOPS, candidates)
    if accepted:
        moved, _ = pose_changes(graph.poses, optimised)
        report.max_moved_m, report.mean_moved_m = round(float(moved.max()), 4), round(float(moved.mean()), 4)
        exact = sources is not None and len(graph.sequences) == 1
        if len(graph.sequences) > 1:
            fixed, correction = move_nodes(graph, optimised, "loop closure")
        else:
            trajectory = corrected_trajectory(graph, optimised, sources[0] if exact and sources else None)
            fixed, correction = correct_map(graph, trajectory, sources if exact else None)
        refollow(graph, fixed, sources if exact else None)
        report.nodes_after, report.correction = len(fixed), correction.to_dict()
        graph = fixed
    report.seconds = round(time.perf_counter() - start, 3)
    if accepted:
        graph.build[LOOPS_KEY] = {k: v for k, v in report.to_dict().items() if k != "loops"}
    return graph, report


LOOPS_ANSWER_MAX_NODES = 100_000
"""Largest map `loops_answer` searches: the search asks the map for every node's neighbours
from its decoded localization embeddings (20 GB of float32 at 10 M nodes, enough to stop a
server); a larger map's loops are `epg loops`' work, which shows its progress."""


def loops_answer(graph: EmbeddingPoseGraph) -> LoopsAnswer:
    """The loops `close_loops` would close on `graph` (with its dataset when at hand), as the
    API's answer; the map is not changed. A map of more than LOOPS_ANSWER_MAX_NODES nodes is
    refused (EpgError) before anything is read."""
    if len(graph) > LOOPS_ANSWER_MAX_NODES:
        raise EpgError(f"the map has {len(graph):,} nodes: a loop search here is limited to "
                       f"{LOOPS_ANSWER_MAX_NODES:,} (it searches from every node); run 'epg loops MAP'")
    sources = reachable_sources(graph)
    optimised, candidates = find_loops(graph, sources)
    moved, _ = pose_changes(graph.poses, optimised)
    accepted = sum(c.accepted for c in candidates)
    return LoopsAnswer(candidates=len(candidates), accepted=accepted,
                       message=f"{accepted} loops found" if accepted else NO_LOOPS,
                       max_moved_m=round(float(moved.max()), 4) if len(moved) else 0.0,
                       mean_moved_m=round(float(moved.mean()), 4) if len(moved) else 0.0,
                       loops=[LoopEntry(**asdict(c)) for c in candidates])  # type: ignore[typeddict-item]


class LiveLoops:
    """Loop closure of a growing map (a live map, each time its journal is folded): the nodes
    added since the last step join an iSAM2 pose graph (keyed by their stamps, odometry from
    their input poses), the loops they close are verified against the current estimate and
    folded in without solving from scratch, and the estimate comes back as a trajectory for
    the live map's correction (`LiveMap.correct`'s path)."""

    def __init__(self, settings: LoopSettings = LoopSettings(), depth_of: DepthOf | None = None) -> None:
        self.settings, self.depth_of = settings, depth_of
        self.pose_graph = IncrementalPoseGraph()
        self.keys: dict[float, int] = {}
        self.travelled: dict[int, float] = {}
        self.loops: list[LoopCandidate] = []

    def _add_nodes(self, graph: EmbeddingPoseGraph) -> set[int]:
        new = set()
        for node in np.argsort(graph.timestamps, kind="stable").tolist():
            stamp = float(graph.timestamps[node])
            if stamp in self.keys:
                continue
            key = len(self.keys)
            last = self.pose_graph.input.get(key - 1)
            step = 0.0 if last is None else float(np.linalg.norm(graph.poses[node, :3, 3] - last[:3, 3]))
            self.travelled[key] = self.travelled.get(key - 1, 0.0) + step
            self.keys[stamp] = key
            self.pose_graph.add_node(key, graph.poses[node])
            new.add(node)
        return new

    def step(self, graph: EmbeddingPoseGraph) -> tuple[Trajectory | None, list[LoopCandidate]]:
        """Fold `graph`'s new nodes and the loops they close; the corrected trajectory (None
        when no new loop was accepted) and this step's candidates."""
        new = self._add_nodes(graph)
        keys = np.array([self.keys[float(t)] for t in graph.timestamps], np.int64)
        estimate = self.pose_graph.poses()
        current = np.stack([estimate[int(k)] for k in keys]) if len(keys) else graph.poses
        arc = np.array([self.travelled[int(k)] for k in keys])
        candidates = [c for c in loop_candidates(graph, self.settings, arc=arc, one_stream=True)
                      if c.later in new]
        clouds = NodeClouds(graph, depth_of=self.depth_of)
        try:
            verify_in_turn(candidates, current, clouds, self.settings)
        finally:
            clouds.close()
        for candidate in candidates:
            if candidate.accepted:
                ends = int(keys[candidate.earlier]), int(keys[candidate.later])
                self.pose_graph.add_loop(LoopEdge(*ends, np.asarray(candidate.relative, np.float64)))
        self.loops += candidates
        if not any(c.accepted for c in candidates):
            return None, candidates
        estimate = self.pose_graph.poses()
        order = np.argsort(graph.timestamps, kind="stable")
        return Trajectory(graph.timestamps[order], np.stack([estimate[int(keys[n])] for n in order]),
                          "live loop closure"), candidates


def refollow(old: EmbeddingPoseGraph, new: EmbeddingPoseGraph,
             sources: Sequence[PosedSequence] | None) -> None:
    """What the map kept beside its nodes, made again for the re-posed nodes: thumbnails (when
    the frames are at hand), stored indexes and the verdict's thresholds."""
    if has_thumbnails(old) and sources is not None:
        attach_thumbnails(new, image_of=lambda n: sources[int(new.sequence[n])].frame(
            int(new.frame_index[n])).image())
    if any(k.startswith("index/") for k in old.extras):
        store_indexes(new, "auto")
    calibrate_and_store(new)
