"""One re-localization profile per map: the settings every re-localization of a map uses.

`epg build` resolves the profile once (`resolve_profile`: the vote sigma from the map's
environment scaled to its cell, the bundle weighting, candidates per frame, stride, bundle
size, vote estimate, index kind and the method rule) and stores it in the map beside the
known/unknown thresholds, which are calibrated under exactly this profile
(`epg.tasks.verdict`). `epg locate`, the `locate_*` calls, the server and the eval protocols
read it (`map_profile`); a flag or request field overrides one field (`override`), and the
verdict is then recalibrated for the changed profile (docs/design.md section 21).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from epg.errors import EpgError
from epg.graph.epg import PROFILE_KEY, EmbeddingPoseGraph
from epg.presets import Environment, environment_of_build
from epg.tasks.index import INDEX_KINDS
from epg.tasks.relocalize import SIGMA_ANG_DEG, BundleConfig

BUNDLE_SPACING_S = 1 / 3
"""Seconds between the frames of a bundle taken from a sequence (docs/design.md section 21)."""
CALIBRATED_FIELDS = ("sigma_xyz", "sigma_ang_deg", "weighting", "candidates", "estimate")
"""Fields the bundle support depends on: changing one recalibrates the verdict."""


@dataclass(frozen=True)
class RelocProfile:
    """How a map re-localizes: read by every caller, stored with the map."""

    sigma_xyz: float
    """Vote position sigma, metres: the environment's sigma scaled by the map's cell
    (`preset.sigma_xyz * dl / preset.dl`), so a coarser grid votes with a wider kernel."""
    sigma_ang_deg: float = SIGMA_ANG_DEG
    weighting: str = "rank"
    """Vote weights: `rank` (1 / (1 + retrieval rank)), `uniform` (the paper) or `score`."""
    candidates: int = 5
    """Candidates per frame (K_c), and the alternatives of a single image."""
    bundle_frames: int = 15
    """Frames of a bundle taken from a sequence (K_b)."""
    stride: int = 1
    """Every `stride`-th frame of a given range goes into a bundle: frames about
    BUNDLE_SPACING_S apart at the map's frame rate (consecutive 30 Hz frames are near
    duplicates whose retrieval errors agree, which voting cannot correct)."""
    estimate: str = "mean"
    """`mean` (a mean-shift step around the best vote) or `best` (the paper)."""
    index_kind: str = "auto"
    icp_with_depth: bool = True
    """With depth and a scene cloud at hand: icp / icp-bundle, else simple / bundle."""

    def __post_init__(self) -> None:
        self.bundle_config()
        if self.index_kind not in INDEX_KINDS:
            raise EpgError(f"unknown index kind '{self.index_kind}' (expected {', '.join(INDEX_KINDS)})")

    def bundle_config(self, frames: int | None = None) -> BundleConfig:
        """The bundle settings of this profile (`frames`: the bundle's size, default K_b)."""
        return BundleConfig(k_b=frames or self.bundle_frames, k_c=self.candidates, sigma_xyz=self.sigma_xyz,
                            sigma_ang_deg=self.sigma_ang_deg, estimate=self.estimate,
                            weighting=self.weighting, stride=self.stride)

    def override(self, **changes: Any) -> RelocProfile:
        """This profile with the given fields replaced (None values are ignored)."""
        wanted = {k: v for k, v in changes.items() if v is not None}
        names = {f.name for f in fields(self)}
        unknown = sorted(set(wanted) - names)
        if unknown:
            raise EpgError(f"unknown re-localization setting(s) {', '.join(unknown)} "
                           f"(the profile has {', '.join(sorted(names))})")
        return replace(self, **wanted) if wanted else self

    def with_bundle(self, config: BundleConfig) -> RelocProfile:
        """This profile with a bundle configuration's settings (an eval protocol's)."""
        return replace(self, sigma_xyz=config.sigma_xyz, sigma_ang_deg=config.sigma_ang_deg,
                       weighting=config.weighting, candidates=config.k_c, bundle_frames=config.k_b,
                       stride=config.stride, estimate=config.estimate)

    def calibrated_like(self, other: RelocProfile) -> bool:
        """Whether a verdict calibrated under `other` holds under this profile."""
        return all(getattr(self, f) == getattr(other, f) for f in CALIBRATED_FIELDS)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RelocProfile:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


def frame_rate(graph: EmbeddingPoseGraph) -> float | None:
    """Frames per second of the map's input, from its nodes' frame indices and timestamps
    (the sequence with the most nodes); None when it cannot be told."""
    if not len(graph):
        return None
    seq = np.bincount(graph.sequence.astype(np.int64)).argmax()
    mine = graph.sequence == seq
    frames, stamps = graph.frame_index[mine].astype(np.float64), graph.timestamps[mine]
    span = float(stamps.max() - stamps.min()) if len(stamps) else 0.0
    if span <= 0 or not np.isfinite(span):
        return None
    return float(frames.max() - frames.min()) / span


def resolve_profile(graph: EmbeddingPoseGraph, environment: Environment | None = None) -> RelocProfile:
    """The profile a map gets at build time: its environment's settings scaled to its cell, and
    bundle frames about BUNDLE_SPACING_S apart at its frame rate."""
    env = environment or environment_of_build(graph.build, graph.grid.dl)
    rate = frame_rate(graph)
    stride = max(1, round(rate * BUNDLE_SPACING_S)) if rate else 1
    return RelocProfile(sigma_xyz=env.sigma_for_cell(graph.grid.dl), stride=stride)


def map_profile(graph: EmbeddingPoseGraph) -> RelocProfile:
    """The profile stored with the map, else the one `epg build` would resolve for it."""
    stored = graph.build.get(PROFILE_KEY)
    if isinstance(stored, dict):
        return RelocProfile.from_dict(stored)
    return resolve_profile(graph)


def store_profile(graph: EmbeddingPoseGraph, profile: RelocProfile) -> None:
    """Keep `profile` with the map (saved in its metadata by `save_map`)."""
    graph.build[PROFILE_KEY] = profile.to_dict()


def default_method(profile: RelocProfile, bundle: bool, depth: bool, cloud: bool) -> tuple[str, str]:
    """The method for the inputs given and what is at hand, and why (one rule for every caller).
    `cloud`: a scene cloud is at hand (stored in the map, or given)."""
    icp = depth and cloud and profile.icp_with_depth
    method = ("icp-bundle" if icp else "bundle") if bundle else ("icp" if icp else "simple")
    if icp:
        why = "depth and a scene cloud are at hand"
    elif depth and not cloud:
        why = ("depth was given but there is no scene cloud (build the map with --scene-cloud, or "
               "pass a cloud): no ICP")
    else:
        why = "no depth" if not depth else "the profile does not use ICP"
    return method, why

