"""Session alignment: the transform that puts one session's map into another map's world frame,
found by the map's own re-localization (docs/design.md section 26).

1. Bundles of the session: its held-out runs (`epg.mapping.heldout`) and windows of
   `NODE_BUNDLE_WIDTH` consecutive nodes of each of its sequences, every one with its stored
   localization embeddings and its poses in the session's frame (the odometry).
2. Each bundle is re-localized in the map as `epg locate` re-localizes one (`bundle_relocalize`
   with the map's profile) and judged by the map's verdict (`assess`): its estimate and the
   bundle's own middle pose give one hypothesis of the transform.
3. Consensus (RANSAC): every bundle's hypothesis (and, with `scale`, similarities fitted to
   random triples) is scored by how many bundles it explains within the profile's vote sigma
   and angle; the agreeing bundles are fitted together (Umeyama on their positions and viewing
   directions, `fit_similarity`).
4. When both maps store a scene cloud, GICP of the session's cloud against the map's refines
   the transform (`IcpRefiner`, coarse to fine, bounded jump).
5. Otherwise the two maps' node images do (`epg.tasks.align_views`): essential matrices of
   session nodes against their nearest map nodes, the rotation and translation most of them
   agree on.

Known when at least MIN_AGREEING_BUNDLES agreeing bundles are each judged known by the map
and the scene clouds fit there, or (without clouds) when enough node images agree; otherwise the
sessions do not overlap (unknown) or nothing can tell (undetermined), and `require_overlap`
refuses. When neither clouds nor images verify it, the bundles' consensus alone (look-alike
worlds agree on a wrong transform) is `unverified`, undetermined, and accepted only when asked
for (`require_overlap(accept_unverified=True)`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.errors import EpgError
from epg.geometry.poses import fit_similarity, pose_errors, similarity_scale, transform_poses, translation
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import graph_scene_cloud
from epg.mapping.heldout import HELD_OUT_WIDTH
from epg.mapping.merge import check_comparable
from epg.tasks.align_views import ViewAlignment, align_by_views, rms
from epg.tasks.icp import IcpRefiner
from epg.tasks.profile import RelocProfile, map_profile
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import PoseEstimate, bundle_relocalize
from epg.tasks.verdict import Verdict, assess, held_out_frames

MIN_AGREEING_BUNDLES = 3
"""Agreeing bundles, each judged known, that an alignment needs."""
NODE_BUNDLE_WIDTH = HELD_OUT_WIDTH
NODE_BUNDLE_STEP = 2
"""Node windows start every this many nodes (they overlap: more bundles, same nodes)."""
AGREE_SIGMAS = 2.0
"""A bundle agrees with a transform within this many vote sigmas (position and angle): the
distance at which the bundle vote's non-maximum suppression separates modes."""
RANSAC_TRIPLES = 200
NULL_PAIRINGS = 100
"""Random pairings of the bundles' estimates with other bundles that measure chance agreement."""
MAX_CHANCE = 0.01
"""The consensus must be less likely than this under random pairings (its p-value)."""
ICP_STAGES = ((0.2, 1.0), (0.1, 0.3), (0.05, 0.1))
"""(voxel, correspondence cut-off) of the cloud refinement, metres, coarse first."""
ICP_MIN_FITNESS = 0.2
"""Share of the session's cloud that must lie on the map's (sessions overlap only in part)."""
ICP_MAX_JUMP = (1.0, 10.0)
"""Metres / degrees the cloud refinement may move the consensus transform."""
ALIGN_STATES = ("known", "unknown", "undetermined")
UNVERIFIED_REASON = ("{known} agreeing bundles are places the map knows, but neither scene clouds nor "
                     "node images ({images}) verify the transform: look-alike places agree on wrong "
                     "transforms (docs/design.md section 27)")


@dataclass(frozen=True)
class SessionBundle:
    """A short posed sequence of the session: localization embeddings and session-frame poses."""

    source: str
    """`held-out` or `nodes`."""
    embeddings: NDArray[np.float32]
    poses: NDArray[np.float64]


@dataclass
class BundleVote:
    """One bundle re-localized in the map."""

    bundle: SessionBundle
    middle: int
    estimate: PoseEstimate
    verdict: Verdict

    @property
    def session_pose(self) -> NDArray[np.float64]:
        return self.bundle.poses[self.middle]

    @property
    def hypothesis(self) -> NDArray[np.float64]:
        """The transform this bundle alone implies: map pose times inverse session pose."""
        return self.estimate.pose @ np.linalg.inv(self.session_pose)


@dataclass
class Alignment:
    """What `epg align` reports: the transform putting the session into the map's frame."""

    transform: NDArray[np.float64]
    """4x4 `[s R, t]`: session world coordinates to map world coordinates."""
    bundles: int
    agreeing: int
    """Bundles the transform explains within the vote kernel."""
    known: int
    """Agreeing bundles whose support reaches the map's bundle threshold."""
    residual_m: float
    """RMS position error of the agreeing bundles under the transform."""
    residual_deg: float
    verdict: str
    reason: str = ""
    icp: dict[str, Any] = field(default_factory=dict)
    """The cloud refinement: fitness, rmse, how far it moved the transform, accepted."""
    chance: float = float("nan")
    """The consensus's p-value under random pairings (`chance_of_agreement`; NaN when not
    needed: enough agreeing bundles are known, or there are no clouds to verify with)."""
    unverified: bool = False
    """The bundles alone would accept the transform, but neither scene clouds nor node images
    verified it (the verdict is then undetermined)."""
    views: dict[str, Any] = field(default_factory=dict)
    """The node images' alignment without clouds (`ViewAlignment.to_json`; {} when the images
    are not here or both maps have clouds)."""

    @property
    def verified_by(self) -> str | None:
        """`clouds` or `views`, or None when the alignment is not known."""
        if self.verdict != "known":
            return None
        return "views" if self.views.get("accepted") else "clouds"

    @property
    def scale(self) -> float:
        return similarity_scale(self.transform)

    def to_json(self) -> dict[str, Any]:
        return {"transform": self.transform.tolist(), "scale": round(self.scale, 6),
                "bundles": self.bundles, "agreeing_bundles": self.agreeing, "supported_bundles": self.known,
                "chance": round(self.chance, 4) if np.isfinite(self.chance) else None,
                "residual_m": round(self.residual_m, 4), "residual_deg": round(self.residual_deg, 3),
                "verdict": self.verdict, "reason": self.reason, "icp": self.icp,
                "views": self.views, "verified": self.verdict == "known", "verified_by": self.verified_by,
                "unverified": self.unverified}

    def require_overlap(self, accept_unverified: bool = False) -> Alignment:
        """This alignment, or EpgError (one line) when the sessions were not found to overlap;
        `accept_unverified`: also one the bundles agree on that neither scene clouds nor node
        images verified."""
        if self.verdict != "known" and not (accept_unverified and self.unverified):
            hint = " (--unverified accepts it)" if self.unverified else ""
            raise EpgError(f"cannot align the sessions ({self.verdict}): {self.reason}{hint}")
        return self


def session_bundles(session: EmbeddingPoseGraph, width: int = NODE_BUNDLE_WIDTH,
                    step: int = NODE_BUNDLE_STEP) -> list[SessionBundle]:
    """The session's held-out runs and windows of `width` consecutive nodes of each sequence."""
    out = []
    held = held_out_frames(session)
    if held is not None:
        embeddings, poses, runs = held
        for run in np.unique(runs).tolist():
            rows = np.flatnonzero(runs == run)
            if len(rows) >= 2:
                out.append(SessionBundle("held-out", embeddings[rows], poses[rows]))
    vectors = np.asarray(session.embedding("localization"), dtype=np.float32)
    for seq in np.unique(session.sequence).tolist():
        nodes = np.flatnonzero(session.sequence == seq)
        nodes = nodes[np.argsort(session.timestamps[nodes], kind="stable")]
        for start in range(0, max(len(nodes) - width, 0) + 1, step):
            rows = nodes[start:start + width]
            if len(rows) >= 2:
                out.append(SessionBundle("nodes", vectors[rows], session.poses[rows]))
    return out


def relocalize_bundles(search: MapSearch, bundles: list[SessionBundle], profile: RelocProfile
                       ) -> list[BundleVote]:
    """Each bundle re-localized in the map and judged by its verdict, as `epg locate` does."""
    votes = []
    for bundle in bundles:
        result = bundle_relocalize(search, bundle.embeddings, bundle.poses,
                                   profile.bundle_config(len(bundle.poses)))
        votes.append(BundleVote(bundle, result.middle, result.estimate,
                                assess(search.graph, result.estimate, profile)))
    return votes


def _explained(T: NDArray[np.float64], votes: list[BundleVote], profile: RelocProfile
               ) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    """Which bundles `T` explains (position within sigma_xyz, direction within sigma_ang) and
    each one's position and angle error."""
    moved = transform_poses(T, np.stack([v.session_pose for v in votes]))
    dxyz, dang = pose_errors(moved, np.stack([v.estimate.pose for v in votes]))
    return ((dxyz <= AGREE_SIGMAS * profile.sigma_xyz) & (dang <= AGREE_SIGMAS * profile.sigma_ang_deg),
            dxyz, dang)


def _fit(votes: list[BundleVote], members: NDArray[np.bool_], scale: bool) -> NDArray[np.float64]:
    chosen = [v for v, m in zip(votes, members) if m]
    source = np.stack([v.session_pose for v in chosen])
    target = np.stack([v.estimate.pose for v in chosen])
    return fit_similarity(source[:, :3, 3], target[:, :3, 3],
                          directions=(source[:, :3, 2], target[:, :3, 2]),
                          with_scale=scale and len(chosen) >= 3)


def consensus(votes: list[BundleVote], profile: RelocProfile, scale: bool = False, seed: int = 0
              ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """RANSAC over the bundles' hypotheses: the transform explaining the most bundles (ties:
    the smallest position error), refitted on the bundles it explains, and those bundles."""
    hypotheses = [v.hypothesis for v in votes]
    if scale and len(votes) >= 3:
        rng = np.random.default_rng(seed)
        for _ in range(RANSAC_TRIPLES):
            pick = np.zeros(len(votes), bool)
            pick[rng.choice(len(votes), 3, replace=False)] = True
            hypotheses.append(_fit(votes, pick, True))
    best, best_key = np.eye(4), (-1, 0.0)
    for T in hypotheses:
        members, dxyz, _ = _explained(T, votes, profile)
        key = (int(members.sum()), -float(dxyz[members].sum()))
        if key > best_key:
            best, best_key = T, key
    members, _, _ = _explained(best, votes, profile)
    for _ in range(3):
        if members.sum() < 2:
            break
        refit = _fit(votes, members, scale)
        again, _, _ = _explained(refit, votes, profile)
        best = refit
        if np.array_equal(again, members):
            break
        members = again
    return best, members


def refine_with_clouds(session: EmbeddingPoseGraph, target: EmbeddingPoseGraph, T: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """GICP of the session's scene cloud onto the map's from `T`; the refined transform when
    the refinement is accepted (else `T`) and what it did ({} without both clouds). The cloud
    is refined about its centroid, so the jump limit bounds how far the session moves, not
    how far the transform's origin swings."""
    mine, theirs = graph_scene_cloud(session), graph_scene_cloud(target)
    if mine is None or theirs is None or len(mine) < 10 or len(theirs) < 10:
        return T, {}
    s = similarity_scale(T)
    centre = s * mine.points.astype(np.float64).mean(axis=0)
    rigid = T @ np.diag([1 / s, 1 / s, 1 / s, 1.0]) @ translation(centre)
    refiner = IcpRefiner(theirs.points, stages=ICP_STAGES, min_fitness=ICP_MIN_FITNESS,
                         inlier_distance=ICP_STAGES[-1][0], max_jump_m=ICP_MAX_JUMP[0],
                         max_jump_deg=ICP_MAX_JUMP[1], max_iterations=30)
    result = refiner.refine(s * mine.points.astype(np.float64) - centre, rigid)
    moved_m, moved_deg = result.jump
    report = {"fitness": round(result.fitness, 4), "rmse_m": round(result.rmse, 4),
              "moved_m": round(moved_m, 4), "moved_deg": round(moved_deg, 3),
              "accepted": bool(result.accepted), "reason": result.reason}
    if not result.accepted:
        return T, report
    return result.T @ translation(-centre) @ np.diag([s, s, s, 1.0]), report


def align_sessions(session: EmbeddingPoseGraph, target: EmbeddingPoseGraph, scale: bool = False,
                   clouds: bool = True, search: MapSearch | None = None,
                   profile: RelocProfile | None = None, views: bool = True, progress: bool = False
                   ) -> Alignment:
    """The transform putting `session` into `target`'s world frame (with `scale`, a similarity,
    for maps from monocular or NeRF poses), from the target's re-localization of the session's
    bundles; `clouds`: refine (and verify) by ICP when both maps store a scene cloud; `views`:
    otherwise by the two maps' node images (`align_views`; `progress`: a bar on stderr while
    they are matched). The verdict says whether the sessions overlap (`require_overlap`
    refuses otherwise)."""
    check_comparable(target, session, "localization")
    search = search or MapSearch(target)
    profile = profile or map_profile(target)
    bundles = session_bundles(session)
    if not bundles:
        raise EpgError("the session has no bundles to align (it needs at least 2 nodes)")
    votes = relocalize_bundles(search, bundles, profile)
    known_votes = [v for v in votes if v.verdict.known]
    pool = known_votes if len(known_votes) >= MIN_AGREEING_BUNDLES else votes
    T, _ = consensus(pool, profile, scale)
    members, _, _ = _explained(T, votes, profile)
    known = sum(bool(v.verdict.known) for v, m in zip(votes, members) if m)
    both_clouds = clouds and graph_scene_cloud(session) is not None and graph_scene_cloud(target) is not None
    needs_chance = both_clouds and known < MIN_AGREEING_BUNDLES
    chance = chance_of_agreement(pool, profile) if needs_chance else float("nan")
    state, reason = _alignment_state(votes, int(members.sum()), known, chance, both_clouds)
    alignment = Alignment(T, len(votes), 0, known, float("nan"), float("nan"), state, reason, chance=chance)
    if both_clouds:
        _verify_by_clouds(alignment, session, target)
    else:
        by_views = align_by_views(session, target, search, scale, progress) if views else None
        _verify_by_views(alignment, by_views)
    members, dxyz, dang = _explained(alignment.transform, votes, profile)
    alignment.agreeing = int(members.sum())
    alignment.residual_m, alignment.residual_deg = rms(dxyz[members]), rms(dang[members])
    return alignment


def _verify_by_clouds(alignment: Alignment, session: EmbeddingPoseGraph, target: EmbeddingPoseGraph) -> None:
    """A known alignment refined by ICP of the scene clouds, unknown when they do not fit."""
    if alignment.verdict != "known":
        return
    alignment.transform, alignment.icp = refine_with_clouds(session, target, alignment.transform)
    if not alignment.icp.get("accepted"):
        alignment.verdict = "unknown"
        alignment.reason = (f"the bundles agree on a transform but the scene clouds do not fit there "
                            f"({alignment.icp.get('reason')})")


def _verify_by_views(alignment: Alignment, by_views: ViewAlignment | None) -> None:
    """Without clouds: the node images' transform when enough of them agree (known), else what
    the bundles found, unverified when they alone would accept it."""
    if by_views is not None:
        alignment.views = by_views.to_json()
        if by_views.accepted:
            alignment.transform, alignment.verdict, alignment.reason = by_views.transform, "known", ""
            return
    images = "no node images" if by_views is None else by_views.reason
    if alignment.verdict == "known":
        alignment.verdict, alignment.unverified = "undetermined", True
        alignment.reason = UNVERIFIED_REASON.format(known=alignment.known, images=images)
    else:
        alignment.reason += f" ({images})"


def _agreement_counts(session: NDArray[np.float64], found: NDArray[np.float64], profile: RelocProfile
                      ) -> NDArray[np.int64]:
    """[n] how many bundles the hypothesis of each bundle explains, for session poses [n, 4, 4]
    paired with map estimates [n, 4, 4]."""
    H = found @ np.linalg.inv(session)
    predicted = H[:, None] @ session[None]
    dxyz = np.linalg.norm(predicted[..., :3, 3] - found[None, :, :3, 3], axis=-1)
    cos = np.einsum("hnij,nij->hn", predicted[..., :3, :3], found[..., :3, :3])
    dang = np.degrees(np.arccos(np.clip((cos - 1) / 2, -1, 1)))
    ok = (dxyz <= AGREE_SIGMAS * profile.sigma_xyz) & (dang <= AGREE_SIGMAS * profile.sigma_ang_deg)
    return ok.sum(axis=1)


def chance_of_agreement(votes: list[BundleVote], profile: RelocProfile, pairings: int = NULL_PAIRINGS,
                        seed: int = 0) -> float:
    """The consensus's p-value: the share of random pairings of the bundles' map estimates with
    the session's bundles under which some bundle's hypothesis explains as many bundles as the
    true pairing's best. A small map (or one far smaller than the session's kernel) lets
    unrelated estimates agree by chance; this measures how often."""
    session = np.stack([v.session_pose for v in votes])
    found = np.stack([v.estimate.pose for v in votes])
    observed = int(_agreement_counts(session, found, profile).max())
    rng = np.random.default_rng(seed)
    null = [int(_agreement_counts(session, found[rng.permutation(len(votes))], profile).max())
            for _ in range(pairings)]
    return (1 + sum(n >= observed for n in null)) / (1 + pairings)


def _alignment_state(votes: list[BundleVote], agreeing: int, known: int, chance: float, clouds: bool
                     ) -> tuple[str, str]:
    """Known when MIN_AGREEING_BUNDLES agreeing bundles are places the map knows, or (with both
    scene clouds, which must then fit) when the agreement is unlikely by chance; why not."""
    if all(v.verdict.known is None for v in votes):
        return "undetermined", f"the map cannot tell known from unknown places ({votes[0].verdict.reason})"
    if known >= MIN_AGREEING_BUNDLES or (clouds and chance <= MAX_CHANCE):
        return "known", ""
    why = (f"only {known} of {len(votes)} session bundles agree on one transform and are places the map "
           f"knows ({MIN_AGREEING_BUNDLES} needed)")
    if clouds:
        why += (f", and random pairings of the {agreeing} agreeing bundles' estimates agree as well "
                f"{chance:.0%} of the time (at most {MAX_CHANCE:.0%})")
    return "unknown", why + ": the sessions do not seem to overlap"
