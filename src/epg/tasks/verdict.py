"""Known, unknown or undetermined: does a re-localization estimate come from a place the map has seen?

Every estimate has a statistic (`statistic_of`: the top cosine for `simple` / `icp`, the
support of the best vote for `bundle` / `icp-bundle`). Whether it is high enough depends on
the map (its encoder, its PCA, how alike its places look), so the threshold of each method
comes from the map itself, calibrated under the map's re-localization profile
(`epg.tasks.profile`), the settings every live query uses:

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
  (`bundle`: LOO_BUNDLE_MARGIN times the 5th percentile of their supports).

A bundle is `known` only when its support reaches the bundle threshold **and** its frames
look like the map where its estimate puts them (`PoseEstimate.consistency`: the mean over the
frames of the best cosine with the map's nodes near each frame's placed pose reaches
CONSISTENCY_SHARE times the image threshold): votes that agree by chance, in a place that
merely resembles the map, put the frames beside nodes that look otherwise (docs/design.md
section 30). A bundle without that figure is judged by the median of its frames' top cosines
(`PoseEstimate.appearance`) against the *appearance* threshold, APPEARANCE_MARGIN times the
HELD_OUT_QUANTILE of the held-out runs' medians (maps calibrated by leave-one-out use the image
threshold); a median from APPEARANCE_UNDETERMINED_SHARE times that threshold up to it is
`undetermined`. The image and
appearance thresholds are raised to reject LOOK_ALIKE_QUANTILE of what look-alike places score
(`look_alike_scores`). `verdict_rule` gives the rule and numbers a map applies to a method:
the one record that decides a verdict (`judge`) and states it (`known_rule`).

A map that cannot calibrate a meaningful verdict (fewer than MIN_VERDICT_NODES nodes,
localization vectors of fewer than MIN_VERDICT_DIM dimensions, fewer than MIN_HELD_OUT_RUNS
held-out runs or leave-one-out bundles) says `undetermined`, with the reason, and never
`known`. `calibrate` decodes no image (it uses stored embeddings) and runs in well under a
second for thousands of nodes. Its searches are exact scans of the whole map, one for all its
queries, in chunks of CALIBRATION_SCAN_ROWS (`calibration_search`): memory bounded whatever
the map's size, thresholds those of an exact search of the whole map, time linear in nodes x
queries. `epg build`, `epg compress` and `epg merge` store its result
in the map (`graph.build["verdict"]`) with the profile it was calibrated under and a
fingerprint of the embeddings it was calibrated on (`epg verify` compares it). Figures:
docs/design.md section 21.
"""

from __future__ import annotations

import os
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

import epg
from epg.graph.codec import DECODE_CHUNK
from epg.graph.epg import (
    HELD_OUT_BUNDLE,
    HELD_OUT_EMBEDDING,
    HELD_OUT_POSE,
    VERDICT_KEY,
    EmbeddingPoseGraph,
)
from epg.graph.storage import tensor_checksum
from epg.presets import environment_of_build
from epg.tasks.align_views import MIN_CONFIRMED_SHARE, MIN_OFF_PLANE_PAIRS, MIN_VIEW_NODES, ViewAlignment
from epg.tasks.index import SearchResult, exact_scan
from epg.tasks.profile import RelocProfile, map_profile, store_profile
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import (
    BundleConfig,
    PoseEstimate,
    bundle_estimate,
    bundle_relocalize,
    pose_matrices,
)
from epg.tasks.schema import VerdictFields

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
CALIBRATION_SCAN_ROWS = DECODE_CHUNK
"""Map rows a calibration search holds at once (`calibration_search`). Every search the
calibration makes is an exact scan of the whole map, one for all its queries (held-out frames,
or leave-one-out nodes and their bundles), reading the localization embeddings this many rows
at a time (a memory-mapped tensor's pages released after each chunk, or each chunk's codes
decoded alone on a map keeping only codes) and scoring them in fixed tiles (`exact_scan`, the
same bits whatever this number). Why exact and whole: thresholds are quantiles of top cosines,
and a query's top cosine grows with the nodes searched, so a sub-map around the queries or
the map's approximate index would give other thresholds than the map answers with (the city
map's first 400 lanes: bundle 0.0767 against the whole 105,600 nodes' 0.0730). Why chunks:
the exact index of before decoded a codes-only map whole and copied it to float32, 10.2 + 20.5
GB at 10 M nodes; a chunk is 65,536 rows (about 0.3 GB with the decode's float32 arrays)
whatever the map's size (docs/design.md section 14)."""
MIN_VERDICT_NODES = 30
"""Fewer nodes: the verdict is undetermined (docs/design.md section 21)."""
MIN_VERDICT_DIM = 16
"""Localization vectors of fewer dimensions (PCA of a tiny map) separate nothing."""
MIN_HELD_OUT_RUNS = 4
"""Fewer held-out runs (or leave-one-out bundles): the bundle verdict is undetermined."""
MIN_HELD_OUT_FRAMES = 10
APPEARANCE_MARGIN = 0.85
"""A bundle's frames must match at least this share of the HELD_OUT_QUANTILE of the held-out
runs' median top cosines."""
APPEARANCE_UNDETERMINED_SHARE = 0.82
"""A bundle whose votes agree and whose appearance reaches this share of the appearance
threshold, but not the threshold, is undetermined, not unknown: another route through the
mapped rooms and a look-alike place both land there (docs/design.md section 21)."""
CONSISTENCY_SHARE = 0.95
"""A bundle is known only when its frames match the map's nodes where its estimate puts them
(`PoseEstimate.consistency`) at least this share of the image threshold (docs/design.md
section 30: chosen on seven generated worlds, checked on four others)."""
LOOK_ALIKE_QUANTILE = 0.95
"""Thresholds are raised to reject this share of what look-alike places score."""
LOOK_ALIKE_RADIUS_COARSE = 2.0
"""Look-alike places: nodes farther than this many coarse thresholds of the environment."""
LOOK_ALIKE_SEARCH = 256
SEPARATION_KNOWN_SHARE = 0.8
"""A statistic whose raised threshold rejects more than 1 - this share of the held-out queries
cannot separate the map's places from look-alikes: undetermined."""
METHOD_STATISTIC = {"simple": "simple", "icp": "simple", "bundle": "bundle", "icp-bundle": "bundle"}
"""Which calibrated statistic a method is judged by (ICP refines poses, not the retrieval)."""
STATES = ("known", "unknown", "undetermined")


LOO_RULE = (f"leave-one-out re-localization of map nodes: simple = quantile {SIMPLE_QUANTILE} of the "
            f"best other-node cosines; bundle = {LOO_BUNDLE_MARGIN} x quantile {BUNDLE_QUANTILE} of the "
            f"supports of {BUNDLE_NODES}-node bundles, and the frames' median top cosine >= simple")
HELD_OUT_RULE = (f"held-out frames of the build: simple = {SIMPLE_MARGIN} x quantile {HELD_OUT_QUANTILE} of "
                 f"their top cosines; bundle = {BUNDLE_MARGIN} x quantile {HELD_OUT_QUANTILE} of the "
                 f"supports of their bundles, and the frames' median top cosine >= {APPEARANCE_MARGIN} x "
                 f"quantile {HELD_OUT_QUANTILE} of the runs' medians; image and appearance raised to "
                 f"reject {LOOK_ALIKE_QUANTILE:.0%} of look-alike places")


def calibration_date() -> str:
    """The day a verdict is calibrated (UTC), or SOURCE_DATE_EPOCH's (reproducible builds)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "")
    stamp = int(epoch) if epoch.isdigit() else time.time()
    return time.strftime("%Y-%m-%d", time.gmtime(stamp))


@dataclass(frozen=True)
class Thresholds:
    """Per-statistic thresholds of a map and how they were obtained (stored with the map)."""

    simple: float | None
    """Top cosine of an image query below which it is `unknown`; None: undetermined."""
    bundle: float | None
    """Support (best vote score / the vote weight of all frames) below which a bundle is
    `unknown`; None: undetermined."""
    samples: dict[str, int] = field(default_factory=dict)
    rule: str = LOO_RULE
    source: str = "leave-one-out"
    """What the thresholds were calibrated on: `held-out` frames of the build, or
    `leave-one-out` re-localization of the map's nodes."""
    undetermined: dict[str, str] = field(default_factory=dict)
    """Statistic -> why the map cannot calibrate it (its verdicts are `undetermined`)."""
    appearance: float | None = None
    """Median top cosine of a bundle's frames below which it is `unknown` (None: the simple
    threshold is used, as for maps calibrated by leave-one-out)."""
    profile: dict[str, Any] = field(default_factory=dict)
    """The re-localization profile the thresholds were calibrated under."""
    fingerprint: str = ""
    """`embedding_fingerprint` of the map they were calibrated on."""
    nodes: int = 0
    calibrated: str = ""
    """The day (UTC, YYYY-MM-DD) and the epg version that calibrated them."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Thresholds:
        return cls(simple=data.get("simple"), bundle=data.get("bundle"),
                   samples=dict(data.get("samples", {})), rule=str(data.get("rule", "")),
                   source=str(data.get("source", "leave-one-out")),
                   undetermined={str(k): str(v) for k, v in dict(data.get("undetermined", {})).items()},
                   appearance=data.get("appearance"),
                   profile=dict(data.get("profile", {})), fingerprint=str(data.get("fingerprint", "")),
                   nodes=int(data.get("nodes", 0)), calibrated=str(data.get("calibrated", "")))

    def report(self) -> list[str]:
        """What `epg build` prints: the thresholds, and a warning for each undetermined verdict."""
        on = (f"{self.samples.get('simple', 0)} held-out frames" if self.source == "held-out"
              else f"leave-one-out on {self.samples.get('simple', 0)} nodes")
        shown = {k: "undetermined" if v is None else f"{v:.3f}"
                 for k, v in (("simple", self.simple), ("bundle", self.bundle))}
        lines = [f"known/unknown thresholds ({on}): simple {shown['simple']} cosine, bundle "
                 f"{shown['bundle']} support"]
        for statistic, why in self.undetermined.items():
            lines.append(f"warning: the {statistic} verdict is undetermined: {why}. Answers will say "
                         f"'undetermined', never 'known'; a map of at least {MIN_VERDICT_NODES} nodes with "
                         f"{MIN_HELD_OUT_RUNS} held-out runs (a walk of a few minutes through the place) "
                         "can calibrate one")
        return lines

    def summary(self) -> dict[str, Any]:
        """What `epg info` shows of the verdict: thresholds (`appearance`: what a bundle's
        frames' median top cosine must reach; None: the simple one), source, samples, date, gaps."""
        return {"simple": self.simple, "bundle": self.bundle, "appearance": self.appearance,
                "source": self.source,
                "samples": self.samples, "calibrated": self.calibrated, "undetermined": self.undetermined}


@dataclass(frozen=True)
class Verdict:
    """`known` when the estimate's statistic reaches the map's threshold for its method (and,
    for a bundle, its frames look like the map); `undetermined` when the map cannot say."""

    known: bool | None
    """None when the map cannot say (`reason`)."""
    statistic: float
    threshold: float | None
    method: str
    source: str = "leave-one-out"
    """What the threshold was calibrated on (`Thresholds.source`)."""
    reason: str = ""
    """Why it is unknown or undetermined."""
    calibration: str = "stored"
    """`stored`: thresholds stored with the map under its profile; `recalibrated`: calibrated
    now for a profile a request changed."""
    rule: str = ""
    """The rule and the numbers the verdict was decided by (`VerdictRule.text`)."""

    @property
    def state(self) -> str:
        return "undetermined" if self.known is None else ("known" if self.known else "unknown")

    def line(self) -> str:
        """One line for people: `verdict: known place (...)`."""
        threshold = "none" if self.threshold is None else f"{self.threshold:.4g}"
        text = {"known": "known place",
                "unknown": "UNKNOWN place: the map has probably not seen this",
                "undetermined": "UNDETERMINED: the map cannot tell whether it has seen this"}[self.state]
        why = f"; {self.reason}" if self.reason and self.state != "known" else ""
        return f"verdict: {text} (statistic {self.statistic:.4g}, threshold {threshold}{why})"

    def to_json(self) -> VerdictFields:
        """The verdict keys of a query or locate answer (`epg.tasks.schema.VerdictFields`, their one
        declaration: mypy checks every key written here against it)."""
        answer: VerdictFields = {"known": self.known, "verdict": self.state}
        if self.reason:
            answer["verdict_reason"] = self.reason
        answer.update({"known_statistic": self.statistic, "known_threshold": self.threshold,
                       "known_rule": self.rule, "known_calibration": self.calibration})
        return answer


STATISTIC_NAMES = {"simple": "top cosine", "bundle": "bundle support"}
ViewCheck = Callable[[], ViewAlignment | None]
"""How the map's node images judge a bundle's estimate, computed when first asked (None: the
images are not here)."""
VIEWS_RULE = (f"the frames the estimate puts beside a node, matched with those nodes' images, agree on one "
              f"pose from at least {MIN_VIEW_NODES} frames and {MIN_VIEW_NODES} nodes, {MIN_OFF_PLANE_PAIRS} "
              f"of those pairs off a plane, confirmed by {MIN_CONFIRMED_SHARE:g} of those frames, within the "
              "coarse threshold of the estimate")


@dataclass(frozen=True)
class VerdictRule:
    """What a verdict compares and with which numbers, for one method on one map: `decide`
    makes the decision and `text` explains it (`known_rule`), both from these fields alone,
    so the explanation cannot drift from the decision."""

    method: str
    statistic: str
    """`simple` (top cosine of an image) or `bundle` (support of a bundle's best vote)."""
    threshold: float | None
    """The statistic's threshold; None: the map cannot calibrate it (`undetermined`)."""
    source: str
    appearance: float | None = None
    """Bundles: the threshold their frames' median top cosine must reach (None: the support
    alone decides)."""
    appearance_name: str = "appearance"
    """`appearance` (calibrated on held-out runs) or `image` (the simple threshold, used on
    maps calibrated by leave-one-out)."""
    undetermined: str = ""
    """Why the map cannot calibrate the statistic (when `threshold` is None)."""
    consistency: float | None = None
    """Bundles: what their frames' match with the map's nodes where the estimate puts them
    must reach (CONSISTENCY_SHARE x the image threshold; None: the appearance test decides)."""

    @property
    def floor(self) -> float | None:
        """Bundles: below this median top cosine an agreeing vote is `unknown`; from it up to
        `appearance`, `undetermined`."""
        return None if self.appearance is None else APPEARANCE_UNDETERMINED_SHARE * self.appearance

    def _verdict(self, known: bool | None, value: float, reason: str = "") -> Verdict:
        return Verdict(known, float(value), self.threshold, self.method, self.source, reason,
                       rule=self.text())

    def decide(self, value: float, appearance: float | None = None,
               consistency: float | None = None, views: ViewCheck | None = None) -> Verdict:
        """The verdict on statistic `value` and, for a bundle, how its frames match the map where
        the estimate puts them (`consistency`; when that falls short, whether the map's node
        images confirm the estimate: `views`, asked only then) or, without that, their median
        top cosine."""
        if self.threshold is None:
            return self._verdict(None, value, self.undetermined)
        if value < self.threshold:
            return self._verdict(False, value, f"{STATISTIC_NAMES[self.statistic]} {value:.3f} is below "
                                               f"the map's threshold {self.threshold:.3f}")
        if self.statistic == "bundle" and self.consistency is not None and consistency is not None \
                and np.isfinite(consistency):
            if consistency >= self.consistency:
                return self._verdict(True, value)
            checked = None if views is None else views()
            if checked is not None and checked.accepted:
                return self._verdict(True, value)
            images = "" if checked is None else f"; the node images: {checked.reason}"
            return self._verdict(False, value, f"the votes agree, but the frames match the map's nodes where "
                                               f"the estimate puts them with {consistency:.3f}, below "
                                               f"{self.consistency:.3f}: a place that resembles the map, "
                                               f"or a view of it the map lacks{images}")
        looks, floor = self.appearance, self.floor
        if self.statistic != "bundle" or looks is None or floor is None or appearance is None \
                or not np.isfinite(appearance) or appearance >= looks:
            return self._verdict(True, value)
        median = f"the frames' median top cosine {appearance:.3f}"
        if appearance >= floor:
            return self._verdict(None, value, f"the votes agree and {median} is between {floor:.3f} and the "
                                              f"map's threshold {looks:.3f}: the map's places seen from "
                                              "another route, or a place that resembles them (re-localize "
                                              "from a longer or another stretch)")
        return self._verdict(False, value, f"the votes agree, but {median} is below {floor:.3f} "
                                           f"({APPEARANCE_UNDETERMINED_SHARE:g} x the map's threshold "
                                           f"{looks:.3f}): a place that resembles the map")

    def text(self) -> str:
        """The rule as `known_rule` states it, with the numbers `decide` compares with."""
        on = ("held-out frames of the build" if self.source == "held-out"
              else "leave-one-out on the map's nodes")
        name = STATISTIC_NAMES[self.statistic]
        if self.threshold is None:
            return f"undetermined whatever the {name}: the map cannot calibrate it ({self.undetermined})"
        t = f"{self.threshold:.4f}"
        if self.statistic != "bundle" or self.appearance is None or self.floor is None:
            alone = ("; the support alone decides (no appearance threshold)"
                     if self.statistic == "bundle" else "")
            return f"known when the {name} >= {t}, else unknown{alone} (thresholds from {on})"
        a, f = f"{self.appearance:.4f}", f"{self.floor:.4f}"
        if self.consistency is not None:
            c = f"{self.consistency:.4f}"
            return (f"known when the {name} >= {t} and the frames' mean best cosine with the map's nodes "
                    f"where the estimate puts them >= {c} ({CONSISTENCY_SHARE:g} x the image threshold) or, "
                    f"below that mean, the map's node images confirm the estimate ({VIEWS_RULE}); "
                    f"unknown when the {name} < {t} or neither holds (thresholds from {on}); a bundle "
                    f"without that mean: known when the frames' median top cosine >= {a} (the map's "
                    f"{self.appearance_name} threshold), undetermined when that median is >= {f} but < {a}, "
                    "else unknown")
        return (f"known when the {name} >= {t} and the frames' median top cosine >= {a} (the map's "
                f"{self.appearance_name} threshold); undetermined when the {name} >= {t} and that median "
                f"is >= {f} ({APPEARANCE_UNDETERMINED_SHARE:g} x {a}) but < {a}; unknown when the {name} "
                f"< {t} or the median < {f} (thresholds from {on}; a bundle without per-frame cosines is "
                "judged by its support alone)")


def verdict_rule(thresholds: Thresholds, method: str) -> VerdictRule:
    """The rule the map's `thresholds` apply to estimates of `method`."""
    statistic = METHOD_STATISTIC.get(method)
    if statistic is None:
        raise ValueError(f"no verdict rule for method '{method}'")
    threshold = getattr(thresholds, statistic)
    why = thresholds.undetermined.get(statistic, "the map is too small to calibrate")
    appearance, name, consistency = None, "appearance", None
    if statistic == "bundle":
        appearance = thresholds.appearance
        if appearance is None:
            appearance, name = thresholds.simple, "image"
        if thresholds.simple is not None:
            consistency = CONSISTENCY_SHARE * thresholds.simple
    return VerdictRule(method, statistic, threshold, thresholds.source, appearance, name,
                       why if threshold is None else "", consistency)


def _sample_nodes(n: int, limit: int) -> NDArray[np.int64]:
    return np.unique(np.linspace(0, n - 1, min(n, limit)).astype(np.int64)) if n else np.zeros(0, np.int64)


def calibration_search(graph: EmbeddingPoseGraph, queries: ArrayLike, k: int) -> SearchResult:
    """The exact top-k of each query over the map's localization embeddings, read
    CALIBRATION_SCAN_ROWS rows at a time (`epg.tasks.index.exact_scan`): the scan every
    calibration search makes (module doc: bounded in memory whatever the map's size)."""
    return exact_scan(graph.embedding_chunks("localization", CALIBRATION_SCAN_ROWS), queries,
                      min(int(k), len(graph)))


def loo_bundle_members(graph: EmbeddingPoseGraph, nodes: NDArray[np.int64],
                       width: int = BUNDLE_NODES) -> list[NDArray[np.int64]]:
    """The leave-one-out bundle centred on each of `nodes`: up to `width` consecutive nodes of
    its sequence (in time), the node included."""
    order = np.lexsort((graph.timestamps, graph.sequence))
    position = np.empty(len(order), np.int64)
    position[order] = np.arange(len(order))
    sequence = np.asarray(graph.sequence)
    out = []
    for node in nodes.tolist():
        p = position[node]
        same = order[max(0, p - width // 2): p + width // 2 + 1]
        out.append(same[sequence[same] == sequence[node]])
    return out


def loo_simple_scores(nodes: NDArray[np.int64], found: SearchResult) -> NDArray[np.float64]:
    """Best cosine of each node in `nodes` against all other nodes, from `found`: each node's
    own exact search (at least its top 2)."""
    best = np.where(found.ids[:, 0] == nodes, found.scores[:, 1], found.scores[:, 0])
    return np.asarray(best, dtype=np.float64)


def loo_bundle_scores(graph: EmbeddingPoseGraph, nodes: NDArray[np.int64],
                      members: list[NDArray[np.int64]], rows: NDArray[np.int64], found: SearchResult,
                      config: BundleConfig) -> NDArray[np.float64]:
    """Supports of leave-one-out bundles: `members[i]`, the consecutive nodes of one sequence
    around `nodes[i]` (`loo_bundle_members`), each node's candidates drawn from the other
    nodes; `found[j]`: the exact search of node `rows[j]` (at least its top `config.k_c` + 1)."""
    k = config.k_c
    out = []
    for node, group in zip(nodes.tolist(), members, strict=True):
        if len(group) < 2:
            continue
        hits = found.ids[np.searchsorted(rows, group), :k + 1]
        ids = np.full((len(group), k), -1, np.int64)
        for row, (member, near) in enumerate(zip(group, hits, strict=True)):
            others = near[(near != member) & (near >= 0)][:k]
            ids[row, :len(others)] = others
        middle = int(np.flatnonzero(group == node)[0])
        result_b = bundle_estimate(pose_matrices(graph, ids), pose_matrices(graph, group), config, ids,
                                   middle=middle)
        out.append(statistic_of(result_b.estimate))
    return np.asarray(out, dtype=np.float64)


def loo_scores(graph: EmbeddingPoseGraph, max_nodes: int, config: BundleConfig
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Leave-one-out scores of up to `max_nodes` nodes (evenly spread): their best other-node
    cosines and the supports of the bundles around them, from one exact scan of the map for
    every node of those bundles (`calibration_search`)."""
    nodes = _sample_nodes(len(graph), max_nodes)
    members = loo_bundle_members(graph, nodes)
    rows = np.unique(np.concatenate([nodes, *members]))
    found = calibration_search(graph, graph.embedding_rows("localization", rows), max(2, config.k_c + 1))
    at = np.searchsorted(rows, nodes)
    simple = loo_simple_scores(nodes, SearchResult(found.scores[at], found.ids[at]))
    return simple, loo_bundle_scores(graph, nodes, members, rows, found, config)


def held_out_frames(graph: EmbeddingPoseGraph
                    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[Any]] | None:
    """The build's held-out frames: localization embeddings, poses and run of each; None when
    the map stores none (or they do not match its localization embeddings)."""
    held = graph.extras.get(HELD_OUT_EMBEDDING)
    poses, runs = graph.extras.get(HELD_OUT_POSE), graph.extras.get(HELD_OUT_BUNDLE)
    dim = localization_dim(graph)
    if held is None or poses is None or runs is None or held.ndim != 2 or held.shape[1] != dim \
            or not len(held) == len(poses) == len(runs):
        return None
    return np.asarray(held, dtype=np.float32), np.asarray(poses, dtype=np.float64), runs


def held_out_search(graph: EmbeddingPoseGraph, config: BundleConfig,
                    search_k: int = LOOK_ALIKE_SEARCH) -> SearchResult | None:
    """The held-out frames' exact search of the map, deep enough for their bundles
    (`config.k_c`) and their look-alikes (`search_k`): one scan for all (`calibration_search`);
    None without held-out frames."""
    held = held_out_frames(graph)
    return None if held is None else calibration_search(graph, held[0], max(1, config.k_c, search_k))


def held_out_scores(graph: EmbeddingPoseGraph, config: BundleConfig, found: SearchResult | None = None
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None:
    """Top cosines of the build's held-out frames, the supports of their bundles and each
    bundle's median top cosine, re-localized against the map as a live query is (`found`:
    their exact search, `held_out_search`'s, made here when not given); None without
    held-out frames."""
    held = held_out_frames(graph)
    if held is None:
        return None
    queries, poses, runs = held
    found = found or calibration_search(graph, queries, max(1, config.k_c))
    search = MapSearch(graph, index_kind="exact")  # for the graph: its index is never built
    top = np.asarray(found.scores[:, 0], dtype=np.float64)
    supports, medians = [], []
    for run in np.unique(runs).tolist():
        rows = np.flatnonzero(runs == run)
        mine = SearchResult(found.scores[rows], found.ids[rows])
        relocalized = bundle_relocalize(search, queries[rows], poses[rows], config, found=mine)
        supports.append(statistic_of(relocalized.estimate))
        medians.append(float(np.median(top[rows])))
    return top, np.asarray(supports, dtype=np.float64), np.asarray(medians, dtype=np.float64)


def look_alike_scores(graph: EmbeddingPoseGraph, radius_m: float, found: SearchResult | None = None,
                      search_k: int = LOOK_ALIKE_SEARCH
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """What places the map did not see score: each held-out frame's best match among the nodes
    farther than `radius_m` from where it was taken (another place that merely looks alike),
    among its best `search_k` (`found`: the frames' exact search, made here when not given).
    Returns those top cosines and each held-out run's median of them (runs with no far match
    left out); None without held-out frames."""
    held = held_out_frames(graph)
    if held is None:
        return None
    queries, poses, runs = held
    found = found or calibration_search(graph, queries, search_k)
    best = np.full(len(queries), np.nan)
    for row in range(len(queries)):
        near = found.ids[row][:search_k]
        valid = near >= 0
        far = np.linalg.norm(graph.positions[near[valid]] - poses[row, :3, 3], axis=1) > radius_m
        keep = np.flatnonzero(valid)[far]
        if len(keep):
            best[row] = found.scores[row][keep[0]]
    medians = []
    for run in np.unique(runs).tolist():
        run_best = best[runs == run]
        run_best = run_best[np.isfinite(run_best)]
        if len(run_best):
            medians.append(float(np.median(run_best)))
    return best[np.isfinite(best)], np.asarray(medians, dtype=np.float64)


def embedding_fingerprint(graph: EmbeddingPoseGraph) -> str:
    """What the thresholds were calibrated on: node count, the localization embeddings' crc32
    (decoded from codes on a compressed map) and the held-out frames' crc32."""
    if "localization" not in graph.modalities:
        return f"{len(graph)}:none"
    held = graph.extras.get(HELD_OUT_EMBEDDING)
    held_sum = "none" if held is None else tensor_checksum(np.asarray(held))
    return f"{len(graph)}:{localization_checksum(graph)}:{held_sum}"


def localization_checksum(graph: EmbeddingPoseGraph) -> str:
    """CRC-32 of the fp16 localization embeddings `graph.embedding` gives, read a chunk at a time
    (`embedding_chunks`: on a map keeping only codes, each chunk's decode, the same bytes as the
    whole decode's), so `epg verify` does not decode a 10 M-node map whole (10 GB of fp16)."""
    crc = 0
    for part in graph.embedding_chunks("localization", DECODE_CHUNK):
        raw: Any = np.ascontiguousarray(part).reshape(-1).view(np.uint8)
        crc = zlib.crc32(memoryview(raw), crc)
    return f"{crc:08x}"


def localization_dim(graph: EmbeddingPoseGraph) -> int:
    """Dimensions of the map's localization vectors (its codec's on a map keeping codes only:
    nothing decoded)."""
    if "localization" not in graph.embeddings and "localization" in graph.codecs:
        return graph.codecs["localization"].dim
    return int(graph.embedding("localization").shape[1])


def _undetermined_reasons(graph: EmbeddingPoseGraph) -> str | None:
    """Why no statistic of this map can be calibrated, or None."""
    if "localization" not in graph.modalities:
        return "the map has no localization embeddings"
    if len(graph) < MIN_VERDICT_NODES:
        return (f"the map has {len(graph)} nodes; a verdict needs at least {MIN_VERDICT_NODES} (map more "
                "of the place)")
    dim = localization_dim(graph)
    if dim < MIN_VERDICT_DIM:
        return (f"its localization vectors have {dim} dimensions; a verdict needs at least "
                f"{MIN_VERDICT_DIM} (a larger map gives its PCA more components)")
    return None


def calibrate(graph: EmbeddingPoseGraph, profile: RelocProfile | None = None,
              max_nodes: int = MAX_CALIBRATION_NODES) -> Thresholds:
    """The map's thresholds under `profile` (default: the map's): from its held-out frames when
    it has them, else by leave-one-out re-localization of its own nodes (module doc); a
    statistic the map cannot calibrate is left None with the reason in `undetermined`."""
    profile = profile or map_profile(graph)
    config = profile.bundle_config()
    stamp: dict[str, Any] = {"profile": profile.to_dict(), "fingerprint": embedding_fingerprint(graph),
                             "nodes": len(graph), "calibrated": f"{calibration_date()} epg {epg.__version__}"}
    why = _undetermined_reasons(graph)
    if why is not None:
        return Thresholds(None, None, {"simple": 0, "bundle": 0},
                          undetermined={"simple": why, "bundle": why}, **stamp)
    found = held_out_search(graph, config)
    held = held_out_scores(graph, config, found)
    undetermined: dict[str, str] = {}
    appearance: float | None = None
    if held is not None:
        top, supports, medians = held
        simple = SIMPLE_MARGIN * float(np.quantile(top, HELD_OUT_QUANTILE)) if len(top) else None
        bundle = BUNDLE_MARGIN * float(np.quantile(supports, HELD_OUT_QUANTILE)) if len(supports) else None
        if len(medians):
            appearance = APPEARANCE_MARGIN * float(np.quantile(medians, HELD_OUT_QUANTILE))
        samples, rule, source = {"simple": len(top), "bundle": len(supports)}, HELD_OUT_RULE, "held-out"
        radius = LOOK_ALIKE_RADIUS_COARSE * environment_of_build(graph.build, graph.grid.dl).coarse_m
        alike = look_alike_scores(graph, radius, found)
        if alike is not None:
            simple, appearance = _raise_above_look_alikes(simple, appearance, top, medians, alike,
                                                          undetermined)
            samples["look_alike_frames"], samples["look_alike_bundles"] = len(alike[0]), len(alike[1])
    else:
        simple_scores, bundles = loo_scores(graph, max_nodes, config)
        simple = float(np.quantile(simple_scores, SIMPLE_QUANTILE)) if len(simple_scores) else None
        bundle = LOO_BUNDLE_MARGIN * float(np.quantile(bundles, BUNDLE_QUANTILE)) if len(bundles) else None
        samples = {"simple": len(simple_scores), "bundle": len(bundles)}
        rule, source = LOO_RULE, "leave-one-out"
    if samples["simple"] < MIN_HELD_OUT_FRAMES:
        undetermined["simple"] = (f"only {samples['simple']} calibration queries (at least "
                                  f"{MIN_HELD_OUT_FRAMES} needed)")
    if samples["bundle"] < MIN_HELD_OUT_RUNS:
        undetermined["bundle"] = (f"only {samples['bundle']} calibration bundles (at least "
                                  f"{MIN_HELD_OUT_RUNS} needed: a longer build holds more)")
    if "simple" in undetermined:
        undetermined.setdefault("bundle", undetermined["simple"])
    return Thresholds(None if "simple" in undetermined else simple,
                      None if "bundle" in undetermined else bundle, samples, rule, source,
                      undetermined, appearance=appearance, **stamp)


def _raise_above_look_alikes(simple: float | None, appearance: float | None, top: NDArray[np.float64],
                             medians: NDArray[np.float64],
                             alike: tuple[NDArray[np.float64], NDArray[np.float64]],
                             undetermined: dict[str, str]) -> tuple[float | None, float | None]:
    """The image and bundle-appearance thresholds raised to reject LOOK_ALIKE_QUANTILE of what
    look-alike places score; a statistic whose raised threshold would reject too many of the
    map's own held-out queries goes into `undetermined` with the figures."""
    raised = []
    for statistic, threshold, own, others, what in (
            ("simple", simple, top, alike[0], "held-out frames"),
            ("bundle", appearance, medians, alike[1], "held-out bundles")):
        others = others[np.isfinite(others)]
        if threshold is not None and len(others):
            threshold = max(threshold, float(np.quantile(others, LOOK_ALIKE_QUANTILE)))
            share = float(np.mean(own >= threshold))
            if share < SEPARATION_KNOWN_SHARE:
                undetermined[statistic] = (
                    f"its places look too much like places it did not see: a threshold that rejects "
                    f"{LOOK_ALIKE_QUANTILE:.0%} of look-alike places keeps only {share:.0%} of its own "
                    f"{what}")
        raised.append(threshold)
    return raised[0], raised[1]


def store_thresholds(graph: EmbeddingPoseGraph, thresholds: Thresholds) -> None:
    """Keep `thresholds` with the map (saved in its metadata by `save_map`)."""
    graph.build[VERDICT_KEY] = thresholds.to_dict()


def stored_thresholds(graph: EmbeddingPoseGraph) -> Thresholds | None:
    stored = graph.build.get(VERDICT_KEY)
    return Thresholds.from_dict(stored) if isinstance(stored, dict) else None


def map_thresholds(graph: EmbeddingPoseGraph, profile: RelocProfile | None = None) -> Thresholds:
    """The thresholds for `profile` (default: the map's): the stored ones when they were
    calibrated under an equivalent profile, else calibrated now and kept with the graph in
    memory (never written into its `build`: a served map's metadata does not change under a
    reader). Maps stored before profiles existed are recalibrated under today's rules."""
    profile = profile or map_profile(graph)
    stored = stored_thresholds(graph)
    if stored is not None and stored.profile and \
            profile.calibrated_like(RelocProfile.from_dict(stored.profile)):
        return stored
    key = "verdict:" + repr(sorted(profile.to_dict().items()))
    return graph.derived(key, lambda g: calibrate(g, profile), *graph.embeddings.values(),
                         *graph.codes.values(), graph.extras.get(HELD_OUT_EMBEDDING))


def verdict_problem(graph: EmbeddingPoseGraph) -> str | None:
    """Why the stored thresholds do not fit the map (`epg verify` warns), or None."""
    stored = stored_thresholds(graph)
    if stored is None:
        return "the map stores no known/unknown thresholds (they are calibrated when first asked)"
    if stored.fingerprint and stored.fingerprint != embedding_fingerprint(graph):
        return ("the known/unknown thresholds were calibrated on other embeddings or nodes than the map "
                "holds (recalibrate: epg compress/merge do; or rebuild)")
    if stored.profile and not map_profile(graph).calibrated_like(RelocProfile.from_dict(stored.profile)):
        return "the known/unknown thresholds were calibrated under another re-localization profile"
    return None


def assess(graph: EmbeddingPoseGraph, estimate: PoseEstimate, profile: RelocProfile | None = None,
           views: ViewCheck | None = None) -> Verdict:
    """The map's verdict on a re-localization estimate made under `profile` (default: the
    map's): one call for Python users, what `epg locate` prints. `views`: how the map's node
    images judge a bundle's estimate (`epg.tasks.align_views.bundle_views`), asked only when its
    frames' consistency falls short."""
    thresholds = map_thresholds(graph, profile)
    calibration = "stored" if thresholds == stored_thresholds(graph) else "recalibrated"
    verdict = judge(thresholds, estimate.method, statistic_of(estimate), estimate.appearance,
                    estimate.consistency, views)
    return replace(verdict, calibration=calibration)


def statistic_of(estimate: PoseEstimate) -> float:
    """What an estimate is judged by: the top cosine (`raw_score`) of an image query, or a
    bundle's support (its `confidence`: the best vote's score over the vote weight of all its
    frames, about 1 when every frame agrees, whatever the bundle size or weighting)."""
    if METHOD_STATISTIC.get(estimate.method) == "simple":
        return float(estimate.raw_score)
    return float(estimate.confidence)


def judge(thresholds: Thresholds, method: str, value: float, appearance: float | None = None,
          consistency: float | None = None, views: ViewCheck | None = None) -> Verdict:
    """The verdict on an estimate of `method` whose statistic (`statistic_of`: top cosine, or
    bundle support) is `value`; a bundle's frames must also match the map's nodes where the
    estimate puts them (`consistency`, or else the node images confirm it: `views`) or, without
    that, reach the map's appearance threshold with their median top cosine (`appearance`)
    (`verdict_rule`: the rule and its numbers)."""
    return verdict_rule(thresholds, method).decide(value, appearance, consistency, views)


def calibrate_and_store(graph: EmbeddingPoseGraph, profile: RelocProfile | None = None) -> Thresholds:
    """Calibrate the map's known/unknown thresholds under its profile and keep both in it: what
    `epg build`, `epg compress` and `epg merge` run before they write a map (pass it as
    `epg.mapping.build.main(..., before_save=...)` to write the same bytes from Python)."""
    profile = profile or map_profile(graph)
    store_profile(graph, profile)
    thresholds = calibrate(graph, profile)
    store_thresholds(graph, thresholds)
    return thresholds
