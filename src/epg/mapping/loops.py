"""The pose graph of a map's nodes, optimised with GTSAM (docs/design.md section 29).

Odometry edges link each node to the next of its sequence (by stamp): the relative pose of
their input poses, trusted less the farther apart they are (`odometry_sigmas`: ODOMETRY_FRACTION
of the spacing plus a floor, in translation; ODOMETRY_DEG_PER_M per metre plus a floor, in
rotation). Loop edges are verified relative poses between a node and an earlier one, with a
Cauchy kernel (`LOOP_KERNEL`) so one wrong closure that slips through cannot bend the map. A
whole map is solved by Levenberg-Marquardt (`optimise_poses`); a live map folds each new node
and loop into iSAM2 (`IncrementalPoseGraph`), which relinearises only what the loop touches.
The optimised poses become a trajectory (`corrected_stamps`), which re-poses the map through
`epg.mapping.correct.correct_map`, the path `epg correct` takes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.frame import PosedSequence
from epg.data.trajectory import Trajectory
from epg.errors import EpgError
from epg.geometry.poses import rotation_angle
from epg.graph.epg import EmbeddingPoseGraph

ODOMETRY_FRACTION = 0.03
"""Odometry's translation sigma per metre between two nodes: one sigma at the top of a
realistic drift (1-3 %, 0.5-2 deg/m; docs/design.md section 29: 5 % and 2 deg/m let loops
that are off by a few cm bend RedKitchen more, 2 % and 1 deg/m hold back loops that undo a
steady 3 % drift)."""
ODOMETRY_DEG_PER_M = 1.5
ODOMETRY_FLOOR_M = 0.005
ODOMETRY_FLOOR_DEG = 0.2
LOOP_SIGMA_M = 0.05
LOOP_SIGMA_DEG = 2.0
"""A verified loop's sigmas (ICP of two depth views agrees to a few cm and a degree or two)."""
LOOP_KERNEL = 3.0
"""Cauchy kernel width, in sigmas of the loop edge."""
PRIOR_SIGMA = 1e-4
ISAM_EXTRA_UPDATES = 4
"""iSAM2 relinearises once per update (`relinearizeSkip` 1): a loop that moves many nodes
takes a few to settle."""


def _gtsam():  # type: ignore[no-untyped-def]
    try:
        import gtsam
    except ImportError:
        raise EpgError("loop closure needs gtsam: pip install 'epg[loops]'") from None
    return gtsam


@dataclass(frozen=True)
class LoopEdge:
    """A verified closure: `relative` = T_earlier^-1 T_later, measured between two nodes."""

    earlier: int
    later: int
    relative: NDArray[np.float64]
    sigma_m: float = LOOP_SIGMA_M
    sigma_deg: float = LOOP_SIGMA_DEG


def sequence_chains(graph: EmbeddingPoseGraph) -> list[NDArray[np.int64]]:
    """Each sequence's nodes in time order: the odometry chains of the pose graph."""
    chains = []
    for seq in np.unique(graph.sequence).tolist():
        nodes = np.flatnonzero(graph.sequence == seq)
        chains.append(nodes[np.argsort(graph.timestamps[nodes], kind="stable")].astype(np.int64))
    return chains


def odometry_sigmas(relative: NDArray[np.float64]) -> NDArray[np.float64]:
    """GTSAM Pose3 sigmas (rotation rad x3, translation m x3) of an odometry step `relative`."""
    distance = float(np.linalg.norm(relative[:3, 3]))
    turn = float(np.degrees(rotation_angle(relative[:3, :3])))
    sigma_t = ODOMETRY_FLOOR_M + ODOMETRY_FRACTION * distance
    sigma_r = np.radians(ODOMETRY_FLOOR_DEG + ODOMETRY_DEG_PER_M * distance + 0.02 * turn)
    return np.array([sigma_r] * 3 + [sigma_t] * 3)


def _between(gtsam, a: int, b: int, relative: NDArray[np.float64], sigmas: NDArray[np.float64],  # type: ignore[no-untyped-def]
             robust: bool = False):
    noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    if robust:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(LOOP_KERNEL), noise)
    return gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(relative), noise)


def _loop_factor(gtsam, edge: LoopEdge):  # type: ignore[no-untyped-def]
    sigmas = np.array([np.radians(edge.sigma_deg)] * 3 + [edge.sigma_m] * 3)
    return _between(gtsam, edge.earlier, edge.later, edge.relative, sigmas, robust=True)


def anchored_chains(chains: Sequence[NDArray[np.int64]], loops: Sequence[LoopEdge]) -> list[int]:
    """The chains whose first node is held by a prior: the first chain of each group the loops
    join (a merged map's sequences linked by loops between them). The others are placed by
    those loops, not by where the merge put them."""
    chain_of = {int(n): c for c, chain in enumerate(chains) for n in chain.tolist()}
    root = list(range(len(chains)))

    def find(c: int) -> int:
        while root[c] != c:
            c = root[c]
        return c

    for edge in loops:
        if edge.earlier in chain_of and edge.later in chain_of:
            a, b = find(chain_of[edge.earlier]), find(chain_of[edge.later])
            root[max(a, b)] = min(a, b)
    return [c for c in range(len(chains)) if find(c) == c]


def odometry_factors(poses: NDArray[np.float64], chains: Sequence[NDArray[np.int64]],  # type: ignore[no-untyped-def]
                     loops: Sequence[LoopEdge] = ()):
    """The factor graph of the chains: a prior holding the first node of each chain in
    `anchored_chains` and a between factor per consecutive pair."""
    gtsam = _gtsam()
    graph = gtsam.NonlinearFactorGraph()
    prior = gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)
    for c in anchored_chains(chains, loops):
        graph.add(gtsam.PriorFactorPose3(int(chains[c][0]), gtsam.Pose3(poses[chains[c][0]]), prior))
    for chain in chains:
        for a, b in zip(chain[:-1].tolist(), chain[1:].tolist()):
            relative = np.linalg.inv(poses[a]) @ poses[b]
            graph.add(_between(gtsam, a, b, relative, odometry_sigmas(relative)))
    return graph


def optimise_poses(poses: NDArray[np.float64], chains: Sequence[NDArray[np.int64]],
                   loops: Sequence[LoopEdge], max_iterations: int = 100) -> NDArray[np.float64]:
    """The node poses [N, 4, 4] that best explain the odometry and the loops (Levenberg-Marquardt
    from the input poses); nodes in no chain keep their pose."""
    gtsam = _gtsam()
    graph = odometry_factors(poses, chains, loops)
    for edge in loops:
        graph.add(_loop_factor(gtsam, edge))
    initial = gtsam.Values()
    nodes = sorted({int(n) for chain in chains for n in chain.tolist()})
    for n in nodes:
        initial.insert(n, gtsam.Pose3(poses[n]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    out = np.asarray(poses, dtype=np.float64).copy()
    for n in nodes:
        out[n] = result.atPose3(n).matrix()
    return out


class IncrementalPoseGraph:
    """A growing pose graph in iSAM2: `add_node` appends a node with its odometry edge to the
    previous one, `add_loop` folds a closure in; `poses()` is the current estimate."""

    def __init__(self, relinearize_skip: int = 1) -> None:
        gtsam = _gtsam()
        self._gtsam = gtsam
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = relinearize_skip  # GTSAM's 10 left a loop's pull half undone for 10 updates
        self.isam = gtsam.ISAM2(params)
        self.input: dict[int, NDArray[np.float64]] = {}
        self._last: int | None = None
        self._estimate: dict[int, NDArray[np.float64]] = {}

    def add_node(self, key: int, pose: NDArray[np.float64]) -> None:
        """Append node `key` at its input (odometry) pose."""
        gtsam = self._gtsam
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if self._last is None:
            prior = gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)
            factors.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(pose), prior))
            guess = pose
        else:
            relative = np.linalg.inv(self.input[self._last]) @ pose
            factors.add(_between(gtsam, self._last, key, relative, odometry_sigmas(relative)))
            guess = self._estimate[self._last] @ relative
        values.insert(key, gtsam.Pose3(guess))
        self.isam.update(factors, values)
        self.input[key], self._last, self._estimate[key] = np.asarray(pose, np.float64), key, guess

    def add_loop(self, edge: LoopEdge) -> None:
        factors = self._gtsam.NonlinearFactorGraph()
        factors.add(_loop_factor(self._gtsam, edge))
        self.isam.update(factors, self._gtsam.Values())
        for _ in range(ISAM_EXTRA_UPDATES):
            self.isam.update()
        self._refresh()

    def _refresh(self) -> None:
        values = self.isam.calculateEstimate()
        self._estimate = {k: values.atPose3(k).matrix() for k in self.input}

    def poses(self) -> dict[int, NDArray[np.float64]]:
        """Each node's current estimate, by key."""
        return dict(self._estimate)


def correction_at(stamps: NDArray[np.float64], node_stamps: NDArray[np.float64],
                  before: NDArray[np.float64], after: NDArray[np.float64]) -> NDArray[np.float64]:
    """The world-side corrections `C(t)` [len(stamps), 4, 4] (corrected = C @ input) at
    `stamps`, interpolated between the nodes' corrections `after @ before^-1` (positions
    linearly, rotations by slerp), held at the first and last node beyond them."""
    from scipy.spatial.transform import Rotation, Slerp

    order = np.argsort(node_stamps, kind="stable")
    t = node_stamps[order]
    C = after[order] @ np.linalg.inv(before[order])
    q = np.clip(np.asarray(stamps, np.float64), t[0], t[-1])
    out = np.tile(np.eye(4), (len(q), 1, 1))
    if len(t) == 1:
        out[:] = C[0]
        return out
    out[:, :3, :3] = Slerp(t, Rotation.from_matrix(C[:, :3, :3]))(q).as_matrix()
    out[:, :3, 3] = np.stack([np.interp(q, t, C[:, i, 3]) for i in range(3)], axis=1)
    return out


def pose_changes(before: NDArray[np.float64], after: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """How far (metres) and how much (degrees) each pose moved."""
    moved = np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1)
    turned = np.degrees(rotation_angle(np.einsum("nji,njk->nik", before[:, :3, :3], after[:, :3, :3])))
    return moved, turned


def _stamps(stamps: NDArray[np.float64], indices: NDArray[np.integer[Any]], nominal: bool
            ) -> NDArray[np.float64]:
    return indices.astype(np.float64) if nominal else stamps


def map_trajectory(graph: EmbeddingPoseGraph) -> Trajectory:
    """The map's node poses in time order as a trajectory: stamps are the frames' own, or
    their frame indices where the dataset has no stamps (all sequences of the map together,
    which must then not repeat a stamp)."""
    nominal = any(bool(d.get("timestamps_nominal")) for d in graph.sequences)
    stamps = _stamps(graph.timestamps, graph.frame_index, nominal)
    order = np.argsort(stamps, kind="stable")
    if len(order) > 1 and np.any(np.diff(stamps[order]) <= 0):
        raise EpgError("two of the map's nodes share a stamp (several sequences?): one trajectory "
                       "cannot hold them")
    return Trajectory(stamps[order], graph.poses[order], "map")


def dataset_trajectory(sequence: PosedSequence) -> Trajectory:
    """A dataset's frame poses as a trajectory (stamps as in `map_trajectory`)."""
    table = sequence.pose_table()
    stamps = _stamps(table.timestamps, table.indices, bool(sequence.timestamps_nominal))
    order = np.argsort(stamps, kind="stable")
    return Trajectory(stamps[order], table.poses[order], str(sequence.root))
