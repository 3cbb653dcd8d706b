"""Re-localization after a reboot (paper Sec. IV-E): simple, bundle (Spatial Gaussian Votes),
ICP and ICP-bundle.

- simple: the top-1 image-query node is the estimate (its pose, a pose that was visited);
- bundle: `K_b` successive query frames with local odometry `T_i` (poses in any odometry
  frame), `K_c` candidates each; every candidate pose `C` of frame i becomes a vote for the
  middle frame: `V = C inv(T_i) T_mid`. A vote's score is the sum over all votes of
  `exp(-|dx|^2 / 2 sigma_xyz^2) exp(-dang^2 / 2 sigma_ang^2)` (dang: angle between viewing
  directions, the paper's theta-phi space); the best-scored vote is the estimate and its
  score (divided by the total vote weight: the share of votes that agree) the confidence;
  distinct modes (non-maximum suppression) rank the R@K estimates;
- icp / icp-bundle: each candidate refined by ICP of the frame's depth against the scene
  before ranking / voting (see `epg.tasks.icp`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from epg import checks
from epg.errors import ConfigError
from epg.graph.epg import EmbeddingPoseGraph
from epg.presets import INDOOR, OUTDOOR, environment_of_build
from epg.tasks.index import SearchResult
from epg.tasks.query import MapSearch

INDOOR_SIGMA_XYZ = INDOOR.sigma_xyz
OUTDOOR_SIGMA_XYZ = OUTDOOR.sigma_xyz
SIGMA_ANG_DEG = 20.0
SCORE_TEMPERATURE = 0.02
"""`score` weighting: a candidate 0.02 below its frame's best cosine counts e^-1 as much."""
CONSISTENCY_ANGLE_DEG = 30.0
"""`place_consistency`: nodes within this viewing angle of a placed frame (the coarse recall angle)."""
BRUTE_FORCE_POSES = 64
"""`facing_nodes` compares at most this many poses with every map position; more build a k-d tree."""


@dataclass(frozen=True)
class BundleConfig:
    k_b: int = 15
    """Frames in a bundle."""
    k_c: int = 5
    """Candidates per frame."""
    sigma_xyz: float = INDOOR_SIGMA_XYZ
    sigma_ang_deg: float = SIGMA_ANG_DEG
    estimate: str = "mean"
    """`best`: the best-scored vote (paper); `mean` (default): the vote-score weighted mean of
    the votes within one sigma of it (a mean-shift step)."""
    modes: int = 5
    """Distinct modes returned for Recall@K."""
    weighting: str = "rank"
    """Vote weights: `uniform` (paper), `rank` (default: 1 / (1 + retrieval rank) of the
    candidate, so a frame's best match counts most and a sparse map's far-off 5th candidates
    do not outvote it), or `score` (softmax of each frame's cosine scores, SCORE_TEMPERATURE)."""
    stride: int = 1
    """Use every `stride`-th frame of the query sequence in a bundle (1: K_b consecutive frames,
    as the paper). Protocols space bundle frames about 1/3 s apart: consecutive 30 Hz frames
    are near duplicates whose retrieval errors agree, which voting cannot correct."""

    def __post_init__(self) -> None:
        checks.count("k_b", self.k_b)
        checks.count("k_c", self.k_c, 1, 1000)
        checks.positive("sigma_xyz", self.sigma_xyz)
        checks.in_range("sigma_ang_deg", self.sigma_ang_deg, 0, 180, low_open=True)
        checks.count("modes", self.modes)
        checks.count("stride", self.stride)
        if self.estimate not in ("best", "mean"):
            raise ConfigError(f"estimate must be 'best' or 'mean', got {self.estimate!r}")
        if self.weighting not in ("uniform", "rank", "score"):
            raise ConfigError(f"weighting must be uniform, rank or score, got {self.weighting!r}")


CONFIDENCE_SCALE = ("share of the rank-weighted candidate votes (one frame's top-k, or every "
                    "frame's top-k for a bundle) that agree with the estimate within the vote "
                    "kernel (sigma_xyz, 20 deg), in [0, 1]")
"""What `PoseEstimate.confidence` means, the same for every method."""
RAW_SCORE_KIND = {"simple": "cosine", "icp": "cosine", "bundle": "vote score",
                  "icp-bundle": "vote score"}


@dataclass
class PoseEstimate:
    """An estimated T_world_cam with a confidence on one scale for every method
    (CONFIDENCE_SCALE) and the method's own raw score beside it (cosine for simple and icp,
    Spatial Gaussian Vote score for bundles)."""

    pose: NDArray[np.float64]
    confidence: float
    method: str
    node: int = -1
    """Map node the estimate comes from (-1 when it is a blend)."""
    refined: bool = False
    raw_score: float = float("nan")
    appearance: float = float("nan")
    """How well the query's frames match the map one by one: the top cosine of an image, the
    median of its frames' top cosines for a bundle."""
    consistency: float = float("nan")
    """Bundles: how well the frames match the map's nodes where this estimate puts them
    (`place_consistency`; the verdict's second test)."""

    def to_json(self) -> dict[str, Any]:
        return {"method": self.method, "confidence": round(float(self.confidence), 4),
                "confidence_scale": CONFIDENCE_SCALE, "raw_score": float(self.raw_score),
                "raw_score_kind": RAW_SCORE_KIND.get(self.method, "score"),
                "appearance": float(self.appearance) if np.isfinite(self.appearance) else None,
                "consistency": float(self.consistency) if np.isfinite(self.consistency) else None,
                "node": self.node,
                "refined": self.refined, "position": self.pose[:3, 3].tolist(),
                "pose": self.pose.tolist()}


def rank_weights(ranks: ArrayLike) -> NDArray[np.float64]:
    """Vote weight of a candidate by its retrieval rank (0 = best): 1 / (1 + rank)."""
    return 1.0 / (1.0 + np.asarray(ranks, dtype=np.float64))


def agreement(poses: ArrayLike, sigma_xyz: float, sigma_ang_deg: float = SIGMA_ANG_DEG,
              weights: ArrayLike | None = None) -> NDArray[np.float64]:
    """[n] share in [0, 1] of the (weighted) votes `poses` [n, 4, 4] that agree with each one
    (the vote kernel, 1 for itself): the confidence scale of every method."""
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    return np.clip(vote_scores(P, sigma_xyz, sigma_ang_deg, w) / max(float(w.sum()), 1e-12), 0.0, 1.0)


def set_confidences(estimates: list[PoseEstimate], sigma_xyz: float) -> None:
    """Confidence of ranked single-image estimates (best first): their rank-weighted agreement."""
    if estimates:
        shares = agreement(np.stack([e.pose for e in estimates]), sigma_xyz,
                           weights=rank_weights(np.arange(len(estimates))))
        for est, share in zip(estimates, shares):
            est.confidence = float(share)


@dataclass
class BundleResult:
    modes: list[PoseEstimate]
    votes: NDArray[np.float64]
    """[K_b * K_c, 4, 4] candidate poses moved to the middle frame."""
    scores: NDArray[np.float64]
    """[K_b * K_c] vote scores."""
    middle: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def estimate(self) -> PoseEstimate:
        return self.modes[0]


def move_to_middle(candidates: ArrayLike, odometry: ArrayLike, middle: int) -> NDArray[np.float64]:
    """Votes `C inv(T_i) T_mid` for candidates [K_b, K_c, 4, 4] and odometry poses [K_b, 4, 4]."""
    C = np.asarray(candidates, dtype=np.float64)
    T = np.asarray(odometry, dtype=np.float64)
    to_mid = np.linalg.inv(T) @ T[middle]
    return C @ to_mid[:, None]


def vote_scores(votes: ArrayLike, sigma_xyz: float, sigma_ang_deg: float,
                weights: ArrayLike | None = None) -> NDArray[np.float64]:
    """Sum of Gaussian kernels in position and viewing direction over all (weighted) votes."""
    V = np.asarray(votes, dtype=np.float64).reshape(-1, 4, 4)
    p, d = V[:, :3, 3], V[:, :3, 2]
    d2 = np.sum((p[:, None] - p[None]) ** 2, axis=-1)
    cos = np.clip(d @ d.T, -1.0, 1.0)
    ang = np.arccos(cos)
    kernel = np.exp(-d2 / (2 * sigma_xyz**2)) * np.exp(-ang**2 / (2 * np.radians(sigma_ang_deg) ** 2))
    w = np.ones(len(V)) if weights is None else np.asarray(weights, dtype=np.float64)
    return kernel @ w


def distinct_modes(votes: NDArray[np.float64], scores: NDArray[np.float64], count: int,
                   min_distance: float, min_angle_deg: float) -> list[int]:
    """Indices of the best votes, skipping any within `min_distance` and `min_angle_deg` of a
    better one already taken (non-maximum suppression)."""
    order = np.argsort(-scores, kind="stable")
    taken: list[int] = []
    for i in order:
        p, d = votes[i, :3, 3], votes[i, :3, 2]
        close = any(np.linalg.norm(p - votes[j, :3, 3]) < min_distance
                    and np.degrees(np.arccos(np.clip(d @ votes[j, :3, 2], -1, 1))) < min_angle_deg
                    for j in taken)
        if not close:
            taken.append(int(i))
            if len(taken) == count:
                break
    return taken


def blend_near(votes: NDArray[np.float64], scores: NDArray[np.float64], centre: int, sigma_xyz: float,
               sigma_ang_deg: float) -> NDArray[np.float64]:
    """Score-weighted mean pose of the votes within one sigma of vote `centre`."""
    from scipy.spatial.transform import Rotation

    c = votes[centre]
    near = (np.linalg.norm(votes[:, :3, 3] - c[:3, 3], axis=1) <= sigma_xyz) & (
        np.degrees(np.arccos(np.clip(votes[:, :3, 2] @ c[:3, 2], -1, 1))) <= sigma_ang_deg)
    w = scores[near] / scores[near].sum()
    T = np.eye(4)
    T[:3, 3] = w @ votes[near, :3, 3]
    T[:3, :3] = Rotation.from_matrix(votes[near, :3, :3]).mean(weights=w).as_matrix()
    return T


def bundle_estimate(candidates: ArrayLike, odometry: ArrayLike, config: BundleConfig = BundleConfig(),
                    candidate_nodes: ArrayLike | None = None, method: str = "bundle",
                    middle: int | None = None, candidate_scores: ArrayLike | None = None,
                    ) -> BundleResult:
    """Spatial Gaussian Votes over a bundle: candidates [K_b, K_c, 4, 4] (NaN rows = no
    candidate), odometry [K_b, 4, 4]; votes are for frame `middle` (default K_b // 2)."""
    C = np.asarray(candidates, dtype=np.float64)
    middle = C.shape[0] // 2 if middle is None else int(middle)
    votes = move_to_middle(C, odometry, middle).reshape(-1, 4, 4)
    nodes = (np.full(votes.shape[0], -1) if candidate_nodes is None
             else np.asarray(candidate_nodes).reshape(-1))
    rank = np.tile(np.arange(C.shape[1]), C.shape[0])
    if config.weighting == "rank":
        weights = rank_weights(rank)
    elif config.weighting == "score" and candidate_scores is not None:
        s = np.asarray(candidate_scores, dtype=np.float64)
        weights = np.exp((s - np.nanmax(s, axis=1, keepdims=True)) / SCORE_TEMPERATURE).reshape(-1)
        weights = np.nan_to_num(weights)
    else:
        weights = np.ones(len(rank))
    valid = np.isfinite(votes).all(axis=(1, 2))
    votes, nodes, weights = votes[valid], nodes[valid], weights[valid]
    scores = vote_scores(votes, config.sigma_xyz, config.sigma_ang_deg, weights)
    picks = distinct_modes(votes, scores, config.modes, 2 * config.sigma_xyz, 2 * config.sigma_ang_deg)
    modes = []
    for mode_rank, i in enumerate(picks):
        pose = votes[i]
        if config.estimate == "mean":
            pose = blend_near(votes, scores, i, config.sigma_xyz, config.sigma_ang_deg)
        modes.append(PoseEstimate(pose, float(scores[i]) / max(float(weights.sum()), 1e-12), method,
                                  int(nodes[i]) if config.estimate == "best" or mode_rank else -1,
                                  raw_score=float(scores[i])))
    return BundleResult(modes, votes, scores, middle)


def candidates_of(search: MapSearch, embeddings: NDArray[np.float32], k: int,
                  modality: str = "localization") -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Top-k node ids [n, k] of each embedding row (-1 where the map has fewer nodes) and their
    cosine scores (NaN there)."""
    return padded_candidates(search.index(modality).search(embeddings, k), k)


def padded_candidates(result: SearchResult, k: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """A search's first `k` ids [n, k] and scores of each row, padded with -1 and NaN where it
    found fewer."""
    result = SearchResult(result.scores[:, :k], result.ids[:, :k])
    ids = np.full((len(result.ids), k), -1, np.int64)
    scores = np.full((len(result.ids), k), np.nan)
    ids[:, : result.ids.shape[1]] = result.ids
    scores[:, : result.ids.shape[1]] = result.scores
    return ids, scores


def node_poses(search: MapSearch, ids: NDArray[np.int64]) -> NDArray[np.float64]:
    """Poses [..., 4, 4] of node ids (NaN where id is -1)."""
    return pose_matrices(search.graph, ids)


def pose_matrices(graph: EmbeddingPoseGraph, ids: ArrayLike) -> NDArray[np.float64]:
    """Poses [..., 4, 4] of node ids (NaN where id is -1), made from those nodes' stored rows
    only (`EmbeddingPoseGraph.node_poses`): `graph.poses` would make and keep every node's
    matrix (1.28 GB at 10 M nodes)."""
    picked = np.asarray(ids, dtype=np.int64)
    poses = graph.node_poses(np.maximum(picked, 0).reshape(-1)).matrices().reshape(*picked.shape, 4, 4)
    poses[picked < 0] = np.nan
    return poses


def simple_estimates(search: MapSearch, embedding: NDArray[np.float32], k: int = 5,
                     sigma_xyz: float = INDOOR_SIGMA_XYZ) -> list[PoseEstimate]:
    """The top-k nodes of an image query (its localization embedding) as ranked estimates;
    confidence: their rank-weighted agreement (`agreement`), raw score: the cosine."""
    hits = search.search("localization", np.atleast_2d(embedding), k)[0]
    top = hits[0].score if hits else float("nan")
    poses = pose_matrices(search.graph, [h.node for h in hits])
    estimates = [PoseEstimate(pose, 0.0, "simple", h.node, raw_score=h.score, appearance=top)
                 for pose, h in zip(poses, hits, strict=True)]
    set_confidences(estimates, sigma_xyz)
    return estimates


Refine = Callable[[int, NDArray[np.float64]], tuple[NDArray[np.float64], bool]]
"""(frame position in the bundle, initial pose) -> (refined pose, whether refinement succeeded)."""


def bundle_relocalize(search: MapSearch, embeddings: NDArray[np.float32], odometry: ArrayLike,
                      config: BundleConfig = BundleConfig(), refine: Refine | None = None,
                      middle: int | None = None, found: SearchResult | None = None) -> BundleResult:
    """Bundle (or, with `refine`, ICP-bundle) re-localization of frame `middle` of a bundle
    given each frame's localization embedding [K_b, d] and odometry poses [K_b, 4, 4];
    `found`: the frames' localization search already made (at least `config.k_c` a frame, the
    verdict's calibration searches all its frames at once), else `search`'s index is asked."""
    ids, scores = candidates_of(search, embeddings, config.k_c) if found is None else \
        padded_candidates(found, config.k_c)
    candidates = node_poses(search, ids)
    refined = 0
    if refine is not None:
        for i in range(candidates.shape[0]):
            for j in range(candidates.shape[1]):
                if ids[i, j] >= 0:
                    candidates[i, j], ok = refine(i, candidates[i, j])
                    refined += int(ok)
    result = bundle_estimate(candidates, odometry, config, ids,
                             "icp-bundle" if refine is not None else "bundle", middle, scores)
    result.extra["refined"] = refined
    top = scores[:, 0][np.isfinite(scores[:, 0])]
    radius = environment_of_build(search.graph.build, search.graph.grid.dl).coarse_m
    for mode in result.modes:
        if len(top):
            mode.appearance = float(np.median(top))
        mode.consistency = place_consistency(search, embeddings, odometry, mode.pose, result.middle, radius)
    return result


def place_consistency(search: MapSearch, embeddings: NDArray[np.float32], odometry: ArrayLike,
                      pose: NDArray[np.float64], middle: int, radius_m: float,
                      angle_deg: float = CONSISTENCY_ANGLE_DEG) -> float:
    """Do a bundle's frames look like the map where `pose` (the estimate of frame `middle`)
    puts them? The mean over the frames of the best cosine between the frame's embedding and
    the map's nodes within `radius_m` and `angle_deg` of the frame's pose so placed (0 for a
    frame with no node there). Votes that agree by chance (a place that resembles the map)
    put most frames where the map's nodes look otherwise, or where it has none; a correct
    estimate puts them beside nodes that look like them, even when another node won their
    retrieval (docs/design.md section 30)."""
    graph = search.graph
    if not len(graph):
        return float("nan")
    T = np.asarray(odometry, dtype=np.float64)
    placed = pose @ np.linalg.inv(T[middle]) @ T
    x = np.asarray(embeddings, dtype=np.float32)
    best = np.zeros(len(T))
    for i, near in enumerate(facing_nodes(graph, placed, radius_m, angle_deg)):
        if len(near):
            nodes = graph.embedding_rows("localization", near)
            best[i] = max(0.0, float(np.max(nodes @ x[i])))
    return float(np.mean(best))


def facing_nodes(graph: EmbeddingPoseGraph, poses: NDArray[np.float64], radius_m: float, angle_deg: float
                 ) -> list[NDArray[np.int64]]:
    """For each of `poses` [n, 4, 4] (in the map's world), the nodes within `radius_m` of it viewing
    within `angle_deg` of its direction. Reads the positions and the candidates' rotations only
    (no [N, 4, 4] poses); a few poses (a bundle's frames) are compared with every position, more
    go through a k-d tree (an alignment's session)."""
    positions = graph.positions
    if len(poses) > BRUTE_FORCE_POSES:
        near = [np.asarray(found, np.int64)
                for found in cKDTree(positions).query_ball_point(poses[:, :3, 3], radius_m)]
    else:
        near = [np.flatnonzero(np.linalg.norm(positions - p[:3, 3], axis=1) <= radius_m) for p in poses]
    facing = np.cos(np.radians(angle_deg))
    out = []
    for pose, candidates in zip(poses, near):
        views = np.asarray(graph.rotations[candidates][:, :, 2], dtype=np.float64).reshape(-1, 3)
        out.append(candidates[views @ pose[:3, 2] >= facing])
    return out
