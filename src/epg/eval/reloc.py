"""`epg eval reloc`: the paper's re-localization benchmark (Table II) on any protocol.

For one localization encoder, on the same queries:
- `anyloc`: every map frame in the database with its full VLAD (AnyLoc);
- `anyloc-pca`: every map frame, VLAD reduced by a PCA fitted on all map frames;
- `simple`: the EPG's nodes (PCA fitted on the nodes), top-1 node;
- `bundle`: Spatial Gaussian Votes over K_b frames around the query, K_c candidates each;
- `icp`: the K_c candidates of the query refined by ICP of its depth against the scene cloud;
- `icp-bundle`: votes over ICP-refined candidates of every bundle frame;
- `chance`: uniformly random nodes (averaged over many draws).

Queries: frames of the query scenes within the coarse threshold of a map node, thinned to be
at least `thin` apart. Bundles use the ground-truth relative poses as odometry, as the paper.
Each frame is encoded once (raw descriptors), then projected for each database.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from epg.data.detect import open_sequence
from epg.data.frame import Frame
from epg.encoders.base import Encoder, create_encoder, l2_normalize
from epg.errors import EpgError
from epg.eval.protocol import Protocol, Scene, load_alignments, open_scenes
from epg.eval.recall import chance_recall, correct_at_k, covered_by_map, thin_queries, wilson_interval
from epg.flags import DEVICE_HELP, count, setting
from epg.geometry.grid import GridConfig
from epg.geometry.poses import pose_errors
from epg.graph.codec import CodecSpec
from epg.graph.compress import compress_graph
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import save_map
from epg.mapping.builder import BuildConfig, SequenceInput, build_map, image_batches, world_up
from epg.tasks.icp import FrameClouds
from epg.tasks.index import EmbeddingIndex
from epg.tasks.profile import map_profile, store_profile
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import BundleConfig, bundle_relocalize
from epg.tasks.verdict import (
    METHOD_STATISTIC,
    STATES,
    Thresholds,
    calibrate,
    judge,
    statistic_of,
    store_thresholds,
)

KS = (1, 5)


@dataclass
class EvalOptions:
    """How `epg eval reloc` evaluates a protocol (its flags are declared on the fields)."""

    localization: str = setting("effnet-vlad", metavar="NAME")
    methods: tuple[str, ...] = field(default_factory=lambda: tuple(METHOD_REGISTRY))
    """Methods to score (default: every registered one, see `register_method`)."""
    device: str | None = setting(help=DEVICE_HELP)
    batch_size: int = 16
    max_queries: int | None = setting(type=count(1))
    chance_draws: int = 200
    icp_voxel: float = 0.1
    cloud_voxel: float = 0.05
    bundle_estimate: str | None = setting(
        choices=["best", "mean"],
        help="bundle estimate: best vote (paper) or mean of its neighbours (protocol's)")
    """Override of the protocol's bundle estimate (`best` or `mean`)."""
    data_root: Path = Path(".")
    alignment_file: Path | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        flag="--alignment", type=Path, metavar="JSON",
        help="4x4 world transforms by scene name or sequence (e.g. KITTI \"07\" from GPS) for "
             "cross-sequence pairs")
    codec: str | None = setting(metavar="opqM|pqM",
                                help="compress the map's embeddings (e.g. opq64) and query the codes")
    """Compress the map's embeddings with this codec (e.g. `opq64`) before querying; forced,
    so small protocol maps measure the codes rather than keep fp16."""
    semantic: str = setting(
        "none", help="a semantic encoder to build in too (re-localization uses the localization encoder; "
                     "with --codec the text-query top-10 overlap is reported)")
    """A semantic encoder to build into the map too; with `codec`, the text-query top-10
    overlap between the fp16 and the compressed map is reported."""
    texts: tuple[str, ...] = ("chair", "table", "sofa", "door", "window", "plant", "cup", "bottle",
                              "kettle", "refrigerator", "sink", "oven", "shelf", "book", "lamp",
                              "picture", "bed", "computer", "stairs", "car")
    foreign: tuple[Path, ...] = ()
    """Sequences of places the map never saw: their bundles should be judged `unknown`."""
    max_foreign: int = setting(100, type=count(1), metavar="N",
                               help="foreign queries per --foreign sequence at most ({default})")
    """Foreign queries per sequence at most (evenly spread after thinning)."""
    save_map: Path | None = None
    """Write the map the evaluation built here, with the profile and verdict thresholds it
    judged under, so that `epg locate` re-runs any query of the table on the same map."""


def precision_coverage(rows: list[QueryRow], key: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(coverage %, precision %) of one method's queries, the most confident kept first."""
    order = np.argsort([-r.confidence for r in rows], kind="stable")
    hits = np.array([rows[i].correct[key] for i in order], dtype=float)
    n = np.arange(1, len(hits) + 1)
    return 100 * n / max(len(hits), 1), 100 * np.cumsum(hits) / n


def plot_confidence(rows: list[QueryRow], path: Path, key: str = "coarse@1") -> Path:
    """Precision against coverage (queries kept, most confident first) for each method: how far
    a robot can trust an estimate when it acts only above a confidence threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from epg.io.atomic import atomic_output

    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=110)
    for method in dict.fromkeys(r.method for r in rows):
        ax.plot(*precision_coverage([r for r in rows if r.method == method], key), label=method)
    ax.set_xlabel("queries kept, most confident first (%)")
    ax.set_ylabel(f"precision, {key} (%)")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    from epg.io.images import PLOT_SUFFIXES

    try:
        with atomic_output(path, suffixes=PLOT_SUFFIXES) as tmp:
            fig.savefig(tmp, format=Path(path).suffix.lstrip(".").lower())
    finally:
        plt.close(fig)
    return path


RECALLS = {"coarse_r1": "coarse@1", "coarse_r5": "coarse@5", "fine_r1": "fine@1", "fine_r5": "fine@5"}
"""MethodResult field -> QueryRow.correct key."""


@dataclass
class MethodResult:
    method: str
    coarse_r1: float
    coarse_r5: float
    fine_r1: float
    fine_r5: float
    descriptors: int
    bytes: int
    seconds_per_query: float
    confidence: dict[str, Any] = field(default_factory=dict)
    queries: int = 0
    """Queries behind each recall (the n of its interval)."""
    coarse_r1_ci: tuple[float, float] = (0.0, 100.0)
    coarse_r5_ci: tuple[float, float] = (0.0, 100.0)
    fine_r1_ci: tuple[float, float] = (0.0, 100.0)
    fine_r5_ci: tuple[float, float] = (0.0, 100.0)
    """95 % Wilson intervals of the recalls, percent."""
    median_error_m: float | None = None
    median_error_deg: float | None = None
    """Median position and rotation error of the top estimate over all queries."""
    median_error_m_correct: float | None = None
    median_error_deg_correct: float | None = None
    """The same over the queries whose top estimate is coarse-correct (None when there are none)."""
    verdicts: VerdictShares | None = None
    """How the map's verdict split the (real) queries: known, unknown, undetermined, each a
    share of all of them (None for methods without a verdict)."""
    foreign_verdicts: VerdictShares | None = None
    """The same over the queries from places the map never saw (`--foreign`)."""

    def recall_text(self, key: str) -> str:
        """`81.0 [72.2, 87.5]`: the recall and its 95 % interval."""
        lo, hi = getattr(self, f"{key}_ci")
        return f"{getattr(self, key):.1f} [{lo:.1f}, {hi:.1f}]"


@dataclass(frozen=True)
class Share:
    """How many queries got one verdict state: the count, its percentage of all queries and
    the 95 % Wilson interval of that percentage."""

    count: int
    rate: float
    ci: tuple[float, float]


@dataclass(frozen=True)
class VerdictShares:
    """The map's verdicts on a set of queries: known, unknown and undetermined, each a share of
    ALL the queries (they sum to 100 %). An undetermined query is one the robot cannot act on,
    so it stays in the denominator."""

    queries: int
    known: Share
    unknown: Share
    undetermined: Share

    @classmethod
    def from_counts(cls, counts: Mapping[str, int]) -> VerdictShares | None:
        """Shares from a count per state (None when there is no query)."""
        extra = sorted(set(counts) - set(STATES))
        if extra:
            raise ValueError(f"unknown verdict state(s) {', '.join(extra)}")
        n = sum(counts.values())
        if not n:
            return None
        return cls(n, *(Share(c, 100.0 * c / n, wilson_interval(c, n))
                        for c in (int(counts.get(state, 0)) for state in STATES)))

    @classmethod
    def of(cls, states: Sequence[str]) -> VerdictShares | None:
        """Shares of a list of verdict states (`Verdict.state`)."""
        counts = dict.fromkeys(STATES, 0)
        for state in states:
            counts[state] = counts.get(state, 0) + 1
        return cls.from_counts(counts)

    def share(self, state: str) -> Share:
        return {"known": self.known, "unknown": self.unknown, "undetermined": self.undetermined}[state]

    def text(self, state: str) -> str:
        """`92.3 [83.2, 96.7] (60/65)`: a state's share, its interval and count of all queries."""
        s = self.share(state)
        return f"{s.rate:.1f} [{s.ci[0]:.1f}, {s.ci[1]:.1f}] ({s.count}/{self.queries})"


VERDICT_TABLE_HEADER = [
    "Verdict (thresholds calibrated by the map itself, as `epg build` stores them): each state's "
    "share of ALL queries in percent, with its 95 % Wilson interval and (count/n). Real queries should "
    "be known, queries from places the map never saw (`--foreign`) unknown; undetermined is the map "
    "saying it cannot tell, which a robot cannot act on.", "",
    "| method | known | unknown | undetermined | foreign: known | foreign: unknown | foreign: undetermined |",
    "|---|---|---|---|---|---|---|"]


def verdict_table(rows: Sequence[tuple[str, VerdictShares | None, VerdictShares | None]]) -> list[str]:
    """The verdict table's lines: per method, the three shares of its real and foreign queries
    (no lines when no method has a verdict)."""
    judged = [r for r in rows if r[1] is not None or r[2] is not None]
    if not judged:
        return []
    lines = list(VERDICT_TABLE_HEADER)
    for method, real, foreign in judged:
        cells = [("-" if shares is None else shares.text(state))
                 for shares in (real, foreign) for state in STATES]
        lines.append(f"| {method} | {' | '.join(cells)} |")
    return lines


def _error_text(metres: float | None, degrees: float | None) -> str:
    if metres is None or degrees is None:
        return "-"
    return f"{metres:.2f} m, {degrees:.1f} deg"


def _median(values: list[float]) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.median(finite)) if finite else None


def method_result(name: str, rows: list[QueryRow], descriptors: int, nbytes: int,
                  seconds_per_query: float) -> MethodResult:
    """A table row from a method's per-query rows: recalls with their query count and Wilson
    intervals, median errors (all queries, coarse-correct ones) and the confidence's precision."""
    n = len(rows)
    hits = {field: sum(r.correct[key] for r in rows) for field, key in RECALLS.items()}
    recall = {field: 100.0 * h / n if n else 0.0 for field, h in hits.items()}
    correct = [r for r in rows if r.correct["coarse@1"]]
    result = MethodResult(
        name, recall["coarse_r1"], recall["coarse_r5"], recall["fine_r1"], recall["fine_r5"],
        descriptors, nbytes, seconds_per_query,
        precision_by_confidence(np.array([r.confidence for r in rows]),
                                np.array([r.correct["coarse@1"] for r in rows], dtype=bool)),
        queries=n, median_error_m=_median([r.error_m for r in rows]),
        median_error_deg=_median([r.error_deg for r in rows]),
        median_error_m_correct=_median([r.error_m for r in correct]),
        median_error_deg_correct=_median([r.error_deg for r in correct]))
    for f in RECALLS:
        setattr(result, f"{f}_ci", wilson_interval(hits[f], n))
    states = [r.verdict for r in rows if r.verdict is not None]
    if states:
        result.verdicts = VerdictShares.of(states)
    return result


@dataclass
class QueryRow:
    query: str
    method: str
    estimate: list[float]
    error_m: float
    error_deg: float
    correct: dict[str, bool]
    confidence: float
    verdict: str | None = None
    """The map's verdict on the estimate: known, unknown or undetermined (None for methods
    without one, e.g. AnyLoc)."""

    @property
    def known(self) -> bool | None:
        """True, False, or None (undetermined, or a method without a verdict)."""
        return None if self.verdict in (None, "undetermined") else self.verdict == "known"


@dataclass
class EvalReport:
    protocol: Protocol
    encoder: str
    queries: int
    methods: list[MethodResult]
    rows: list[QueryRow]
    notes: list[str]
    map_info: dict[str, Any]
    timings: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        return {"protocol": self.protocol.name, "encoder": self.encoder, "queries": self.queries,
                "thresholds": asdict(self.protocol.thresholds),
                "query_filter": self.protocol.query_filter,
                "methods": [asdict(m) for m in self.methods], "map": self.map_info,
                "notes": self.notes, "timings": self.timings}

    def markdown(self) -> str:
        t = self.protocol.thresholds
        ang = f", {t.angle_deg:g} deg" if t.angle_deg is not None else ""
        lines = [f"Re-localization on {self.protocol.name} ({self.queries} queries, "
                 f"{self.protocol.query_filter} filter, encoder {self.encoder}; "
                 f"coarse {t.coarse_m:g} m{ang}, fine {t.fine_m:g} m{ang})", "",
                 "Recall@K in percent with its 95 % Wilson interval over n queries; median error of "
                 "the top estimate over all queries / over the coarse-correct ones.", "",
                 "| method | n | coarse R@1 | coarse R@5 | fine R@1 | fine R@5 | median error | "
                 "median error (correct) | descriptors | size | s/query |",
                 "|---|---|---|---|---|---|---|---|---|---|---|"]
        for m in self.methods:
            size = f"{m.bytes / 2**20:.2f} MiB" if m.bytes else "-"
            desc = str(m.descriptors) if m.descriptors else "-"
            secs = f"{m.seconds_per_query:.3f}" if m.seconds_per_query else "-"
            lines.append(f"| {m.method} | {m.queries} | {' | '.join(m.recall_text(k) for k in RECALLS)} | "
                         f"{_error_text(m.median_error_m, m.median_error_deg)} | "
                         f"{_error_text(m.median_error_m_correct, m.median_error_deg_correct)} | "
                         f"{desc} | {size} | {secs} |")
        table = verdict_table([(m.method, m.verdicts, m.foreign_verdicts) for m in self.methods])
        return "\n".join(lines + ([""] + table if table else []))

    def write_csv(self, path: Path) -> None:
        """Per-query rows as CSV, written atomically."""
        from epg.io.atomic import atomic_output

        with atomic_output(path, suffixes=(".csv",)) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["query", "method", "x", "y", "z", "error_m", "error_deg", "coarse@1", "coarse@5",
                        "fine@1", "fine@5", "confidence", "known", "verdict"])
            for r in self.rows:
                w.writerow([r.query, r.method, *(f"{v:.4f}" for v in r.estimate), f"{r.error_m:.4f}",
                            f"{r.error_deg:.2f}", *(int(r.correct[k]) for k in
                                                    ("coarse@1", "coarse@5", "fine@1", "fine@5")),
                            f"{r.confidence:.5g}", "" if r.known is None else int(r.known), r.verdict or ""])


def precision_by_confidence(confidence: NDArray[np.float64], correct: NDArray[np.bool_]) -> dict[str, Any]:
    """How well a confidence separates right from wrong estimates: precision when keeping the
    most confident 25/50/75/100 % of queries, and average precision."""
    if len(confidence) == 0:
        return {}
    order = np.argsort(-confidence, kind="stable")
    hits = correct[order].astype(float)
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    ap = float((precision * hits).sum() / max(hits.sum(), 1))
    return {"average_precision": 100 * ap,
            **{f"precision_at_{p}pct": 100 * float(precision[max(0, int(np.ceil(len(hits) * p / 100)) - 1)])
               for p in (25, 50, 75, 100)}}


def select_queries(protocol: Protocol, scenes: list[Scene], graph: EmbeddingPoseGraph,
                   max_queries: int | None, log: Callable[[str], None] = lambda _m: None,
                   ) -> list[tuple[int, int]]:
    """(scene, row) of the queries kept by the protocol's filtering and thinning."""
    t = protocol.thresholds
    max_deg = t.angle_deg if protocol.query_filter == "pose" else None
    picked: list[tuple[int, int]] = []
    for s, scene in enumerate(scenes):
        poses = scene.table.poses
        covered = np.flatnonzero(covered_by_map(poses, graph.poses, t.coarse_m, max_deg))
        kept = covered[thin_queries(poses[covered], protocol.thin_distance_m, protocol.thin_angle_deg)]
        log(f"{scene.name}: {len(poses)} frames, {len(covered)} with a map node within "
            f"{t.coarse_m:g} m{f' and {max_deg:g} deg' if max_deg is not None else ''}, "
            f"{len(kept)} after thinning")
        picked += [(s, int(r)) for r in kept]
    if max_queries is not None and len(picked) > max_queries:
        step = len(picked) / max_queries
        picked = [picked[int(i * step)] for i in range(max_queries)]
    return picked


class FeatureCache:
    """Raw features of frames, each computed once: (scene list id, scene, row) -> vector."""

    def __init__(self, encoder: Encoder, batch_size: int, progress: bool) -> None:
        self.encoder, self.batch_size, self.progress = encoder, batch_size, progress
        self.features: dict[tuple[str, int, int], NDArray[np.float32]] = {}
        self.seconds = 0.0
        self.frames = 0

    def compute(self, kind: str, scenes: list[Scene], wanted: list[tuple[int, int]], label: str) -> None:
        todo = sorted({(s, r) for s, r in wanted if (kind, s, r) not in self.features})
        loaders = [scenes[s].sequence.frame(int(scenes[s].table.indices[r])).image for s, r in todo]
        bar = tqdm(total=len(todo), desc=label, unit="img", disable=not self.progress, leave=False)
        done = 0
        for images in image_batches(loaders, self.batch_size):
            t0 = time.perf_counter()
            raw = np.asarray(self.encoder.map_features(images), dtype=np.float32)
            self.seconds += time.perf_counter() - t0
            for (s, r), vector in zip(todo[done:done + len(images)], raw):
                self.features[(kind, s, r)] = vector
            done += len(images)
            bar.update(len(images))
        bar.close()
        self.frames += len(todo)

    def matrix(self, kind: str, keys: list[tuple[int, int]]) -> NDArray[np.float32]:
        return np.stack([self.features[(kind, s, r)] for s, r in keys])

    @property
    def seconds_per_frame(self) -> float:
        return self.seconds / max(self.frames, 1)


@dataclass
class EvalContext:
    """Everything expensive of a protocol run, computed once: the map, the queries, their
    raw features, the ICP target. `score` then evaluates any set of methods on it."""

    protocol: Protocol
    options: EvalOptions
    maps: list[Scene]
    query_scenes: list[Scene]
    graph: EmbeddingPoseGraph
    search: MapSearch
    encoder: Encoder
    queries: list[tuple[int, int]]
    cache: FeatureCache
    map_rows: list[tuple[int, int]]
    methods: tuple[str, ...]
    notes: list[str]
    timings: dict[str, float]
    clouds: Any = None
    """`FrameClouds` of the query frames for the ICP methods (each frame prepared once)."""
    cloud_bytes: int = 0
    thresholds: Thresholds | None = None
    """The verdict thresholds of the map (`epg.tasks.verdict.calibrate`, as `epg build` stores)."""
    foreign_scenes: list[Scene] = field(default_factory=list)
    foreign: list[tuple[int, int]] = field(default_factory=list)
    """(foreign scene, row) of the queries from places the map never saw."""

    def window(self, q: tuple[int, int], bundle: BundleConfig,
               scenes: list[Scene] | None = None) -> tuple[list[tuple[int, int]], int]:
        """Frames of the bundle around query q (every `stride`-th) and the query's place in it."""
        s, r = q
        n = len((scenes or self.query_scenes)[s].table)
        span = (bundle.k_b - 1) * bundle.stride + 1
        if span > n:
            rows = list(range(0, n, max(1, n // bundle.k_b)))[: bundle.k_b]
        else:
            start = min(max(0, r - (span // 2)), n - span)
            rows = list(range(start, start + span, bundle.stride))
        if r not in rows:
            rows[int(np.argmin(np.abs(np.array(rows) - r)))] = r
        return [(s, x) for x in rows], rows.index(r)

    def frame_loader(self, key: tuple[int, int]) -> Callable[[], Frame]:
        """Reads query frame `key` (scene, row) when called."""
        scene = self.query_scenes[key[0]]
        return lambda: scene.sequence.frame(int(scene.table.indices[key[1]]))


def prepare(protocol: Protocol, options: EvalOptions, progress: bool = True,
            log: Callable[[str], None] = lambda _m: None) -> EvalContext:
    """Build the protocol's EPG, select the queries and encode every frame that is needed."""
    timings: dict[str, float] = {}
    maps, query_scenes, notes = open_scenes(protocol, options.data_root,
                                            load_alignments(options.alignment_file))
    grid = _protocol_grid(protocol, maps)
    encoders = _eval_encoders(options)
    encoder = encoders["localization"]
    graph = _build_eval_map(maps, grid, encoders, options, timings, notes, progress, log)
    search = MapSearch(graph, encoders=encoders)
    methods = _runnable_methods(options.methods, maps + query_scenes, notes)
    queries = select_queries(protocol, query_scenes, graph, options.max_queries, log)
    log(f"{len(queries)} queries after filtering and thinning; map has {len(graph)} nodes")
    if not queries:
        raise EpgError(f"no query of protocol '{protocol.name}' is left after filtering "
                       f"({protocol.query_filter} filter: no map node lies within the coarse threshold of "
                       "any query); check the protocol's frames, thresholds and alignment")
    map_rows = [(s, r) for s, scene in enumerate(maps) for r in range(len(scene.table))]
    ctx = EvalContext(protocol, options, maps, query_scenes, graph, search, encoder, queries,
                      FeatureCache(encoder, options.batch_size, progress), map_rows, methods, notes, timings)
    _encode_and_calibrate(ctx, log)
    return ctx


def _protocol_grid(protocol: Protocol, maps: list[Scene]) -> GridConfig:
    """The protocol's grid, with the up vector of its map scenes (in the map's world)."""
    up, _ = world_up([None if s.sequence.up is None else s.world[:3, :3] @ s.sequence.up for s in maps])
    return GridConfig(protocol.grid["dl"], protocol.grid["dtheta_deg"], protocol.grid["dphi_deg"], up)


def _eval_encoders(options: EvalOptions) -> dict[str, Encoder]:
    """The localization encoder (refused unless it is one) and the semantic one unless 'none'."""
    device = {"device": options.device} if options.device else {}
    encoder = create_encoder(options.localization, **device)
    if encoder.modality != "localization":
        raise EpgError(f"'{options.localization}' is not a localization encoder")
    encoders = {"localization": encoder}
    if options.semantic != "none":
        encoders["semantic"] = create_encoder(options.semantic, **device)
    return encoders


def _build_eval_map(maps: list[Scene], grid: GridConfig, encoders: dict[str, Encoder],
                    options: EvalOptions, timings: dict[str, float], notes: list[str],
                    progress: bool, log: Callable[[str], None]) -> EmbeddingPoseGraph:
    """The EPG of the map scenes, compressed with `options.codec` when given (the codecs and
    the text queries' top-10 overlap with the fp16 map go to `notes`, the times to `timings`)."""
    inputs = [SequenceInput(s.sequence, s.name, s.frames, tuple(s.world[:3, 3])) for s in maps]
    t0 = time.perf_counter()
    graph, _ = build_map(inputs, encoders, BuildConfig(grid=grid),
                         batch_size=options.batch_size, progress=progress, log=log)
    timings["build_s"] = time.perf_counter() - t0
    if not options.codec:
        return graph
    fp16 = graph
    t0 = time.perf_counter()
    graph = compress_graph(graph, CodecSpec.parse(options.codec), log=log, force=True)
    timings["compress_s"] = time.perf_counter() - t0
    notes.append(f"codec {options.codec}: " + (", ".join(
        f"{m} {c.name} {c.code_size} B/node ({c.nbits} bits)" for m, c in graph.codecs.items())
        or "map too small, fp16 kept"))
    if "semantic" in encoders and "semantic" in graph.codes:
        overlap = text_overlap(fp16, graph, encoders["semantic"], options.texts)
        timings["text_top10_overlap"] = overlap
        notes.append(f"text queries: top-10 overlap with the fp16 map {overlap:.3f} "
                     f"(mean over {len(options.texts)} texts)")
    return graph


def _runnable_methods(names: tuple[str, ...], scenes: list[Scene], notes: list[str]) -> tuple[str, ...]:
    """`names`, refused when one is not registered, less the ICP methods when some of the
    `scenes` have no depth (said in `notes`)."""
    unknown = [m for m in names if m not in METHOD_REGISTRY]
    if unknown:
        raise EpgError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(METHOD_REGISTRY)}")
    methods = tuple(names)
    if any(METHOD_REGISTRY[m].depth for m in methods) and not all(s.sequence.has_depth for s in scenes):
        notes.append("icp methods skipped: the protocol's scenes have no depth")
        methods = tuple(m for m in methods if not METHOD_REGISTRY[m].depth)
    return methods


def _encode_and_calibrate(ctx: EvalContext, log: Callable[[str], None]) -> None:
    """Encode the queries and their bundles' frames, calibrate the map's verdict thresholds,
    prepare the foreign queries, encode the map frames and the ICP target, as `ctx.methods`
    need."""
    methods, protocol, options = ctx.methods, ctx.protocol, ctx.options
    wanted = set(ctx.queries)
    if any(METHOD_REGISTRY[m].bundle for m in methods):
        for q in ctx.queries:
            wanted.update(ctx.window(q, protocol.bundle)[0])
    ctx.cache.compute("query", ctx.query_scenes, sorted(wanted), "encoding queries")
    profile = map_profile(ctx.graph).with_bundle(protocol.bundle)
    ctx.thresholds = calibrate(ctx.graph, profile)
    if options.save_map is not None:
        store_profile(ctx.graph, profile)
        store_thresholds(ctx.graph, ctx.thresholds)
        log(f"wrote {save_map(ctx.graph, options.save_map)}")
    if options.foreign:
        _prepare_foreign(ctx, log)
    if any(METHOD_REGISTRY[m].map_frames for m in methods):
        ctx.cache.compute("map", ctx.maps, ctx.map_rows, "encoding map frames")
    ctx.timings["encode_s_per_frame"] = ctx.cache.seconds_per_frame
    if any(METHOD_REGISTRY[m].depth for m in methods):
        refiner, ctx.cloud_bytes = _icp_refiner(ctx.maps, options, ctx.timings, log)
        ctx.clouds = FrameClouds(refiner, voxel=options.icp_voxel / 2)


Estimates = dict[tuple[int, int], tuple[NDArray[np.float64], float]]
"""Per query: candidate poses best first ([n, 4, 4]) and the confidence of the first."""


@dataclass
class MethodRun:
    """What one method produced on the prepared queries."""

    estimates: Estimates
    seconds: float
    """Compute time over all queries, encoding excluded (added per frame in the table)."""
    descriptors: int
    nbytes: int
    appearance: dict[tuple[int, int], float] = field(default_factory=dict)
    """Bundles: the median top cosine of each query's frames."""
    consistency: dict[tuple[int, int], float] = field(default_factory=dict)
    """Bundles: how each query's frames match the map where its estimate puts them (the
    verdict's second test, `PoseEstimate.consistency`)."""


@dataclass
class Scoring:
    """What every method reads: the prepared context, the bundle settings, projected queries."""

    ctx: EvalContext
    bundle: BundleConfig
    query_embeddings: dict[tuple[int, int], NDArray[np.float32]]
    progress: bool = False

    def map_run(self, estimates: Estimates, seconds: float, with_cloud: bool = False) -> MethodRun:
        """A run over the EPG's nodes (its size: the node table, plus the cloud for ICP)."""
        nbytes = self.ctx.graph.node_table_bytes() + (self.ctx.cloud_bytes if with_cloud else 0)
        return MethodRun(estimates, seconds, len(self.ctx.graph), nbytes)

    def queries(self, desc: str) -> Any:
        return tqdm(self.ctx.queries, desc=desc, unit="query", disable=not self.progress, leave=False)


@dataclass(frozen=True)
class Method:
    """A re-localization method of the table: its function and what it needs prepared."""

    name: str
    run: Callable[[Scoring], MethodRun]
    depth: bool = False
    """Needs depth images and a scene cloud (ICP)."""
    map_frames: bool = False
    """Needs every map frame encoded (the AnyLoc baselines)."""
    bundle: bool = False
    """Votes over a bundle of frames around each query."""

    def frames_per_query(self, bundle: BundleConfig) -> int:
        return bundle.k_b if self.bundle else 1


METHOD_REGISTRY: dict[str, Method] = {}


def register_method(name: str, depth: bool = False, map_frames: bool = False, bundle: bool = False
                    ) -> Callable[[Callable[[Scoring], MethodRun]], Callable[[Scoring], MethodRun]]:
    """Add a method to the table under `name` (the order of registration is the table's)."""
    def add(fn: Callable[[Scoring], MethodRun]) -> Callable[[Scoring], MethodRun]:
        METHOD_REGISTRY[name] = Method(name, fn, depth, map_frames, bundle)
        return fn

    return add


def _anyloc(scoring: Scoring, pca: bool) -> MethodRun:
    ctx = scoring.ctx
    db_raw = ctx.cache.matrix("map", ctx.map_rows)
    q_raw = ctx.cache.matrix("query", ctx.queries)
    if not pca:
        db, qv = l2_normalize(db_raw), l2_normalize(q_raw)
    else:
        from epg.encoders.vlad import fit_pca

        dim = int(getattr(ctx.encoder, "pca_dim", 0) or ctx.encoder.dim)
        project = fit_pca(db_raw, min(dim, len(db_raw) - 1))
        db, qv = l2_normalize(project(db_raw)), l2_normalize(project(q_raw))
    db_poses = np.concatenate([s.table.poses for s in ctx.maps])
    t0 = time.perf_counter()
    result = EmbeddingIndex(db, "exact").search(qv, max(KS))
    seconds = time.perf_counter() - t0
    estimates = {q: (db_poses[ids[ids >= 0]], float(scores[0]))
                 for q, ids, scores in zip(ctx.queries, result.ids, result.scores)}
    return MethodRun(estimates, seconds, len(db), int(db.shape[0] * db.shape[1] * 4 + db_poses.shape[0] * 96))


@register_method("anyloc", map_frames=True)
def anyloc(scoring: Scoring) -> MethodRun:
    """Every map frame in the database with its full VLAD (AnyLoc)."""
    return _anyloc(scoring, pca=False)


@register_method("anyloc-pca", map_frames=True)
def anyloc_pca(scoring: Scoring) -> MethodRun:
    """Every map frame, VLAD reduced by a PCA fitted on all map frames."""
    return _anyloc(scoring, pca=True)


def _node_search(scoring: Scoring, q: tuple[int, int]) -> tuple[NDArray[np.int64], float, float]:
    """(node ids best first, top score, seconds) of a query's image search over the map."""
    t0 = time.perf_counter()
    result = scoring.ctx.search.index("localization").search(scoring.query_embeddings[q][None], max(KS))
    ids = result.ids[0][result.ids[0] >= 0]
    return ids, float(result.scores[0][0]), time.perf_counter() - t0


@register_method("simple")
def simple(scoring: Scoring) -> MethodRun:
    """The EPG's nodes; the top-1 node is the estimate."""
    estimates: Estimates = {}
    seconds = 0.0
    for q in scoring.queries("simple"):
        ids, top, dt = _node_search(scoring, q)
        estimates[q] = (scoring.ctx.graph.poses[ids], top)
        seconds += dt
    return scoring.map_run(estimates, seconds)


def _bundle(scoring: Scoring, icp: bool) -> MethodRun:
    ctx = scoring.ctx
    estimates: Estimates = {}
    appearance: dict[tuple[int, int], float] = {}
    consistency: dict[tuple[int, int], float] = {}
    seconds = 0.0
    for q in scoring.queries("icp-bundle" if icp else "bundle"):
        frames, middle = ctx.window(q, scoring.bundle)
        t0 = time.perf_counter()
        refine = ctx.clouds.bundle_refine(frames, [ctx.frame_loader(k) for k in frames]) if icp else None
        odometry = np.stack([ctx.query_scenes[k[0]].table.poses[k[1]] for k in frames])
        result = bundle_relocalize(ctx.search, np.stack([scoring.query_embeddings[k] for k in frames]),
                                   odometry, scoring.bundle, refine, middle)
        seconds += time.perf_counter() - t0
        estimates[q] = (np.stack([m.pose for m in result.modes]), result.estimate.confidence)
        appearance[q], consistency[q] = result.estimate.appearance, result.estimate.consistency
    run = scoring.map_run(estimates, seconds, with_cloud=icp)
    run.appearance, run.consistency = appearance, consistency
    return run


@register_method("bundle", bundle=True)
def bundle(scoring: Scoring) -> MethodRun:
    """Spatial Gaussian Votes over K_b frames around the query, K_c candidates each."""
    return _bundle(scoring, icp=False)


@register_method("icp", depth=True)
def icp(scoring: Scoring) -> MethodRun:
    """The K_c candidates of the query refined by ICP of its depth against the scene cloud."""
    ctx = scoring.ctx
    estimates: Estimates = {}
    seconds = 0.0
    for q in scoring.queries("icp"):
        ids, top, dt = _node_search(scoring, q)
        t0 = time.perf_counter()
        refined = [ctx.clouds.refine(q, ctx.frame_loader(q), T).pose
                   for T in ctx.graph.poses[ids[:scoring.bundle.k_c]]]
        estimates[q] = (np.stack(refined), top)
        seconds += dt + time.perf_counter() - t0
    return scoring.map_run(estimates, seconds, with_cloud=True)


@register_method("icp-bundle", depth=True, bundle=True)
def icp_bundle(scoring: Scoring) -> MethodRun:
    """Votes over ICP-refined candidates of every bundle frame."""
    return _bundle(scoring, icp=True)


METHODS = tuple(METHOD_REGISTRY)
"""The table's methods, in order (the registry's keys)."""
ICP_METHODS = tuple(m.name for m in METHOD_REGISTRY.values() if m.depth)


def text_overlap(fp16: EmbeddingPoseGraph, coded: EmbeddingPoseGraph, encoder: Encoder,
                 texts: tuple[str, ...], k: int = 10) -> float:
    """Mean share of the fp16 map's top-k nodes that the compressed map also returns, over
    text queries (how much compression changes the answer to a user's words)."""
    exact = MapSearch(fp16, index_kind="exact", encoders={"semantic": encoder})
    coded_search = MapSearch(coded, encoders={"semantic": encoder})
    shares = []
    for text in texts:
        a = {h.node for h in exact.text(text, k)}
        b = {h.node for h in coded_search.text(text, k)}
        shares.append(len(a & b) / max(len(a), 1))
    return float(np.mean(shares)) if shares else 1.0


def _prepare_foreign(ctx: EvalContext, log: Callable[[str], None]) -> None:
    """Open and encode the `--foreign` sequences: thinned frames and their bundle windows."""
    protocol, options = ctx.protocol, ctx.options
    for path in options.foreign:
        sequence = open_sequence(path)
        table = sequence.pose_table()
        scene = Scene({"scene": f"foreign:{Path(path).name}", "path": str(path)}, sequence, table)
        kept = thin_queries(table.poses, protocol.thin_distance_m, protocol.thin_angle_deg)
        if len(kept) > options.max_foreign:
            kept = kept[np.linspace(0, len(kept) - 1, options.max_foreign).astype(np.int64)]
        ctx.foreign += [(len(ctx.foreign_scenes), int(r)) for r in kept]
        ctx.foreign_scenes.append(scene)
        log(f"foreign {path}: {len(table)} frames, {len(kept)} queries after thinning")
    wanted = set(ctx.foreign)
    if "bundle" in ctx.methods:
        for q in ctx.foreign:
            wanted.update(ctx.window(q, protocol.bundle, ctx.foreign_scenes)[0])
    ctx.cache.compute("foreign", ctx.foreign_scenes, sorted(wanted), "encoding foreign frames")


def foreign_verdicts(ctx: EvalContext, bundle: BundleConfig,
                     project: Callable[[NDArray[np.float32]], NDArray[np.float32]]) -> dict[str, list[str]]:
    """The map's verdict states on the foreign queries, for `simple` and `bundle` (every query:
    known, unknown or undetermined)."""
    out: dict[str, list[str]] = {}
    if not ctx.foreign or ctx.thresholds is None:
        return out
    keys = sorted({k[1:] for k in ctx.cache.features if k[0] == "foreign"})
    emb = dict(zip(keys, project(ctx.cache.matrix("foreign", keys)), strict=True))
    for method in ("simple", "bundle"):
        if method not in ctx.methods:
            continue
        verdicts = []
        for q in ctx.foreign:
            if method == "simple":
                result = ctx.search.index("localization").search(emb[q][None], 1)
                verdict = judge(ctx.thresholds, method, float(result.scores[0][0]))
            else:
                frames, middle = ctx.window(q, bundle, ctx.foreign_scenes)
                odometry = np.stack([ctx.foreign_scenes[k[0]].table.poses[k[1]] for k in frames])
                found = bundle_relocalize(ctx.search, np.stack([emb[k] for k in frames]), odometry,
                                          bundle, middle=middle)
                verdict = judge(ctx.thresholds, method, statistic_of(found.estimate),
                                found.estimate.appearance, found.estimate.consistency)
            verdicts.append(verdict.state)
        out[method] = verdicts
    return out


def score(ctx: EvalContext, methods: tuple[str, ...] | None = None, bundle: BundleConfig | None = None,
          progress: bool = False) -> EvalReport:
    """Recall@K of each method on the prepared queries (the table's rows)."""
    protocol, options, graph, cache = ctx.protocol, ctx.options, ctx.graph, ctx.cache
    methods = tuple(m for m in (methods or ctx.methods) if m in ctx.methods)
    bundle = bundle or (replace(protocol.bundle, estimate=options.bundle_estimate)
                        if options.bundle_estimate else protocol.bundle)
    queries, query_scenes = ctx.queries, ctx.query_scenes
    truth = {q: query_scenes[q[0]].table.poses[q[1]] for q in queries}
    keys = sorted(k[1:] for k in cache.features if k[0] == "query")
    embeddings: dict[tuple[int, int], NDArray[np.float32]] = {}
    if keys:  # a world whose queries were all filtered out scores an empty table
        embeddings = dict(zip(keys, ctx.encoder.project(cache.matrix("query", keys)), strict=True))
    scoring = Scoring(ctx, bundle, embeddings, progress)
    runs = {name: METHOD_REGISTRY[name].run(scoring) for name in methods}

    thr = protocol.thresholds
    results, rows = [], []
    foreign = foreign_verdicts(ctx, bundle, ctx.encoder.project)
    labels = {q: f"{query_scenes[q[0]].name}:{int(query_scenes[q[0]].table.indices[q[1]])}" for q in queries}
    for name in methods:
        run = runs[name]
        frames = METHOD_REGISTRY[name].frames_per_query(bundle)
        mine = []
        for q in queries:
            poses, conf = run.estimates[q]
            coarse = correct_at_k(poses, truth[q], thr.coarse_m, thr.angle_deg, KS)
            fine = correct_at_k(poses, truth[q], thr.fine_m, thr.angle_deg, KS)
            correct = {"coarse@1": coarse[1], "coarse@5": coarse[5], "fine@1": fine[1], "fine@5": fine[5]}
            err_m, err_deg = pose_errors(poses[0], truth[q]) if len(poses) else ([np.inf], [np.inf])
            state = (judge(ctx.thresholds, name, conf, run.appearance.get(q), run.consistency.get(q)).state
                     if ctx.thresholds is not None and name in METHOD_STATISTIC else None)
            mine.append(QueryRow(labels[q], name, list(poses[0][:3, 3]) if len(poses) else [np.nan] * 3,
                                 float(err_m[0]), float(err_deg[0]), correct, conf, state))
        rows += mine
        per_query = run.seconds / max(len(queries), 1) + frames * cache.seconds_per_frame
        result_m = method_result(name, mine, run.descriptors, run.nbytes, per_query)
        if foreign.get(name):
            result_m.foreign_verdicts = VerdictShares.of(foreign[name])
        results.append(result_m)
    truth_stack = np.stack([truth[q] for q in queries]) if queries else np.zeros((0, 4, 4))
    chance = [chance_recall(graph.poses, truth_stack, m, thr.angle_deg, k, options.chance_draws)
              for m in (thr.coarse_m, thr.fine_m) for k in KS]
    n = len(queries)
    chance_row = MethodResult("chance", chance[0], chance[1], chance[2], chance[3], 0, 0, 0.0, queries=n)
    for f, c in zip(RECALLS, chance, strict=True):
        setattr(chance_row, f"{f}_ci", wilson_interval(round(c * n / 100), n))
    results.append(chance_row)
    map_info = {"nodes": len(graph), "map_frames": len(ctx.map_rows),
                "node_table_bytes": graph.node_table_bytes(), "encoder": graph.encoders["localization"],
                "bundle": asdict(bundle)}
    return EvalReport(protocol, options.localization, len(queries), results, rows, list(ctx.notes),
                      map_info, dict(ctx.timings))


def evaluate(protocol: Protocol, options: EvalOptions, progress: bool = True,
             log: Callable[[str], None] = lambda _m: None) -> EvalReport:
    """Run the protocol: build the EPG, encode queries once, score every method."""
    return score(prepare(protocol, options, progress, log), progress=progress)


def _icp_refiner(maps: list[Scene], options: EvalOptions, timings: dict[str, float],
                 log: Callable[[str], None]) -> tuple[Any, int]:
    """The scene cloud of the map scenes (mesh or fused depth, map world) and its ICP target."""
    from epg.data.fusion import scene_cloud_for
    from epg.geometry.points import merge_clouds
    from epg.tasks.icp import IcpRefiner

    t0 = time.perf_counter()
    clouds = [scene_cloud_for(s.sequence, voxel=options.cloud_voxel, offset=s.world[:3, 3],
                              frames=s.frames) for s in maps]
    cloud = merge_clouds(clouds)
    timings["scene_cloud_s"] = time.perf_counter() - t0
    log(f"scene cloud: {len(cloud.points)} points, {cloud.nbytes / 1e6:.1f} MB, "
        f"{timings['scene_cloud_s']:.1f} s")
    t0 = time.perf_counter()
    refiner = IcpRefiner(cloud.points, voxel=options.icp_voxel)
    timings["icp_prepare_s"] = time.perf_counter() - t0
    return refiner, int(cloud.nbytes)
