"""Can a robot act on the known/unknown verdict? Its three states on own and foreign queries.

    python benchmarks/bench_verdict.py [--worlds DIR] [--seeds 0,1,2,3] [--sizes 150,300,600,900]
                                       [--redkitchen] [--rk-sizes 250,500]
                                       [--kitti SEQ ...] [--tum SEQ ...] [--tum-map DATASET]
                                       [--node-sizes 10,30,100,1000 --sweep-world DIR]
                                       [--images] [--maps DIR] [--json OUT.json]

Every map is built as `epg build` builds it (effnet-vlad localization, thresholds calibrated
under the map's profile) and queried as `epg locate` queries it: bundles of 15 frames, the
profile's stride apart, through `epg.tasks.locate.locate_bundle`, and with `--images` the
middle frame of each bundle alone (`locate_frame`, method simple: the single-image verdict).

Cases (a map and the query sets judged against it):
- generated worlds (`--seeds`, `--sizes`: the first N frames of walk1): walk2 of the same world
  (another route through the same rooms), and 4 bundles of every other seed's walk2 (foreign);
- `--redkitchen`: 7-Scenes RedKitchen, map = the first N of frames 0-499, queries from frames
  500-999 (the other half), foreign = the instant-ngp fox;
- `--kitti SEQ` (repeatable; a KITTI odometry sequence folder): map = the first half, queries
  from the second half, foreign = every other `--kitti` sequence;
- `--tum SEQ` (repeatable; a TUM RGB-D folder): each sequence against the `--tum-map` map
  (default RedKitchen, all its frames; foreign) and, with two or more, each against the map of
  each other one (TUM's fr1 sequences share the motion-capture frame, so the role is decided
  by position as below);
- `--node-sizes` with `--sweep-world`: maps of the world's walk1 prefixes holding about that
  many nodes (a pose-only pass picks the prefix), queried by its walk2 and by `--seeds`' walk2.

A query of the same place as the map (worlds' walk2, RedKitchen's other half, KITTI's second
half, another TUM sequence) is `own` when the map has a node within the environment's coarse
threshold (0.8 m indoors, 15 m outdoors) and 30 deg of its true pose, and `foreign` when no
node lies within LOOK_ALIKE_RADIUS_COARSE coarse thresholds (a place the map never saw: it
should be unknown); in between it is left out (`edge`). Own queries are split by whether their
estimate is coarse-correct: the figure a robot needs is the share of own CORRECT queries called
known; an own query with a WRONG estimate called known is the worst error and is counted
apart. Own correct bundles whose every frame's true pose has such a node (the map saw the
whole stretch, not only its middle) are also counted apart (`own_correct_whole`): those the
verdict can check frame by frame (docs/design.md section 30). Each state is a share of ALL
the queries of its group, with its 95 % Wilson interval (`epg.eval.reloc.VerdictShares`):
undetermined stays in the denominator (a robot cannot act on it). Local descriptors of an
image are computed once and reused across maps (they do not depend on the map), so the
figures are those of separate builds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.detect import open_sequence
from epg.encoders.effnet import EffNetVladEncoder
from epg.eval.reloc import VerdictShares
from epg.geometry.poses import pose_errors
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping import build
from epg.mapping.builder import default_build_config, plan_nodes
from epg.presets import environment_of_build
from epg.tasks.locate import locate_bundle, locate_frame
from epg.tasks.profile import map_profile
from epg.tasks.query import MapSearch
from epg.tasks.verdict import LOOK_ALIKE_RADIUS_COARSE, STATES, calibrate_and_store

COARSE_DEG = 30.0
BUNDLE = 15
ROLES = ("own", "foreign", "auto")
"""Query roles: own / foreign by construction, or decided by the map's nodes near the truth."""


def cache_local_descriptors() -> None:
    """Memoise EffNet local descriptors by image bytes (the backbone does not depend on the map)."""
    original = EffNetVladEncoder.local_descriptors
    memo: dict[bytes, Any] = {}

    def cached(self: EffNetVladEncoder, images: Any) -> Any:
        keys = [hashlib.blake2b(np.ascontiguousarray(i).tobytes(), digest_size=16).digest() for i in images]
        missing = [i for i, k in zip(images, keys) if k not in memo]
        if missing:
            for k, d in zip([k for k in keys if k not in memo], original(self, missing)):
                memo[k] = d
        return [memo[k] for k in keys]

    EffNetVladEncoder.local_descriptors = cached  # type: ignore[method-assign]


@dataclass(frozen=True)
class QuerySet:
    """Bundles of one sequence judged against a map: `role` own, foreign or auto (by position)."""

    path: Path
    role: str
    count: int
    first: float = 0.0
    """Where in the sequence the bundles start and end, as shares of its length."""
    last: float = 1.0


@dataclass(frozen=True)
class Case:
    """A map (the frames of one dataset) and the query sets judged against it."""

    name: str
    dataset: Path
    frames: slice | None
    queries: tuple[QuerySet, ...]
    dl: float | None = None
    """Position cell of the map (None: the environment's)."""


@dataclass
class Tally:
    """Each query's verdict state by group: `own` (with `own_correct` / `own_wrong` split by
    whether the estimate was coarse-correct), `foreign`, `edge`; for bundles and images."""

    states: dict[str, list[str]] = field(default_factory=dict)
    details: list[dict[str, Any]] = field(default_factory=list)

    def add(self, kind: str, group: str, state: str) -> None:
        self.states.setdefault(f"{kind}:{group}", []).append(state)

    def counts(self) -> dict[str, dict[str, int]]:
        return {key: {s: states.count(s) for s in STATES} for key, states in sorted(self.states.items())}


def bundles_of(path: Path, count: int, stride: int, first: float = 0.0, last: float = 1.0
               ) -> list[tuple[list[Any], NDArray[np.float64]]]:
    """(frames, odometry) of `count` bundles spread over rows [first, last) of the sequence (shares
    of its length): BUNDLE frames, every `stride`-th, as `epg locate --frames A:B` takes them."""
    sequence = open_sequence(path)
    table = sequence.pose_table()
    lo, hi = int(first * len(table)), int(last * len(table))
    span = (BUNDLE - 1) * stride + 1
    if hi - lo < span:
        stride = max(1, (hi - lo - 1) // (BUNDLE - 1))
        span = (BUNDLE - 1) * stride + 1
    if hi - lo < span:
        return []
    starts = np.unique(np.linspace(lo, hi - span, count).astype(np.int64))
    out = []
    for s in starts.tolist():
        rows = np.arange(s, s + span, stride)
        out.append(([sequence.frame(int(table.indices[r])) for r in rows], table.poses[rows]))
    return out


def place_role(graph: EmbeddingPoseGraph, pose: NDArray[np.float64], role: str) -> str:
    """`own` / `foreign` as given; for `auto`, own when a node lies within the coarse threshold
    and COARSE_DEG of `pose`, foreign when none lies within LOOK_ALIKE_RADIUS_COARSE coarse
    thresholds, else `edge`."""
    if role != "auto":
        return role
    coarse = environment_of_build(graph.build, graph.grid.dl).coarse_m
    dxyz, dang = pose_errors(graph.poses, pose)
    if np.any((dxyz <= coarse) & (dang <= COARSE_DEG)):
        return "own"
    return "foreign" if np.all(dxyz > LOOK_ALIKE_RADIUS_COARSE * coarse) else "edge"


def frames_beside_nodes(graph: EmbeddingPoseGraph, poses: NDArray[np.float64]) -> int:
    """How many of a bundle's true `poses` have a node within the coarse threshold and COARSE_DEG:
    the part of its stretch the map saw."""
    coarse = environment_of_build(graph.build, graph.grid.dl).coarse_m
    return sum(bool(np.any((d <= coarse) & (a <= COARSE_DEG)))
               for d, a in (pose_errors(graph.poses, p) for p in poses))


def judge_queries(search: MapSearch, queries: QuerySet, stride: int, images: bool, tally: Tally) -> None:
    """Judge the bundles of `queries` (and their middle frames alone with `images`)."""
    graph = search.graph
    coarse = environment_of_build(graph.build, graph.grid.dl).coarse_m
    for frames, odometry in bundles_of(queries.path, queries.count, stride, queries.first, queries.last):
        middle = len(frames) // 2
        group = place_role(graph, odometry[middle], queries.role)
        seen = frames_beside_nodes(graph, odometry)
        located = [("bundle", locate_bundle(search, frames, odometry))]
        if images:
            located.append(("image", locate_frame(search, frames[middle], method="simple")))
        for kind, location in located:
            verdict, estimate = location.verdict, location.estimate
            assert verdict is not None and estimate is not None
            dxyz, dang = pose_errors(estimate.pose, odometry[middle])
            correct = bool(dxyz[0] <= coarse and dang[0] <= COARSE_DEG)
            tally.add(kind, group, verdict.state)
            if group == "own":
                tally.add(kind, "own_correct" if correct else "own_wrong", verdict.state)
                if correct and kind == "bundle" and seen == len(frames):
                    tally.add(kind, "own_correct_whole", verdict.state)
            tally.details.append({"kind": kind, "group": group, "from": queries.path.name,
                                  "state": verdict.state, "correct": correct,
                                  "statistic": round(verdict.statistic, 4),
                                  "appearance": round(float(estimate.appearance), 4),
                                  "consistency": finite(estimate.consistency),
                                  "seen": seen, "frames": len(frames),
                                  "views": _views_state(location.details.get("views")),
                                  "error_m": round(float(dxyz[0]), 3), "error_deg": round(float(dang[0]), 2),
                                  "reason": verdict.reason})


def _views_state(views: dict[str, Any] | None) -> str | None:
    """How the node images judged a bundle whose consistency fell short: `confirmed` (they made
    it known and set its pose), `refused`, or None (not asked, or no node images)."""
    if views is None:
        return None
    return "confirmed" if views.get("pose_from") else "refused"


def finite(value: float) -> float | None:
    """`value` rounded for the JSON, None where NaN (an image query has no consistency)."""
    return round(float(value), 4) if np.isfinite(value) else None


def share_cell(counts: dict[str, int] | None, state: str) -> str:
    shares = None if counts is None else VerdictShares.from_counts(counts)
    return "-" if shares is None else shares.text(state)


def wrong_cell(counts: dict[str, int] | None) -> str:
    """Own queries with a wrong estimate, and how many of them the map called known."""
    return "-" if counts is None else f"{sum(counts.values())} ({counts['known']} known)"


TABLE_COLUMNS = ("own correct: known", "own correct: undetermined", "own correct: unknown",
                 "own correct, whole stretch seen: known", "own wrong (called known)", "foreign: unknown",
                 "foreign: known", "foreign: undetermined")


def table_cells(counts: dict[str, dict[str, int]], kind: str) -> list[str]:
    correct, wrong = counts.get(f"{kind}:own_correct"), counts.get(f"{kind}:own_wrong")
    foreign, whole = counts.get(f"{kind}:foreign"), counts.get(f"{kind}:own_correct_whole")
    return [share_cell(correct, "known"), share_cell(correct, "undetermined"), share_cell(correct, "unknown"),
            share_cell(whole, "known"), wrong_cell(wrong), share_cell(foreign, "unknown"),
            share_cell(foreign, "known"), share_cell(foreign, "undetermined")]


def add_counts(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, int]]:
    total: dict[str, dict[str, int]] = {}
    for r in rows:
        for key, counts in r["counts"].items():
            slot = total.setdefault(key, dict.fromkeys(STATES, 0))
            for s in STATES:
                slot[s] += counts[s]
    return total


def calibrate_map(graph: EmbeddingPoseGraph) -> None:
    calibrate_and_store(graph)


def build_map(dataset: Path, frames: slice | None, out: Path, dl: float | None = None) -> EmbeddingPoseGraph:
    graph: EmbeddingPoseGraph = build.main([dataset], out, semantic=None, localization="effnet-vlad",
                                           frames=frames, progress=False, before_save=calibrate_map,
                                           dl=dl).graph
    return graph


def frames_for_nodes(dataset: Path, nodes: int) -> slice | None:
    """The shortest prefix of `dataset` whose map holds at least `nodes` nodes (the build's pose
    pass, no image decoded); None when the whole sequence holds fewer."""
    opened = build.open_datasets([dataset])
    inputs = [d.input for d in opened]
    config = default_build_config(inputs)

    def count(n: int) -> int:
        return len(plan_nodes([replace(inputs[0], frames=slice(0, n))], config).frame_index)

    lo, hi = 1, len(inputs[0].sequence.pose_table())
    if count(hi) < nodes:
        return None
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (mid + 1, hi) if count(mid) < nodes else (lo, mid)
    return slice(0, lo)


def world_cases(args: argparse.Namespace, worlds: Path) -> list[Case]:
    seeds = [int(s) for s in args.seeds.split(",") if s]
    sizes = [int(s) for s in args.sizes.split(",") if s]
    extra = [int(s) for s in args.extra_sizes.split(",") if s]
    cases = []
    for i, seed in enumerate(seeds):
        others = tuple(QuerySet(worlds / f"world-{o}" / "walk2", "foreign", args.foreign)
                       for o in seeds if o != seed)
        own = QuerySet(worlds / f"world-{seed}" / "walk2", "auto", args.own)
        for n in sorted(set(sizes + (extra if i == 0 else []))):
            walk1 = worlds / f"world-{seed}" / "walk1"
            cases.append(Case(f"world {seed}", walk1, slice(0, n), (own, *others)))
    return cases


def real_cases(args: argparse.Namespace) -> list[Case]:
    """RedKitchen halves against the fox, KITTI halves against other sequences, TUM sequences
    against the `--tum-map` map and each other (module doc)."""
    root = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    rk, fox = root / "7scenes-redkitchen", root / "nerf-fox"
    cases = []
    if args.redkitchen:
        for n in (int(s) for s in args.rk_sizes.split(",") if s):
            cases.append(Case("redkitchen", rk, slice(0, n), (
                QuerySet(rk, "auto", args.own, 0.5, 1.0), QuerySet(fox, "foreign", args.foreign * 2)),
                args.dl))
    for seq in args.kitti:
        half = len(open_sequence(seq).pose_table()) // 2
        others = tuple(QuerySet(o, "foreign", args.foreign * 2) for o in args.kitti if o != seq)
        cases.append(Case(f"kitti {seq.name}", seq, slice(0, half),
                          (QuerySet(seq, "auto", args.own, 0.5, 1.0), *others), args.dl))
    if args.tum:
        tum_map = args.tum_map or rk
        cases.append(Case(f"{tum_map.name} (tum foreign)", tum_map, None,
                          tuple(QuerySet(t, "foreign", args.foreign * 2) for t in args.tum), args.dl))
        for seq in args.tum:
            others = tuple(QuerySet(o, "auto", args.own) for o in args.tum if o != seq)
            if others:
                cases.append(Case(f"tum {seq.name}", seq, None, others, args.dl))
    return cases


def ensure_worlds(worlds: Path, seeds: Sequence[int]) -> None:
    """Generate the 900-frame 320x240 world of each seed that `worlds` lacks: the maps of
    `--sizes` and the foreign queries of every case (the sweep's too) read them."""
    from epg.world.generate import generate_world

    worlds.mkdir(parents=True, exist_ok=True)
    for seed in seeds:
        if not (worlds / f"world-{seed}" / "walk2").exists():
            generate_world(worlds / f"world-{seed}", seed=seed, frames=900, width=320, height=240)


def sweep_cases(args: argparse.Namespace, worlds: Path) -> tuple[list[Case], list[str]]:
    """Maps of `--sweep-world` walk1 prefixes holding about `--node-sizes` nodes; notes for the
    sizes the walk cannot reach."""
    if not args.node_sizes:
        return [], []
    world = args.sweep_world
    seeds = [int(s) for s in args.seeds.split(",") if s]
    foreign = tuple(QuerySet(worlds / f"world-{o}" / "walk2", "foreign", args.foreign) for o in seeds
                    if (worlds / f"world-{o}").resolve() != world.resolve())
    cases, notes = [], []
    for nodes in (int(s) for s in args.node_sizes.split(",") if s):
        frames = frames_for_nodes(world / "walk1", nodes)
        if frames is None:
            notes.append(f"{world.name}: walk1 holds fewer than {nodes} nodes; no map of that size")
            continue
        cases.append(Case(f"sweep {nodes}", world / "walk1", frames,
                          (QuerySet(world / "walk2", "auto", args.own), *foreign)))
    return cases, notes


def run_case(case: Case, maps: Path, images: bool) -> dict[str, Any]:
    """Judge the case's queries against its map (built into `maps`, or read from there when an
    earlier run built it: builds are deterministic)."""
    t0 = time.perf_counter()
    stop = "all" if case.frames is None else case.frames.stop
    name = case.name.replace(" ", "-").replace("/", "-")
    path = maps / f"{name}-{stop}{'' if case.dl is None else f'-dl{case.dl:g}'}.epg"
    graph = load_map(path) if path.exists() else build_map(case.dataset, case.frames, path, case.dl)
    search = MapSearch(graph)
    stride = map_profile(graph).stride
    tally = Tally()
    for queries in case.queries:
        judge_queries(search, queries, stride, images, tally)
    thresholds = graph.build["verdict"]
    return {"map": case.name, "frames": stop, "nodes": len(graph),
            "dim": int(graph.embedding("localization").shape[1]), "counts": tally.counts(),
            "thresholds": {k: thresholds.get(k) for k in ("simple", "bundle", "appearance", "undetermined",
                                                          "samples")},
            "details": tally.details, "seconds": round(time.perf_counter() - t0, 1)}


def print_tables(rows: list[dict[str, Any]], kinds: Sequence[str]) -> None:
    for kind in kinds:
        header = " | ".join(TABLE_COLUMNS)
        print(f"\n{kind}s\n\n| map | frames | nodes | {header} |")
        print("|---|---|---" + "|---" * len(TABLE_COLUMNS) + "|")
        for r in rows:
            cells = table_cells(r["counts"], kind)
            print(f"| {r['map']} | {r['frames']} | {r['nodes']} | {' | '.join(cells)} |")
        groups: dict[tuple[str, Any], list[dict[str, Any]]] = {}
        for r in rows:
            name = "world" if r["map"].startswith("world ") else r["map"]
            groups.setdefault((name, r["frames"]), []).append(r)
        pooled = {k: g for k, g in groups.items() if len(g) > 1}
        if pooled:
            print(f"\n| maps | frames | nodes (range) | {header} |")
            print("|---|---|---" + "|---" * len(TABLE_COLUMNS) + "|")
            for (name, n), group in sorted(pooled.items(), key=lambda kv: str(kv[0])):
                nodes = [r["nodes"] for r in group]
                cells = table_cells(add_counts(group), kind)
                print(f"| {name} x{len(group)} | {n} | {min(nodes)}-{max(nodes)} | {' | '.join(cells)} |")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=Path, default=None,
                        help="folder with world-SEED/ generated worlds (made here when absent)")
    parser.add_argument("--seeds", default="0,1,2,3")
    parser.add_argument("--sizes", default="150,300,600,900", help="map frames of walk1 ('' for none)")
    parser.add_argument("--extra-sizes", default="", help="more map sizes for the first seed only")
    parser.add_argument("--own", type=int, default=10, help="own bundles per map and query sequence")
    parser.add_argument("--foreign", type=int, default=4, help="foreign bundles per other world")
    parser.add_argument("--redkitchen", action="store_true")
    parser.add_argument("--rk-sizes", default="250,500")
    parser.add_argument("--kitti", type=Path, action="append", default=[], metavar="SEQ")
    parser.add_argument("--tum", type=Path, action="append", default=[], metavar="SEQ")
    parser.add_argument("--tum-map", type=Path, default=None, help="the map TUM sequences are foreign to")
    parser.add_argument("--dl", type=float, default=None,
                        help="position cell of the real-data maps (default: the environment's)")
    parser.add_argument("--node-sizes", default="",
                        help="map sizes in nodes for the sweep, e.g. 10,30,100,1000")
    parser.add_argument("--sweep-world", type=Path, default=None, help="the generated world of the sweep")
    parser.add_argument("--images", action="store_true", help="also judge each bundle's middle frame alone")
    parser.add_argument("--maps", type=Path, default=None,
                        help="folder the maps are built into, and read from when a run built them")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.node_sizes and args.sweep_world is None:
        parser.error("--node-sizes needs --sweep-world")
    return args


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    cache_local_descriptors()
    worlds = args.worlds or Path(tempfile.mkdtemp(prefix="epg-verdict-"))
    cases = world_cases(args, worlds)
    if args.sizes or args.node_sizes:
        ensure_worlds(worlds, [int(s) for s in args.seeds.split(",") if s])
    sweep, notes = sweep_cases(args, worlds)
    cases += real_cases(args) + sweep
    print(f"load average {os.getloadavg()[0]:.1f} at start; worlds in {worlds}", file=sys.stderr)
    maps = args.maps or Path(tempfile.mkdtemp(prefix="epg-verdict-maps-"))
    maps.mkdir(parents=True, exist_ok=True)
    rows = []
    for case in cases:
        row = run_case(case, maps, args.images)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "details"}), file=sys.stderr)
    print_tables(rows, ("bundle", "image") if args.images else ("bundle",))
    for note in notes:
        print(note)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
