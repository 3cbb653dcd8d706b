"""Known or unknown: does a re-localization estimate come from a place the map has seen?

Every estimate has a statistic (`statistic_of`: the top cosine for `simple` / `icp`, the
support of the best vote for `bundle` / `icp-bundle`). Whether it is high enough depends on
the map (its encoder, its PCA, how alike its places look), so the threshold of each method
comes from the map itself:

- **held-out frames** (maps built by this version, `epg.mapping.heldout`): a few frames the
  grid did not keep, halfway between consecutive nodes, encoded at build time. They are live
  queries of the map's own places: `simple` uses SIMPLE_MARGIN times the HELD_OUT_QUANTILE of
  their top cosines; `bundle` uses BUNDLE_MARGIN times the HELD_OUT_QUANTILE of the supports
  of their runs, re-localized as `epg locate` does (their own poses as odometry). The
  margins leave room for queries from other trajectories through the same places, which
  match less well than frames of the mapping walk.
- **leave-one-out** (maps without held-out frames): each node's stored embedding is searched
  against the other nodes (`simple`: the median of their best scores) and each run of
  `BUNDLE_NODES` consecutive nodes is a bundle whose candidates exclude its own nodes
  (`bundle`: LOO_BUNDLE_MARGIN times the 5th percentile of their supports). Nodes compared
  with other nodes look less alike than a query beside a node, so these thresholds are lower.

Measured on generated worlds against other worlds and on RedKitchen against the fox (closing
notes of issues 12-13). `calibrate` decodes no image (it uses stored embeddings) and runs in
well under a second for thousands of nodes; `epg build` stores its result in the map
(`graph.build["verdict"]`); maps without one are calibrated when first asked.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.graph.epg import HELD_OUT_BUNDLE, HELD_OUT_EMBEDDING, HELD_OUT_POSE, EmbeddingPoseGraph
from epg.presets import Environment, environment_of_build
from epg.tasks.index import EmbeddingIndex
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import BundleConfig, PoseEstimate, bundle_estimate, bundle_relocalize

VERDICT_KEY = "verdict"
"""`EmbeddingPoseGraph.build` key of the stored thresholds."""
HELD_OUT_QUANTILE = 0.05
SIMPLE_MARGIN = 0.8
BUNDLE_MARGIN = 0.4
SIMPLE_QUANTILE = 0.5
"""Leave-one-out: the quantile of the nodes' best other-node cosines."""
BUNDLE_QUANTILE = 0.05
LOO_BUNDLE_MARGIN = 0.5
BUNDLE_NODES = 5
"""Nodes per leave-one-out bundle (a real bundle of ~5 s covers a few cells)."""
MAX_CALIBRATION_NODES = 2000
"""Nodes (evenly spread) used to calibrate a large map."""
MIN_CALIBRATION_NODES = 3
METHOD_STATISTIC = {"simple": "simple", "icp": "simple", "bundle": "bundle", "icp-bundle": "bundle"}
"""Which calibrated statistic a method is judged by (ICP refines poses, not the retrieval)."""


LOO_RULE = (f"leave-one-out re-localization of map nodes: simple = quantile {SIMPLE_QUANTILE} of the "
            f"best other-node cosines; bundle = {LOO_BUNDLE_MARGIN} x quantile {BUNDLE_QUANTILE} of the "
            f"supports of {BUNDLE_NODES}-node bundles")
HELD_OUT_RULE = (f"held-out frames of the build: simple = {SIMPLE_MARGIN} x quantile {HELD_OUT_QUANTILE} of "
                 f"their top cosines; bundle = {BUNDLE_MARGIN} x quantile {HELD_OUT_QUANTILE} of the "
                 "supports of their bundles")


@dataclass(frozen=True)
class Thresholds:
    """Per-statistic thresholds of a map and how they were obtained (stored with the map)."""

    simple: float | None
    """Top cosine of an image query below which it is `unknown`."""
    bundle: float | None
    """Support (best vote score / the vote weight of all frames) below which a bundle is `unknown`."""
    samples: dict[str, int] = field(default_factory=dict)
    rule: str = LOO_RULE
    source: str = "leave-one-out"
    """What the thresholds were calibrated on: `held-out` frames of the build, or
    `leave-one-out` re-localization of the map's nodes."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Thresholds:
        return cls(simple=data.get("simple"), bundle=data.get("bundle"),
                   samples=dict(data.get("samples", {})), rule=str(data.get("rule", "")),
                   source=str(data.get("source", "leave-one-out")))


@dataclass(frozen=True)
class Verdict:
    """`known` when the estimate's statistic reaches the map's threshold for its method."""

    known: bool | None
    """None when the map cannot say (too few nodes to calibrate)."""
    statistic: float
    threshold: float | None
    method: str
    source: str = "leave-one-out"
    """What the threshold was calibrated on (`Thresholds.source`)."""

    def to_json(self) -> dict[str, Any]:
        on = ("held-out frames of the build" if self.source == "held-out"
              else "leave-one-out on the map's nodes")
        statistic = METHOD_STATISTIC.get(self.method, self.method)
        return {"known": self.known, "known_statistic": self.statistic, "known_threshold": self.threshold,
                "known_rule": f"{statistic} statistic >= threshold ({on})"}


def _sample_nodes(n: int, limit: int) -> NDArray[np.int64]:
    return np.unique(np.linspace(0, n - 1, min(n, limit)).astype(np.int64)) if n else np.zeros(0, np.int64)


def loo_simple_scores(embeddings: NDArray[Any], nodes: NDArray[np.int64]) -> NDArray[np.float64]:
    """Best cosine of each node in `nodes` against all other nodes."""
    x = np.asarray(embeddings, dtype=np.float32)
    result = EmbeddingIndex(x, "exact").search(x[nodes], 2)
    best = np.where(result.ids[:, 0] == nodes, result.scores[:, 1], result.scores[:, 0])
    return np.asarray(best, dtype=np.float64)


def loo_bundle_scores(graph: EmbeddingPoseGraph, nodes: NDArray[np.int64], config: BundleConfig,
                      width: int = BUNDLE_NODES) -> NDArray[np.float64]:
    """Supports of leave-one-out bundles: `width` consecutive nodes of one sequence
    centred on each of `nodes`, each node's candidates drawn from the other nodes."""
    x = np.asarray(graph.embedding("localization"), dtype=np.float32)
    index = EmbeddingIndex(x, "exact")
    order = np.lexsort((graph.timestamps, graph.sequence))
    position = np.empty(len(order), np.int64)
    position[order] = np.arange(len(order))
    k = config.k_c
    out = []
    for node in nodes.tolist():
        p = position[node]
        same = order[max(0, p - width // 2): p + width // 2 + 1]
        members = same[graph.sequence[same] == graph.sequence[node]]
        if len(members) < 2:
            continue
        result = index.search(x[members], k + 1)
        ids = np.full((len(members), k), -1, np.int64)
        for row, (member, found) in enumerate(zip(members, result.ids, strict=True)):
            others = found[(found != member) & (found >= 0)][:k]
            ids[row, :len(others)] = others
        candidates = graph.poses[np.maximum(ids, 0)].copy()
        candidates[ids < 0] = np.nan
        middle = int(np.flatnonzero(members == node)[0])
        result_b = bundle_estimate(candidates, graph.poses[members], config, ids, middle=middle)
        out.append(statistic_of(result_b.estimate))
    return np.asarray(out, dtype=np.float64)


def held_out_scores(graph: EmbeddingPoseGraph, config: BundleConfig
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Top cosines of the build's held-out frames and the supports of their bundles, each
    re-localized against the map as a live query is; None when the map stores none (or they
    do not match its localization embeddings)."""
    held = graph.extras.get(HELD_OUT_EMBEDDING)
    poses, runs = graph.extras.get(HELD_OUT_POSE), graph.extras.get(HELD_OUT_BUNDLE)
    dim = graph.embedding("localization").shape[1]
    if held is None or poses is None or runs is None or held.ndim != 2 or held.shape[1] != dim \
            or not len(held) == len(poses) == len(runs):
        return None
    queries = np.asarray(held, dtype=np.float32)
    search = MapSearch(graph, index_kind="exact")
    top = np.asarray(search.index("localization").search(queries, 1).scores[:, 0], dtype=np.float64)
    supports = []
    for run in np.unique(runs).tolist():
        rows = np.flatnonzero(runs == run)
        found = bundle_relocalize(search, queries[rows], poses[rows], config)
        supports.append(statistic_of(found.estimate))
    return top, np.asarray(supports, dtype=np.float64)


def bundle_config_for(graph: EmbeddingPoseGraph, environment: Environment | None = None) -> BundleConfig:
    """The default bundle settings for a map (the vote sigma of its environment)."""
    env = environment or environment_of_build(graph.build, graph.grid.dl)
    return replace(BundleConfig(), sigma_xyz=env.sigma_xyz)


def calibrate(graph: EmbeddingPoseGraph, bundle: BundleConfig | None = None,
              max_nodes: int = MAX_CALIBRATION_NODES) -> Thresholds:
    """The map's thresholds: from its held-out frames when it has them, else by leave-one-out
    re-localization of its own nodes (module doc)."""
    if "localization" not in graph.modalities or len(graph) < MIN_CALIBRATION_NODES:
        return Thresholds(None, None, {"simple": 0, "bundle": 0})
    config = bundle or bundle_config_for(graph)
    held = held_out_scores(graph, config)
    if held is not None:
        top, supports = held
        return Thresholds(
            simple=SIMPLE_MARGIN * float(np.quantile(top, HELD_OUT_QUANTILE)),
            bundle=BUNDLE_MARGIN * float(np.quantile(supports, HELD_OUT_QUANTILE)) if len(supports) else None,
            samples={"simple": len(top), "bundle": len(supports)}, rule=HELD_OUT_RULE, source="held-out")
    nodes = _sample_nodes(len(graph), max_nodes)
    simple = loo_simple_scores(graph.embedding("localization"), nodes)
    bundles = loo_bundle_scores(graph, nodes, config)
    return Thresholds(
        simple=float(np.quantile(simple, SIMPLE_QUANTILE)) if len(simple) else None,
        bundle=LOO_BUNDLE_MARGIN * float(np.quantile(bundles, BUNDLE_QUANTILE)) if len(bundles) else None,
        samples={"simple": len(simple), "bundle": len(bundles)})


def store_thresholds(graph: EmbeddingPoseGraph, thresholds: Thresholds) -> None:
    """Keep `thresholds` with the map (saved in its metadata by `save_map`)."""
    graph.build[VERDICT_KEY] = thresholds.to_dict()


def map_thresholds(graph: EmbeddingPoseGraph) -> Thresholds:
    """The thresholds stored with the map, else calibrated now (and kept in memory)."""
    stored = graph.build.get(VERDICT_KEY)
    if stored is not None:
        return Thresholds.from_dict(stored)
    thresholds = calibrate(graph)
    store_thresholds(graph, thresholds)
    return thresholds


def assess(graph: EmbeddingPoseGraph, estimate: PoseEstimate) -> Verdict:
    """The map's verdict on a re-localization estimate: one call for Python users, what `epg
    locate` prints. Judged by `statistic_of(estimate)`."""
    return judge(map_thresholds(graph), estimate.method, statistic_of(estimate))


def statistic_of(estimate: PoseEstimate) -> float:
    """What an estimate is judged by: the top cosine (`raw_score`) of an image query, or a
    bundle's support (its `confidence`: the best vote's score over the vote weight of all its
    frames, about 1 when every frame agrees, whatever the bundle size or weighting)."""
    if METHOD_STATISTIC.get(estimate.method) == "simple":
        return float(estimate.raw_score)
    return float(estimate.confidence)


def judge(thresholds: Thresholds, method: str, value: float) -> Verdict:
    """The verdict on an estimate of `method` whose statistic (`statistic_of`: top cosine, or
    bundle support) is `value`."""
    kind = METHOD_STATISTIC.get(method)
    if kind is None:
        raise ValueError(f"no verdict rule for method '{method}'")
    threshold = getattr(thresholds, kind)
    return Verdict(None if threshold is None else bool(value >= threshold), float(value), threshold, method,
                   thresholds.source)


def calibrate_and_store(graph: EmbeddingPoseGraph) -> Thresholds:
    """Calibrate the map's known/unknown thresholds and keep them in it: what `epg build` runs
    before it writes a map (pass it as `epg.mapping.build.main(..., before_save=...)` to write
    the same bytes from Python)."""
    thresholds = calibrate(graph)
    store_thresholds(graph, thresholds)
    return thresholds
