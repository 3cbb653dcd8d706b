"""Where does the known/unknown verdict become trustworthy? Correct-verdict rates against map size.

    python benchmarks/bench_verdict.py [--worlds DIR] [--seeds 0,1,2,3] [--sizes 150,300,600,900]
                                       [--redkitchen] [--json OUT.json]

For every generated world (seed) and map size (the first N frames of walk1), the map is built as
`epg build` builds it (effnet-vlad localization, thresholds calibrated under the map's
profile) and bundles are re-localized as `epg locate --sequence ... --frames A:B` does, with
the profile's defaults (`epg.tasks.locate.locate_bundle`):
- own bundles: 15 frames of the same world's walk2 (another route through the same rooms):
  they should be judged known (those whose estimate is not coarse-correct, 0.8 m / 30 deg,
  are counted too, and how many of them were called known);
- foreign bundles: 15 frames of the other seeds' walk2 (places the map never saw): unknown.
With `--redkitchen`, the same on 7-Scenes RedKitchen (map: the first N of frames 0-499, own
bundles from frames 500-999) against the instant-ngp fox. Known, unknown and undetermined
are each a share of ALL the own (or foreign) bundles, with 95 % Wilson intervals
(`epg.eval.reloc.VerdictShares`, what `epg eval reloc` prints): an undetermined bundle is one
the robot cannot act on, so it stays in the denominator. Local descriptors of an image are
computed once and reused across map sizes (they do not depend on the map), so the figures
are those of separate builds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from epg.data.detect import open_sequence
from epg.encoders.effnet import EffNetVladEncoder
from epg.eval.reloc import VerdictShares
from epg.geometry.poses import pose_errors
from epg.mapping import build
from epg.tasks.locate import locate_bundle
from epg.tasks.profile import map_profile
from epg.tasks.query import MapSearch
from epg.tasks.verdict import STATES, calibrate_and_store

COARSE_M, COARSE_DEG = 0.8, 30.0
BUNDLE = 15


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


@dataclass
class Tally:
    """Every bundle's verdict state, own bundles with whether their estimate was coarse-correct."""

    own: list[str] = field(default_factory=list)
    own_wrong: list[str] = field(default_factory=list)
    """States of the own bundles whose estimate was not coarse-correct (also in `own`)."""
    foreign: list[str] = field(default_factory=list)
    supports: dict[str, list[Any]] = field(default_factory=lambda: {"own": [], "foreign": []})

    def counts(self) -> dict[str, Any]:
        return {"own": {s: self.own.count(s) for s in STATES},
                "own_wrong": {s: self.own_wrong.count(s) for s in STATES},
                "foreign": {s: self.foreign.count(s) for s in STATES}}


def bundles_of(path: Path, count: int, stride: int, first: int = 0) -> list[tuple[Any, list[Any], Any]]:
    """(sequence, frames, odometry) of `count` bundles spread over the sequence from row `first`:
    BUNDLE frames, every `stride`-th, as `epg locate --frames A:B` takes them with the profile's stride."""
    sequence = open_sequence(path)
    table = sequence.pose_table()
    span = (BUNDLE - 1) * stride + 1
    if len(table) - first < span:
        stride = max(1, (len(table) - first - 1) // (BUNDLE - 1))
        span = (BUNDLE - 1) * stride + 1
    starts = np.unique(np.linspace(first, len(table) - span, count).astype(np.int64))
    out = []
    for s in starts.tolist():
        rows = np.arange(s, s + span, stride)
        out.append((sequence, [sequence.frame(int(table.indices[r])) for r in rows], table.poses[rows]))
    return out


def judge_bundles(search: MapSearch, bundles: list[Any], own: bool, tally: Tally) -> None:
    for _, frames, odometry in bundles:
        location = locate_bundle(search, frames, odometry)
        verdict = location.verdict
        assert verdict is not None
        key = "own" if own else "foreign"
        correct = False
        if own:
            dxyz, dang = pose_errors(location.estimate.pose, odometry[len(frames) // 2])
            correct = bool(dxyz[0] <= COARSE_M and dang[0] <= COARSE_DEG)
        tally.supports[key].append([round(verdict.statistic, 4), round(location.estimate.appearance, 4),
                                    verdict.state, correct])
        (tally.own if own else tally.foreign).append(verdict.state)
        if own and not correct:
            tally.own_wrong.append(verdict.state)


def shares_cells(counts: dict[str, int]) -> list[str]:
    """The three states' shares of all the bundles counted, with intervals and counts."""
    shares = VerdictShares.from_counts(counts)
    return ["-"] * len(STATES) if shares is None else [shares.text(s) for s in STATES]


def wrong_cell(counts: dict[str, int]) -> str:
    """Own bundles with a wrong estimate, and how many of them the map called known."""
    return f"{sum(counts.values())} ({counts['known']} known)"


def add_counts(rows: list[dict[str, Any]], key: str) -> dict[str, int]:
    return {s: sum(r["counts"][key][s] for r in rows) for s in STATES}


def build_map(dataset: Path, frames: slice, out: Path) -> Any:
    return build.main([dataset], out, semantic=None, localization="effnet-vlad", frames=frames,
                      progress=False, before_save=calibrate_and_store).graph


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=Path, default=None,
                        help="folder with world-SEED/ generated worlds (made here when absent)")
    parser.add_argument("--seeds", default="0,1,2,3")
    parser.add_argument("--sizes", default="150,300,600,900", help="map frames of walk1")
    parser.add_argument("--extra-sizes", default="", help="more map sizes for the first seed only")
    parser.add_argument("--own", type=int, default=10, help="own bundles per map")
    parser.add_argument("--foreign", type=int, default=4, help="foreign bundles per other world")
    parser.add_argument("--redkitchen", action="store_true")
    parser.add_argument("--rk-sizes", default="60,125,250,500")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    cache_local_descriptors()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    sizes = [int(s) for s in args.sizes.split(",") if s]
    extra = [int(s) for s in args.extra_sizes.split(",") if s]
    worlds = args.worlds or Path(tempfile.mkdtemp(prefix="epg-verdict-"))
    for seed in seeds:
        if not (worlds / f"world-{seed}").exists():
            from epg.world.generate import generate_world
            generate_world(worlds / f"world-{seed}", seed=seed, frames=900, width=320, height=240)
    print(f"load average {os.getloadavg()[0]:.1f} at start; worlds in {worlds}", file=sys.stderr)
    rows: list[dict[str, Any]] = []
    scratch = Path(tempfile.mkdtemp(prefix="epg-verdict-maps-"))
    cases: list[tuple[str, Path, slice, Any, Any]] = []
    for i, seed in enumerate(seeds):
        walk2 = worlds / f"world-{seed}" / "walk2"
        others = [worlds / f"world-{o}" / "walk2" for o in seeds if o != seed]
        for n in sorted(set(sizes + (extra if i == 0 else []))):
            cases.append((f"world {seed}", worlds / f"world-{seed}" / "walk1", slice(0, n),
                          lambda stride, w=walk2: bundles_of(w, args.own, stride),
                          lambda stride, o=others: [b for w in o
                                                    for b in bundles_of(w, args.foreign, stride)]))
    if args.redkitchen:
        root = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
        rk, fox = root / "7scenes-redkitchen", root / "nerf-fox"
        for n in (int(s) for s in args.rk_sizes.split(",") if s):
            cases.append(("redkitchen", rk, slice(0, n),
                          lambda stride: bundles_of(rk, args.own, stride, first=500),
                          lambda stride: bundles_of(fox, args.foreign * 2, 1)))
    for name, dataset, frames, own_of, foreign_of in cases:
        t0 = time.perf_counter()
        graph = build_map(dataset, frames, scratch / f"{name.replace(' ', '-')}-{frames.stop}.epg")
        search = MapSearch(graph)
        stride = map_profile(graph).stride
        tally = Tally()
        judge_bundles(search, own_of(stride), True, tally)
        judge_bundles(search, foreign_of(stride), False, tally)
        thresholds = graph.build["verdict"]
        row = {"map": name, "frames": frames.stop, "nodes": len(graph),
               "dim": int(graph.embedding("localization").shape[1]), "counts": tally.counts(),
               "thresholds": {k: thresholds.get(k) for k in ("simple", "bundle", "appearance",
                                                             "undetermined")},
               "supports": tally.supports, "seconds": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    header = ("| own: known | own: unknown | own: undetermined | own, wrong estimate | foreign: known | "
              "foreign: unknown | foreign: undetermined |")
    print(f"| map | frames | nodes | dim {header}")
    print("|---|---|---|---" + "|---" * 7 + "|")
    for r in rows:
        c = r["counts"]
        cells = [*shares_cells(c["own"]), wrong_cell(c["own_wrong"]), *shares_cells(c["foreign"])]
        print(f"| {r['map']} | {r['frames']} | {r['nodes']} | {r['dim']} | {' | '.join(cells)} |")
    by_size: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in rows:
        kind = "world" if r["map"].startswith("world") else r["map"]
        by_size.setdefault((kind, r["frames"]), []).append(r)
    print(f"\n| maps | frames | nodes (range) {header}")
    print("|---|---|---" + "|---" * 7 + "|")
    for (kind, n), group in sorted(by_size.items()):
        nodes = [r["nodes"] for r in group]
        cells = [*shares_cells(add_counts(group, "own")), wrong_cell(add_counts(group, "own_wrong")),
                 *shares_cells(add_counts(group, "foreign"))]
        print(f"| {kind} x{len(group)} | {n} | {min(nodes)}-{max(nodes)} | {' | '.join(cells)} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
