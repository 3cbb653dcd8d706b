"""Known or unknown: does a re-localization estimate come from a place the map has seen?

Every estimate has a confidence (the top cosine for `simple` / `icp`, the best vote score for
`bundle` / `icp-bundle`). Whether a confidence is high enough depends on the map (its encoder,
its PCA, how alike its places look), so the threshold of each method comes from the map
itself, by leave-one-out re-localization of its own nodes:

- `simple`: each node's stored embedding is searched against the other nodes; its best score
  is what a query from just beside a stored view gets;
- `bundle`: each run of `BUNDLE_NODES` consecutive nodes of a sequence is a bundle (node poses
  as odometry, each node's candidates exclude itself); its support (best vote score over the
  vote weight of all its frames, `statistic_of`) is what a bundle through mapped places gets.

Thresholds (measured on generated worlds against another world, see the closing note of
issue 13): `simple` uses the median of its leave-one-out scores (a query is known when it is
at least as close to a node as a typical node is to its nearest neighbour; revisits score
well above, views of unrelated places often do not); `bundle` uses BUNDLE_MARGIN times the
5th percentile of its leave-one-out supports, because bundles of stored nodes, whose
odometry is the nodes' own poses, agree more than live bundles of any frames do.
`calibrate` runs in well under a second for thousands of nodes (no image is
decoded: it uses the stored embeddings) and `epg build` stores its result in the map
(`graph.build["verdict"]`); maps without one are calibrated when first asked.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.graph.epg import EmbeddingPoseGraph
from epg.presets import Environment, environment_of_build
from epg.tasks.index import EmbeddingIndex
from epg.tasks.relocalize import BundleConfig, PoseEstimate, bundle_estimate

VERDICT_KEY = "verdict"
"""`EmbeddingPoseGraph.build` key of the stored thresholds."""
SIMPLE_QUANTILE = 0.5
BUNDLE_QUANTILE = 0.05
BUNDLE_MARGIN = 0.5
BUNDLE_NODES = 5
"""Nodes per leave-one-out bundle (a real bundle of ~5 s covers a few cells)."""
MAX_CALIBRATION_NODES = 2000
"""Nodes (evenly spread) used to calibrate a large map."""
MIN_CALIBRATION_NODES = 3
METHOD_STATISTIC = {"simple": "simple", "icp": "simple", "bundle": "bundle", "icp-bundle": "bundle"}
"""Which calibrated statistic a method is judged by (ICP refines poses, not the retrieval)."""


@dataclass(frozen=True)
class Thresholds:
    """Per-statistic thresholds of a map and how they were obtained (stored with the map)."""

    simple: float | None
    """Top cosine of an image query below which it is `unknown`."""
    bundle: float | None
    """Support (best vote score / the vote weight of all frames) below which a bundle is `unknown`."""
    samples: dict[str, int] = field(default_factory=dict)
    rule: str = (f"leave-one-out re-localization of map nodes: simple = quantile {SIMPLE_QUANTILE} "
                 f"of the best other-node cosines; bundle = {BUNDLE_MARGIN} x quantile "
                 f"{BUNDLE_QUANTILE} of the supports of {BUNDLE_NODES}-node bundles")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Thresholds:
        return cls(simple=data.get("simple"), bundle=data.get("bundle"),
                   samples=dict(data.get("samples", {})), rule=str(data.get("rule", "")))


@dataclass(frozen=True)
class Verdict:
    """`known` when the estimate's statistic reaches the map's threshold for its method."""

    known: bool | None
    """None when the map cannot say (too few nodes to calibrate)."""
    statistic: float
    threshold: float | None
    method: str

    def to_json(self) -> dict[str, Any]:
        return {"known": self.known, "known_statistic": self.statistic,
                "known_threshold": self.threshold,
                "known_rule": f"{METHOD_STATISTIC.get(self.method, self.method)} statistic >= threshold "
                              "(leave-one-out on the map's nodes)"}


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


def bundle_config_for(graph: EmbeddingPoseGraph, environment: Environment | None = None) -> BundleConfig:
    """The default bundle settings for a map (the vote sigma of its environment)."""
    env = environment or environment_of_build(graph.build, graph.grid.dl)
    return replace(BundleConfig(), sigma_xyz=env.sigma_xyz)


def calibrate(graph: EmbeddingPoseGraph, bundle: BundleConfig | None = None,
              max_nodes: int = MAX_CALIBRATION_NODES) -> Thresholds:
    """The map's thresholds by leave-one-out re-localization of its own nodes (module doc)."""
    if "localization" not in graph.modalities or len(graph) < MIN_CALIBRATION_NODES:
        return Thresholds(None, None, {"simple": 0, "bundle": 0})
    nodes = _sample_nodes(len(graph), max_nodes)
    simple = loo_simple_scores(graph.embedding("localization"), nodes)
    bundles = loo_bundle_scores(graph, nodes, bundle or bundle_config_for(graph))
    return Thresholds(
        simple=float(np.quantile(simple, SIMPLE_QUANTILE)) if len(simple) else None,
        bundle=BUNDLE_MARGIN * float(np.quantile(bundles, BUNDLE_QUANTILE)) if len(bundles) else None,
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
    return Verdict(None if threshold is None else bool(value >= threshold), float(value), threshold, method)


def calibrate_and_store(graph: EmbeddingPoseGraph) -> Thresholds:
    """Calibrate the map's known/unknown thresholds and keep them in it: what `epg build` runs
    before it writes a map (pass it as `epg.mapping.build.main(..., before_save=...)` to write
    the same bytes from Python)."""
    thresholds = calibrate(graph)
    store_thresholds(graph, thresholds)
    return thresholds
