"""City-scale maps: 10 k, 100 k and 1 M nodes built, written, compressed, opened and queried.

    python benchmarks/bench_scale.py [--sizes 10000,100000,1000000] [--json] [--out DIR]

A synthetic city-scale pose stream: `vehicles` cars drive a Manhattan street grid (50 m
blocks, right-hand lanes, 10 m/s at 10 Hz, a random turn at each intersection), so streets
are revisited by the same and other cars. The grid is the outdoor preset (2 m cells, 30 deg).
Embeddings have the paper's dimensions (semantic 768, localization 512): one cluster centre
per 25 m of street (places look alike nearby), a low-rank within-place variation and a little
noise, L2-normalised, fp16 (i.i.d. Gaussian vectors would be incompressible and unlike real
image embeddings). Text queries are noisy copies of node embeddings.

Per size, each in its own process (so peak RSS is that size's): build time without encoders
(pose pass + edges), edge building alone, file size fp16 and compressed (opq64 per modality:
128 B/node of embeddings instead of 2,560 B), time to open the compressed map (memory-mapped)
and answer the first query, query p50/p99 of exact / IVF / fast-scan PQ + re-rank / PQ on the
semantic embeddings with recall@10 against exact, routes across the city (the first builds
the adjacency, the second is timed), the merge of two halves of
the fleet, and peak RSS. The ratios between sizes show what grows faster than linearly.
Targets at 1 M on the 2-core dev machine: open + first query < 1 s; approximate p50 < 5 ms at
recall@10 >= 0.95; route < 1 s; compressed file <= 300 MB.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from epg.data.memory import InMemorySequence
from epg.geometry.camera import Intrinsics
from epg.geometry.grid import GridConfig
from epg.graph.codec import CodecSpec
from epg.graph.compress import compress_graph
from epg.graph.edges import build_edges
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import save_map
from epg.mapping.builder import BuildConfig, SequenceInput, build_map
from epg.mapping.merge import arc_lengths, merge_maps
from epg.tasks.index import EmbeddingIndex, PQIndex
from epg.tasks.navigate import Route, shortest_route

DIMS = {"semantic": 768, "localization": 512}
BLOCK_M = 50.0
RATE_HZ = 10.0
SPEED_MS = 10.0
INTRINSICS = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)


def street_drive(frames: int, blocks: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One car: [frames, 4, 4] camera poses (z forward along the street, y down) and times."""
    step = SPEED_MS / RATE_HZ
    per_block = round(BLOCK_M / step)
    node = rng.integers(0, blocks + 1, size=2)
    heading = int(rng.integers(0, 4))
    dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    starts, heads = [], []
    for _ in range(-(-frames // per_block)):
        choice = rng.choice([0, 1, -1], p=[0.6, 0.2, 0.2])
        heading = (heading + choice) % 4
        nxt = node + dirs[heading]
        if np.any(nxt < 0) or np.any(nxt > blocks):
            heading = (heading + 2) % 4
            nxt = node + dirs[heading]
        starts.append(node * BLOCK_M)
        heads.append(heading)
        node = nxt
    starts_a, heads_a = np.array(starts, float), np.array(heads)
    k = np.arange(per_block) * step
    forward = dirs[heads_a].astype(float)
    right = np.stack([forward[:, 1], -forward[:, 0]], axis=1)
    xy = (starts_a[:, None, :] + forward[:, None, :] * k[None, :, None] + 3.0 * right[:, None, :])
    xy = xy.reshape(-1, 2)[:frames] + rng.normal(scale=0.2, size=(frames, 2))
    yaw = (np.arctan2(forward[:, 1], forward[:, 0])[:, None] + np.zeros(per_block)).ravel()[:frames]
    yaw = yaw + rng.normal(scale=np.radians(3), size=frames)
    z = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(frames)], axis=1)
    y = np.tile([0.0, 0.0, -1.0], (frames, 1))
    x = np.cross(y, z)
    poses = np.zeros((frames, 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = x, y, z
    poses[:, :2, 3], poses[:, 2, 3], poses[:, 3, 3] = xy, 1.5, 1.0
    return poses, np.arange(frames) / RATE_HZ


def city(nodes: int, vehicles: int, seed: int) -> list[SequenceInput]:
    """The fleet's drives, sized so the map has about `nodes` nodes."""
    rng = np.random.default_rng(seed)
    blocks = max(2, int(np.ceil(np.sqrt(nodes / 55.0))))
    frames = int(1.8 * nodes / vehicles)
    out = []
    for v in range(vehicles):
        poses, times = street_drive(frames, blocks, rng)
        seq = InMemorySequence(poses, times, lambda i: np.zeros((1, 1, 3), np.uint8), INTRINSICS,
                               up=(0, 0, 1), name=f"car{v}")
        out.append(SequenceInput(seq, name=f"car{v}"))
    return out


def place_embeddings(positions: np.ndarray, dim: int, seed: int, rank: int = 32) -> np.ndarray:
    """fp16 unit rows: a centre per 25 m cell of street, low-rank variation, a little noise."""
    rng = np.random.default_rng(seed)
    cells = np.floor(positions[:, :2] / 25.0).astype(np.int64)
    _, place = np.unique(cells, axis=0, return_inverse=True)
    centres = rng.normal(size=(int(place.max()) + 1, dim)).astype(np.float32)
    basis = (rng.normal(size=(rank, dim)) / np.sqrt(rank)).astype(np.float32)
    out = np.empty((len(positions), dim), np.float16)
    for a in range(0, len(positions), 65536):
        b = min(a + 65536, len(positions))
        x = (centres[place[a:b].ravel()] + 0.6 * rng.normal(size=(b - a, rank)).astype(np.float32) @ basis
             + 0.05 * rng.normal(size=(b - a, dim)).astype(np.float32))
        out[a:b] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def latencies(index: Any, queries: np.ndarray, k: int = 10) -> tuple[float, float, np.ndarray]:
    """p50 and p99 ms of single queries, and their top-k ids."""
    times, ids = [], []
    for q in queries:
        t0 = time.perf_counter()
        ids.append(index.search(q[None], k).ids)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99)), np.concatenate(ids)


def recall(truth: np.ndarray, got: np.ndarray) -> float:
    return float(np.mean([len(set(t) & set(g)) / len(t) for t, g in zip(truth, got)]))


OPEN_AND_QUERY = """
import sys, time
import numpy as np
from epg.graph.storage import load_map
from epg.tasks.query import MapSearch
query = np.load(sys.argv[2])
t0 = time.perf_counter()
MapSearch(load_map(sys.argv[1])).search("semantic", query[None], 10)
print(time.perf_counter() - t0)
"""


def open_in_fresh_process(path: Path, query: np.ndarray) -> float:
    """Seconds to open the map and answer one query, as a user's process does (imports not
    counted; the file flushed to disk first). Timed in this process right after writing, the
    figure is the kernel writing back gigabytes of dirty pages (2.3 s at 1 M against 0.27 s)."""
    os.sync()
    query_file = path.with_suffix(".query.npy")
    np.save(query_file, query)
    done = subprocess.run([sys.executable, "-c", OPEN_AND_QUERY, str(path), str(query_file)], check=True,
                          stdout=subprocess.PIPE, text=True)
    query_file.unlink()
    return float(done.stdout.strip().splitlines()[-1])


def far_routes(graph: EmbeddingPoseGraph) -> tuple[Route, float, float]:
    """Routes across the whole city, corner to corner (the search cannot stop early): the
    first one builds the adjacency a warm map keeps, the second (the other diagonal) is what
    a service answers. Returns the second route, its time and the first one's."""
    diagonal = np.argsort(graph.positions[:, 0] + graph.positions[:, 1])
    other = np.argsort(graph.positions[:, 0] - graph.positions[:, 1])
    t0 = time.perf_counter()
    shortest_route(graph, int(diagonal[0]), int(diagonal[-1]))
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    route = shortest_route(graph, int(other[0]), int(other[-1]))
    return route, time.perf_counter() - t0, first_s


def graph_only(nodes: int, vehicles: int, seed: int = 0) -> dict[str, Any]:
    """The graph operations alone (no embeddings): build, edges, route, merge, peak RSS."""
    inputs = city(nodes, vehicles, seed)
    config = BuildConfig(grid=GridConfig(2.0, 30.0, 30.0, (0.0, 0.0, 1.0)))
    t0 = time.perf_counter()
    graph, report = build_map(inputs, {}, config, progress=False)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    build_edges(graph.sequence, graph.timestamps, arc_lengths(graph), graph.keys, graph.positions,
                graph.directions, config.edge_angle_deg)
    edges_s = time.perf_counter() - t0
    route, route_s, route_first_s = far_routes(graph)
    half = len(graph.sequences) // 2
    a = graph.subset(np.flatnonzero(graph.sequence < half))
    b = graph.subset(np.flatnonzero(graph.sequence >= half))
    b.sequence = (b.sequence - half).astype(np.int16)
    a.sequences, b.sequences = graph.sequences[:half], graph.sequences[half:]
    t0 = time.perf_counter()
    merge_maps(a, b)
    merge_s = time.perf_counter() - t0
    return {"nodes": len(graph), "frames": int(sum(i.sequence.num_frames for i in inputs)),
            "build_s": build_s, "pose_pass_s": report.pose_pass_s, "edges_s": edges_s,
            "route_s": route_s, "route_first_s": route_first_s, "route_nodes": len(route.nodes),
            "merge_s": merge_s,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def one_size(nodes: int, vehicles: int, out: Path, queries: int, seed: int = 0) -> dict[str, Any]:
    """Every measurement of one map size (run in a fresh process)."""
    say = lambda m: print(f"[{nodes}] {m}", file=sys.stderr, flush=True)  # noqa: E731
    faiss.omp_set_num_threads(1)  # on 2 shared cores OpenMP barriers cost more than they gain
    inputs = city(nodes, vehicles, seed)
    config = BuildConfig(grid=GridConfig(2.0, 30.0, 30.0, (0.0, 0.0, 1.0)))
    t0 = time.perf_counter()
    graph, report = build_map(inputs, {}, config, progress=False)
    build_s = time.perf_counter() - t0
    n = len(graph)
    say(f"{n} nodes from {sum(i.sequence.num_frames for i in inputs)} frames, build {build_s:.2f} s")
    t0 = time.perf_counter()
    build_edges(graph.sequence, graph.timestamps, arc_lengths(graph), graph.keys, graph.positions,
                graph.directions, config.edge_angle_deg)
    edges_s = time.perf_counter() - t0
    graph.embeddings = {m: place_embeddings(graph.positions, d, seed + d) for m, d in DIMS.items()}
    graph.encoders = {m: {"name": f"synthetic-{m}", "modality": m, "dim": d, "config": {}}
                      for m, d in DIMS.items()}
    fp16_path = save_map(graph, out / f"city{nodes}.epg")
    t0 = time.perf_counter()
    small = compress_graph(graph, CodecSpec(True, 64))
    compress_s = time.perf_counter() - t0
    pq_path = save_map(small, out / f"city{nodes}-opq64.epg")
    say(f"files: fp16 {fp16_path.stat().st_size / 1e6:.1f} MB, opq64 {pq_path.stat().st_size / 1e6:.1f} MB "
        f"(compress {compress_s:.1f} s)")

    rng = np.random.default_rng(seed + 1)
    sem = graph.embeddings["semantic"]
    picks = rng.choice(n, queries, replace=False)
    q = sem[picks].astype(np.float32) + rng.normal(scale=0.3 / np.sqrt(768), size=(queries, 768))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)

    open_s = open_in_fresh_process(pq_path, q[0])

    exact = EmbeddingIndex(sem, "exact")
    e50, e99, truth = latencies(exact, q)
    del exact
    t0 = time.perf_counter()
    ivf = EmbeddingIndex(sem, "ivf")
    ivf_build_s = time.perf_counter() - t0
    i50, i99, got_ivf = latencies(ivf, q)
    del ivf
    t0 = time.perf_counter()
    fast = EmbeddingIndex(sem, "fastscan")
    fast_build_s = time.perf_counter() - t0
    f50, f99, got_fast = latencies(fast, q)
    del fast
    pq = PQIndex(small.codecs["semantic"], small.codes["semantic"])
    p50, p99, got_pq = latencies(pq, q)
    rerank = PQIndex(small.codecs["semantic"], small.codes["semantic"], sem)
    r50, _, got_rr = latencies(rerank, q)
    say(f"query ms p50/p99: exact {e50:.2f}/{e99:.2f}, ivf {i50:.2f}/{i99:.2f} (build {ivf_build_s:.1f} s), "
        f"fastscan {f50:.2f}/{f99:.2f} (build {fast_build_s:.1f} s), pq {p50:.2f}/{p99:.2f}, "
        f"pq+rerank {r50:.2f}")

    route, route_s, route_first_s = far_routes(graph)

    half = len(graph.sequences) // 2
    first = np.flatnonzero(graph.sequence < half)
    a = graph.subset(first)
    b = graph.subset(np.flatnonzero(graph.sequence >= half))
    b.sequence = (b.sequence - half).astype(np.int16)
    b.sequences = graph.sequences[half:]
    a.sequences = graph.sequences[:half]
    t0 = time.perf_counter()
    merged = merge_maps(a, b)
    merge_s = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"nodes": n, "file_mb": fp16_path.stat().st_size / 1e6, "file_mb_pq": pq_path.stat().st_size / 1e6,
            "open_s": open_s, "query_ms": {"exact": e50, "ivf": i50, "pq": p50, "fastscan": f50},
            "recall10": {"ivf": recall(truth, got_ivf), "pq": recall(truth, got_pq),
                         "fastscan": recall(truth, got_fast)},
            "route_s": route_s, "edges_s": edges_s, "merge_s": merge_s, "rss_mb": rss_mb,
            "_extra": {"build_s": build_s, "pose_pass_s": report.pose_pass_s, "compress_s": compress_s,
                       "p99_ms": {"exact": e99, "ivf": i99, "pq": p99, "fastscan": f99}, "pq_rerank_ms": r50,
                       "fastscan_build_s": fast_build_s,
                       "recall10_pq_rerank": recall(truth, got_rr), "ivf_build_s": ivf_build_s,
                       "route_nodes": len(route.nodes), "route_first_s": route_first_s,
                       "merged_nodes": len(merged),
                       "frames": int(sum(i.sequence.num_frames for i in inputs))}}


TARGETS_1M = {"open_s": 1.0, "approx_p50_ms": 5.0, "approx_recall": 0.95, "route_s": 1.0, "file_mb_pq": 300.0}


def table(rows: list[dict[str, Any]]) -> str:
    head = ("| nodes | build s | edges s | fp16 MB | opq64 MB | open+1st q s | exact ms | ivf ms (R@10) | "
            "fastscan ms (R@10) | pq ms (R@10) | pq+rerank ms (R@10) | route s (first) | merge s | "
            "peak RSS MB |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        x = r["_extra"]
        lines.append(
            f"| {r['nodes']} | {x['build_s']:.2f} | {r['edges_s']:.2f} | {r['file_mb']:.1f} | "
            f"{r['file_mb_pq']:.1f} | "
            f"{r['open_s']:.3f} | {r['query_ms']['exact']:.2f} | {r['query_ms']['ivf']:.2f} "
            f"({r['recall10']['ivf']:.3f}) | {r['query_ms']['fastscan']:.2f} "
            f"({r['recall10']['fastscan']:.3f}) | "
            f"{r['query_ms']['pq']:.2f} ({r['recall10']['pq']:.3f}) | "
            f"{x['pq_rerank_ms']:.2f} ({x['recall10_pq_rerank']:.3f}) | {r['route_s']:.3f} "
            f"({x['route_first_s']:.3f}) | "
            f"{r['merge_s']:.2f} | {r['rss_mb']:.0f} |")
    if len(rows) > 1:
        lines.append("")
        lines.append("Growth between sizes (time ratio / node ratio; 1.0 = linear):")
        for a, b in itertools.pairwise(rows):
            f = b["nodes"] / a["nodes"]
            parts = [f"build {b['_extra']['build_s'] / max(a['_extra']['build_s'], 1e-9) / f:.2f}"]
            for key in ("edges_s", "merge_s", "route_s", "open_s"):
                parts.append(f"{key[:-2]} {b[key] / max(a[key], 1e-9) / f:.2f}")
            lines.append(f"- {a['nodes']} -> {b['nodes']}: " + ", ".join(parts))
    big = [r for r in rows if r["nodes"] >= 900_000]
    for r in big:
        approx = min(r["query_ms"][m] if r["recall10"][m] >= 0.95 else np.inf
                     for m in ("ivf", "fastscan", "pq"))
        marks = {"open + first query < 1 s": r["open_s"] < 1.0,
                 "approximate p50 < 5 ms at recall@10 >= 0.95": approx < 5.0,
                 "route < 1 s": r["route_s"] < 1.0, "compressed file <= 300 MB": r["file_mb_pq"] <= 300}
        lines.append("")
        lines += [f"- {k}: {'met' if v else 'NOT met'}" for k, v in marks.items()]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000,100000,1000000")
    parser.add_argument("--vehicles", type=int, default=8)
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--json", action="store_true", help="print the JSON document instead of the table")
    parser.add_argument("--out", type=Path, default=None, help="where the maps are written (a temp dir)")
    parser.add_argument("--graph-only", action="store_true",
                        help="only the graph operations (build, edges, route, merge), no embeddings")
    parser.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.graph_only:
        for size in (int(s) for s in args.sizes.split(",")):
            done = subprocess.run([sys.executable, "-c", "import json, sys; sys.path.insert(0, sys.argv[1]); "
                                   "import bench_scale as b; print(json.dumps(b.graph_only(int(sys.argv[2]), "
                                   "int(sys.argv[3]))))", str(Path(__file__).parent), str(size),
                                   str(args.vehicles)], check=True, stdout=subprocess.PIPE, text=True)
            print(done.stdout.strip().splitlines()[-1], flush=True)
        return
    if args.one is not None:
        print(json.dumps(one_size(args.one, args.vehicles, args.out, args.queries)))
        return
    rows = []
    with tempfile.TemporaryDirectory(dir=args.out) as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            done = subprocess.run([sys.executable, __file__, "--one", str(size), "--out", tmp,
                                   "--vehicles", str(args.vehicles), "--queries", str(args.queries)],
                                  check=True, stdout=subprocess.PIPE, text=True)
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
            for f in Path(tmp).glob("*.epg"):
                f.unlink()
    print(table(rows), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps({"sizes": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]},
                         indent=2))


if __name__ == "__main__":
    main()
