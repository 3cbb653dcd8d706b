"""What the map format's checks cost: checksums and finite checks at a million nodes.

    python benchmarks/bench_storage.py [--nodes 1000000] [--semantic 768] [--localization 512]

A synthetic map (random-walk poses, random fp16 embeddings of the paper's sizes) is saved
and then:
- loaded as `load_map` does (header schema, CRC-32 of the node table, edges and encoder
  state, finite poses) beside the baseline in the same run: the same load with the checksum
  comparison switched off;
- checked on first use of the embeddings (NaN/inf test by the float16 exponent bits), and
  the first read as a query pays it: the embeddings' CRC-32 and that test (`embedding()`);
- loaded with `verify=True` (every tensor now, as compress, index and merge load);
- verified whole (`verify_map`, every tensor's CRC-32, as `epg verify` does);
- CRC-32 and SHA-256 throughput on the same bytes, for the choice of checksum.

    python benchmarks/bench_storage.py --city NODES [--code-model] [--serve] [--keep --out DIR]
    python benchmarks/bench_storage.py --city-map DIR/cityNODES.epg [--serve [--map-memory MODE]]
    python benchmarks/bench_storage.py --city NODES --compress [--keep --out DIR]

`--city` (issue 33, docs/design.md section 14): a codes-only street-grid map built in streams,
then opened, queried and routed on in a fresh process; `--serve` then starts `epg serve` on it
(bench_serve's server) and times its HTTP answers: an image query (the map's localization
encoder is the weight-free colour histogram, so the server encodes the upload and searches
every code), corner-to-corner and short routes, the map's info and list, and its nodes (the
server's even sample of a large map, and every node of a NODES_BOX_M box); with the server's
warm-up and resident memory. `--city-map` measures a map kept by `--keep` again without
building it. `--compress`: the city map with fp16 embeddings instead of codes, written chunk
by chunk, then `compress_graph` of it timed in a fresh process (`--city-map PATH --compress`
on an fp16 map kept by `--keep`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

import bench_serve
import cv2
import faiss
import httpx
import numpy as np
from numpy.typing import NDArray

from epg.encoders.histogram import ColorHistogramEncoder
from epg.geometry.grid import Grid, GridConfig
from epg.geometry.trajectory import random_walk
from epg.graph import storage
from epg.graph.codec import MAX_TRAIN_POINTS, CodecSpec, PQCodec, train_codec
from epg.graph.epg import (
    EDGE_SPATIAL,
    EDGE_TRAVERSAL,
    VERDICT_KEY,
    EmbeddingPoseGraph,
    FramePaths,
    first_non_finite_row,
)
from epg.tasks.index import store_indexes
from epg.tasks.verdict import calibrate_and_store

BLOCK_M = 50.0
RATE_HZ = 10.0


def synthetic_map(n: int, dims: dict[str, int]) -> EmbeddingPoseGraph:
    rng = np.random.default_rng(0)
    poses, times = random_walk(n, seed=0, bound=50.0)
    grid = Grid(GridConfig())
    keys = grid.pose_keys(poses).astype(np.int32)
    emb = {}
    for modality, d in dims.items():
        x = np.empty((n, d), np.float16)
        for a in range(0, n, 65536):
            block = rng.standard_normal((min(65536, n - a), d)).astype(np.float32)
            x[a:a + len(block)] = block / np.linalg.norm(block, axis=1, keepdims=True)
        emb[modality] = x
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1).astype(np.int32)
    return EmbeddingPoseGraph(
        grid=GridConfig(), poses=poses, keys=keys, timestamps=times,
        frame_index=np.arange(n, dtype=np.int32), sequence=np.zeros(n, np.int16),
        scores=np.zeros(n, np.float32), frame_paths=[f"color/frame-{i:07d}.jpg" for i in range(n)],
        embeddings=emb, encoders={m: {"name": f"enc-{m}", "modality": m, "dim": d, "config": {}}
                                  for m, d in dims.items()},
        edges=edges, edge_kind=np.zeros(n - 1, np.uint8), edge_length=np.ones(n - 1, np.float32),
        sequences=[{"name": "walk", "format": "memory", "root": "/data/walk", "offset": [0, 0, 0]}])


def timed(fn, repeat: int = 3) -> float:  # type: ignore[no-untyped-def]
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return float(best)


# --- City scale (issue 33): a 10 M-node map generated, compressed and served in streams. ---

CITY_DIMS = {"semantic": 768, "localization": 512}
LANE_NODES = 25
"""Nodes along one lane of a 50 m block: one per 2 m cell."""
CHUNK_LANES = 2048
"""Lanes generated at once (51,200 nodes: ~260 MB of float32 embeddings in flight)."""
QUERY_CHUNKS = 10
VEHICLES = 64


def city_blocks(nodes: int) -> int:
    """Blocks per side of a street grid with about `nodes` nodes (100 B (B + 1))."""
    return max(2, int(np.ceil((-1.0 + np.sqrt(1.0 + 0.04 * nodes)) / 2.0)))


def city_lanes(blocks: int) -> dict[str, NDArray[Any]]:
    """Every lane of a Manhattan grid of `blocks` x `blocks` 50 m blocks, both directions of
    each street segment: start intersection (x, y index), heading (0 +x, 1 +y, 2 -x, 3 -y),
    and the intersections it starts and ends at."""
    steps = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    i, j = np.meshgrid(np.arange(blocks), np.arange(blocks + 1), indexing="ij")
    horizontal = np.stack([i.ravel(), j.ravel()], 1)
    vertical = horizontal[:, ::-1]
    a = np.concatenate([horizontal, vertical])
    b = a + np.concatenate([np.tile(steps[0], (len(horizontal), 1)), np.tile(steps[1], (len(vertical), 1))])
    heading = np.concatenate([np.zeros(len(horizontal), int), np.ones(len(vertical), int)])
    start = np.stack([a, b], 1).reshape(-1, 2)
    end = np.stack([b, a], 1).reshape(-1, 2)
    head = np.stack([heading, heading + 2], 1).ravel()
    side = blocks + 1
    return {"start": start, "heading": head, "from": start[:, 0] * side + start[:, 1],
            "to": end[:, 0] * side + end[:, 1]}


def node_xy(lanes: dict[str, NDArray[Any]], nodes: NDArray[np.int64]) -> tuple[NDArray[np.float64],
                                                                         NDArray[np.float64]]:
    """Positions [n, 2] and unit headings [n, 2] of nodes (lane-major, LANE_NODES a lane): the
    middle of each 2 m cell, 3 m right of the street's centre line."""
    dirs = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    lane, step = np.divmod(nodes, LANE_NODES)
    forward = dirs[lanes["heading"][lane]]
    right = np.stack([forward[:, 1], -forward[:, 0]], 1)
    xy = lanes["start"][lane] * BLOCK_M + forward * (2.0 * step + 1.0)[:, None] + 3.0 * right
    return xy, forward


def lane_poses(lanes: dict[str, NDArray[Any]], nodes: NDArray[np.int64]) -> NDArray[np.float64]:
    """[n, 4, 4] camera poses of nodes (z along the lane, y down, 1.5 m up)."""
    xy, forward = node_xy(lanes, nodes)
    z = np.concatenate([forward, np.zeros((len(forward), 1))], 1)
    y = np.tile([0.0, 0.0, -1.0], (len(z), 1))
    poses = np.zeros((len(z), 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = np.cross(y, z), y, z
    poses[:, :2, 3], poses[:, 2, 3], poses[:, 3, 3] = xy, 1.5, 1.0
    return poses


def city_edges(lanes: dict[str, NDArray[Any]], blocks: int) -> tuple[NDArray[np.int32], NDArray[np.uint8],
                                                                     NDArray[np.float32]]:
    """Edges along each lane (2 m, traversal) and from each lane's last node to the first node
    of every lane leaving its end intersection but the U-turn (spatial, straight distance)."""
    count = len(lanes["heading"])
    outgoing = np.full(((blocks + 1) ** 2, 4), -1, np.int64)
    outgoing[lanes["from"], lanes["heading"]] = np.arange(count)
    turns = outgoing[lanes["to"]]
    turns[np.arange(count), (lanes["heading"] + 2) % 4] = -1
    ends = np.broadcast_to(np.arange(count)[:, None] * LANE_NODES + LANE_NODES - 1, turns.shape)
    src, dst = ends[turns >= 0], turns[turns >= 0] * LANE_NODES
    along = np.arange(count * LANE_NODES).reshape(count, LANE_NODES)
    pairs = np.concatenate([np.stack([along[:, :-1].ravel(), along[:, 1:].ravel()], 1),
                            np.sort(np.stack([src, dst], 1), axis=1)]).astype(np.int32)
    kind = np.concatenate([np.full(count * (LANE_NODES - 1), EDGE_TRAVERSAL, np.uint8),
                           np.full(len(src), EDGE_SPATIAL, np.uint8)])
    turn = np.linalg.norm(node_xy(lanes, src)[0] - node_xy(lanes, dst)[0], axis=1)
    length = np.concatenate([np.full(count * (LANE_NODES - 1), 2.0), turn]).astype(np.float32)
    return pairs, kind, length


def chunk_embeddings(lanes: dict[str, NDArray[Any]], chunk: int, dim: int, basis: NDArray[np.float32],
                     seed: int) -> NDArray[np.float16]:
    """fp16 unit rows of chunk `chunk`'s nodes (a function of the chunk alone, so any chunk can
    be made again): a centre per half street segment (both lanes of a 25 m stretch look alike),
    low-rank variation shared by all places (`basis`), a little noise; as bench_scale's."""
    first, last = chunk * CHUNK_LANES, min((chunk + 1) * CHUNK_LANES, len(lanes["heading"]))
    rng = np.random.default_rng([seed, dim, chunk])
    segment0 = first // 2
    segments = (last + 1) // 2 - segment0
    centres = rng.normal(size=(2 * segments, dim)).astype(np.float32)
    nodes = np.arange(first * LANE_NODES, last * LANE_NODES)
    lane, step = np.divmod(nodes, LANE_NODES)
    along = np.where(lane % 2 == 0, step, LANE_NODES - 1 - step)
    place = 2 * (lane // 2 - segment0) + (along >= LANE_NODES // 2)
    x = (centres[place] + 0.6 * rng.normal(size=(len(nodes), len(basis))).astype(np.float32) @ basis
         + 0.05 * rng.normal(size=(len(nodes), dim)).astype(np.float32))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float16)


def chunk_codes(lanes: dict[str, NDArray[Any]], chunk: int, codec: PQCodec, seed: int) -> NDArray[np.uint8]:
    """`--code-model`: chunk `chunk`'s codes drawn in code space (encoding 10 M embeddings takes
    hours of this machine's CPU): a random code per half street segment, each node keeping
    three quarters of its place's sub-codes and drawing the rest."""
    first, last = chunk * CHUNK_LANES, min((chunk + 1) * CHUNK_LANES, len(lanes["heading"]))
    rng = np.random.default_rng([seed, codec.dim, chunk, 1])
    segment0 = first // 2
    centres = rng.integers(0, 1 << codec.nbits, size=(2 * ((last + 1) // 2 - segment0), codec.code_size))
    lane, step = np.divmod(np.arange(first * LANE_NODES, last * LANE_NODES), LANE_NODES)
    along = np.where(lane % 2 == 0, step, LANE_NODES - 1 - step)
    codes = centres[2 * (lane // 2 - segment0) + (along >= LANE_NODES // 2)]
    fresh = rng.random(codes.shape) < 0.25
    codes[fresh] = rng.integers(0, 1 << codec.nbits, size=int(fresh.sum()))
    return codes.astype(np.uint8)


def chunk_rows(lanes: dict[str, NDArray[Any]], chunk: int, modality: str, codecs: dict[str, PQCodec],
               basis: dict[str, NDArray[np.float32]], seed: int, code_model: bool
               ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """A chunk's codes and the rows exact search ranks: its fp16 embeddings, or with
    `code_model` the codes' reconstructions (a plain PQ codec: its rotation is the identity)."""
    if code_model:
        codes = chunk_codes(lanes, chunk, codecs[modality], seed)
        return codes, codecs[modality].decode_rotated(codes)
    emb = chunk_embeddings(lanes, chunk, CITY_DIMS[modality], basis[modality], seed)
    return codecs[modality].encode(emb), emb.astype(np.float32)


def city_samples(lanes: dict[str, NDArray[Any]], basis: dict[str, NDArray[np.float32]], seed: int,
                 queries: int) -> dict[str, NDArray[np.float16]]:
    """Per modality, the codec's training rows (MAX_TRAIN_POINTS) drawn from QUERY_CHUNKS chunks
    spread over the city."""
    out, per_chunk = {}, MAX_TRAIN_POINTS // QUERY_CHUNKS
    for modality, dim in CITY_DIMS.items():
        out[modality] = np.concatenate([
            chunk_embeddings(lanes, chunk, dim, basis[modality], seed)[::10][:per_chunk]
            for chunk in query_chunks(lanes)])
    return out


def query_chunks(lanes: dict[str, NDArray[Any]]) -> list[int]:
    chunks = -(-len(lanes["heading"]) // CHUNK_LANES)
    return [int(c) for c in np.unique(np.linspace(0, chunks - 1, QUERY_CHUNKS).round().astype(int))]


def city_queries(lanes: dict[str, NDArray[Any]], codecs: dict[str, PQCodec],
                 basis: dict[str, NDArray[np.float32]], seed: int, count: int,
                 code_model: bool) -> dict[str, NDArray[np.float32]]:
    """Per modality, `count` queries: noisy copies of the rows of nodes in QUERY_CHUNKS chunks."""
    rng = np.random.default_rng(seed + 1)
    out = {}
    for modality in CITY_DIMS:
        picked = query_chunks(lanes)
        each = -(-count // len(picked))
        qs = []
        for chunk in picked:  # one chunk's rows at a time (ten at once peaked at 2.6 GB)
            rows = chunk_rows(lanes, chunk, modality, codecs, basis, seed, code_model)[1]
            qs.append(rows[rng.choice(len(rows), each, replace=False)])
        q = np.concatenate(qs)[:count]
        q += rng.normal(scale=0.3 / np.sqrt(q.shape[1]), size=q.shape).astype(np.float32)
        out[modality] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out


def top_k_merge(best: tuple[NDArray[np.float32], NDArray[np.int64]], scores: NDArray[np.float32],
                offset: int, k: int = 10) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """The running exact top-k ([q, k] scores and ids) joined with a chunk's [q, n] scores."""
    ids = np.broadcast_to(np.arange(offset, offset + scores.shape[1]), scores.shape)
    s, i = np.concatenate([best[0], scores], 1), np.concatenate([best[1], ids], 1)
    top = np.argsort(-s, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(s, top, 1), np.take_along_axis(i, top, 1)


def stream_codes(lanes: dict[str, NDArray[Any]], codecs: dict[str, PQCodec],
                 basis: dict[str, NDArray[np.float32]], queries: dict[str, NDArray[np.float32]],
                 seed: int, code_model: bool, say: Any
                 ) -> tuple[dict[str, NDArray[np.uint8]], dict[str, NDArray[np.int64]]]:
    """Every chunk's embeddings made once, encoded into the codes and scanned for the queries'
    exact top-10 (the truth recall is measured against), then dropped: no [N, d] array."""
    n = len(lanes["heading"]) * LANE_NODES
    codes = {m: np.empty((n, c.code_size), np.uint8) for m, c in codecs.items()}
    best = {m: (np.full((len(q), 10), -np.inf, np.float32), np.full((len(q), 10), -1, np.int64))
            for m, q in queries.items()}
    chunks = -(-len(lanes["heading"]) // CHUNK_LANES)
    for chunk in range(chunks):
        a = chunk * CHUNK_LANES * LANE_NODES
        for modality in CITY_DIMS:
            part, rows = chunk_rows(lanes, chunk, modality, codecs, basis, seed, code_model)
            codes[modality][a:a + len(part)] = part
            best[modality] = top_k_merge(best[modality], queries[modality] @ rows.T, a)
        if chunk % 20 == 0:
            say(f"chunk {chunk + 1}/{chunks}, RSS {rss_mb():.0f} MB")
    return codes, {m: b[1] for m, b in best.items()}


def rss_mb() -> float:
    """Resident memory now (MB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def rss_parts_mb() -> dict[str, float]:
    """Resident memory now by kind (MB): `anon` the process's own (heap, arrays), `file` pages
    of mapped files (the map's tensors read), which the kernel may reclaim and read back."""
    with open("/proc/self/status") as f:
        fields = dict(line.split(":", 1) for line in f if line.startswith(("RssAnon", "RssFile")))
    return {"anon": int(fields["RssAnon"].split()[0]) * 1024 / 1e6,
            "file": int(fields["RssFile"].split()[0]) * 1024 / 1e6}


def peak_rss_mb() -> float:
    """Peak resident memory of this process image (VmHWM: ru_maxrss survives exec on Linux, so a
    child would report its parent's peak)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 / 1e6 for line in f if line.startswith("VmHWM"))


def reset_peak_rss() -> None:
    """Start `peak_rss_mb` afresh from the resident memory now (Linux `clear_refs` 5), so a
    step's peak is measured apart from the steps before it."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def city_graph(lanes: dict[str, NDArray[Any]], blocks: int, codes: dict[str, NDArray[np.uint8]],
               codecs: dict[str, PQCodec]) -> EmbeddingPoseGraph:
    """The codes-only map of the street grid: poses, keys and centering scores made in chunks,
    cars (`VEHICLES` sequences) driving the lanes in turn, 10 Hz frames, 6-digit frame paths."""
    config = GridConfig(2.0, 30.0, 30.0, (0.0, 0.0, 1.0))
    grid = Grid(config)
    n = len(lanes["heading"]) * LANE_NODES
    poses, keys, scores = np.empty((n, 4, 4)), np.empty((n, 5), np.int32), np.empty(n, np.float32)
    for a in range(0, n, 1 << 20):
        part = lane_poses(lanes, np.arange(a, min(n, a + (1 << 20))))
        k = grid.pose_keys(part)
        poses[a:a + len(part)], keys[a:a + len(part)] = part, k
        scores[a:a + len(part)] = grid.centering_scores(part[:, :3, 3], part[:, :3, 2], k)
    lane, step = np.divmod(np.arange(n), LANE_NODES)
    frame = ((lane // VEHICLES) * LANE_NODES + step).astype(np.int32)
    digits = (frame[:, None] // 10 ** np.arange(5, -1, -1)) % 10 + ord("0")
    paths = FramePaths(digits.astype(np.uint8).tobytes(), np.arange(1, n + 1, dtype=np.int64) * 6)
    edges, kind, length = city_edges(lanes, blocks)
    return EmbeddingPoseGraph(
        grid=config, poses=poses, keys=keys, timestamps=frame / RATE_HZ, frame_index=frame,
        sequence=(lane % VEHICLES).astype(np.int16), scores=scores, frame_paths=paths,
        encoders=city_encoders(), edges=edges, edge_kind=kind, edge_length=length,
        sequences=[{"name": f"car{v}", "format": "memory", "root": f"/data/city/car{v}",
                    "offset": [0.0, 0.0, 0.0]} for v in range(VEHICLES)],
        codes=codes, codecs=codecs)


def city_encoders() -> dict[str, dict[str, Any]]:
    """The city map's encoder records. Localization names the weight-free `color-histogram`
    (512-d, CITY_DIMS's), so a server on the map encodes an uploaded image and an image query
    runs through HTTP end to end (decode, encode, search of every code, answer); no offline
    encoder reads text into 768-d, so semantic stays a name no server can run."""
    histogram = ColorHistogramEncoder()
    if histogram.dim != CITY_DIMS["localization"]:
        raise ValueError(f"color-histogram gives {histogram.dim}-d, the city's localization is "
                         f"{CITY_DIMS['localization']}-d")
    return {"semantic": {"name": "synthetic-semantic", "modality": "semantic", "dim": CITY_DIMS["semantic"],
                         "config": {}},
            "localization": histogram.describe()}


CITY_SERVE = """
import json, sys, time
import numpy as np
sys.path.insert(0, sys.argv[3])
from bench_storage import far_corners, near_node, peak_rss_mb, rss_mb, rss_parts_mb
from epg.graph.routes import route_graph_state
from epg.graph.storage import load_map
from epg.tasks.navigate import shortest_route
from epg.tasks.query import MapSearch
queries = np.load(sys.argv[2])
out = {}
t0 = time.perf_counter()
search = MapSearch(load_map(sys.argv[1]))
search.search("semantic", queries["semantic"][:1], 10)
out["open_s"] = time.perf_counter() - t0
out["rss_open_mb"], out["rss_open_parts_mb"] = rss_mb(), rss_parts_mb()
for modality in ("semantic", "localization"):
    q, times, ids = queries[modality], [], []
    search.search(modality, q[:1], 10)
    for row in q:
        t0 = time.perf_counter()
        ids.append([h.node for h in search.search(modality, row[None], 10)[0]])
        times.append(time.perf_counter() - t0)
    truth = queries["truth_" + modality]
    recall = np.mean([len(set(t) & set(g)) / 10 for t, g in zip(truth.tolist(), ids)])
    out[modality] = {"p50_ms": float(np.percentile(times, 50) * 1e3),
                     "p99_ms": float(np.percentile(times, 99) * 1e3), "recall10": float(recall)}
graph = search.graph
a, b, c, d = far_corners(graph.positions)
t0 = time.perf_counter(); shortest_route(graph, a, b); out["route_first_s"] = time.perf_counter() - t0
t0 = time.perf_counter(); route = shortest_route(graph, c, d); out["route_s"] = time.perf_counter() - t0
out["route_nodes"] = len(route.nodes)
near = near_node(graph.positions, a)
t0 = time.perf_counter(); near_route = shortest_route(graph, a, near)
out["route_near_s"], out["route_near_m"] = time.perf_counter() - t0, near_route.length_m
out["route_graph"] = route_graph_state(graph)
out["rss_mb"], out["peak_rss_mb"], out["rss_parts_mb"] = rss_mb(), peak_rss_mb(), rss_parts_mb()
print(json.dumps(out))
"""


def far_corners(positions: NDArray[np.float64]) -> tuple[int, int, int, int]:
    """The ends of both diagonals of the map (routes across it: the search cannot stop early)."""
    diagonal, other = positions[:, 0] + positions[:, 1], positions[:, 0] - positions[:, 1]
    return (int(np.argmin(diagonal)), int(np.argmax(diagonal)), int(np.argmin(other)), int(np.argmax(other)))


def near_node(positions: NDArray[np.float64], start: int, metres: float = 10.0) -> int:
    """The node whose straight distance from `start` is closest to `metres` (a short route, a
    few cells away: the radius-bounded search must stay local)."""
    return int(np.argmin(np.abs(np.linalg.norm(positions - positions[start], axis=1) - metres)))


def tensor_bytes(path: Path, nodes: int) -> dict[str, float]:
    """Bytes per node of each stored tensor (index extras included), and of the header."""
    header, _, data_start = storage.read_header(path)
    out = {name: (info["data_offsets"][1] - info["data_offsets"][0]) / nodes for name, info in header.items()}
    return out | {"header": data_start / nodes}


def city_basis(seed: int) -> dict[str, NDArray[np.float32]]:
    """Per modality, the low-rank variation all the city's places share (`chunk_embeddings`)."""
    rng = np.random.default_rng(seed)
    return {m: (rng.normal(size=(32, d)) / np.sqrt(32)).astype(np.float32) for m, d in CITY_DIMS.items()}


def city_build(nodes: int, path: Path, queries: int, seed: int, code_model: bool, say: Any) -> dict[str, Any]:
    """Generate, encode and index the city map in streams; write it to `path`. Returns the
    build's figures and the queries with their exact top-10."""
    blocks = city_blocks(nodes)
    lanes = city_lanes(blocks)
    basis = city_basis(seed)
    times = {}
    t0 = time.perf_counter()
    train = city_samples(lanes, basis, seed, queries)
    codecs = {m: train_codec(train[m], CodecSpec(not code_model, 64), seed) for m in CITY_DIMS}
    q = city_queries(lanes, codecs, basis, seed, queries, code_model)
    times["train_s"] = time.perf_counter() - t0
    say(f"codecs trained; peak RSS {peak_rss_mb():.0f} MB")
    t0 = time.perf_counter()
    codes, truth = stream_codes(lanes, codecs, basis, q, seed, code_model, say)
    times["encode_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    graph = city_graph(lanes, blocks, codes, codecs)
    times["graph_s"] = time.perf_counter() - t0
    say(f"{len(graph)} nodes, {len(graph.edges)} edges; RSS {rss_mb():.0f} MB, peak {peak_rss_mb():.0f} MB")
    t0 = time.perf_counter()
    calibrate_and_store(graph)  # as `epg build` does: the whole map, scanned in chunks
    times["verdict_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    stored = store_indexes(graph)
    times["index_s"] = time.perf_counter() - t0
    say(f"search indexes and route graph stored; RSS {rss_mb():.0f} MB, peak {peak_rss_mb():.0f} MB")
    t0 = time.perf_counter()
    storage.save_map(graph, path)
    times["save_s"] = time.perf_counter() - t0
    say(f"saved {path.stat().st_size / 1e6:.1f} MB; " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    return {"nodes": len(graph), "edges": len(graph.edges), "blocks": blocks, "build": times,
            "index_mb": {s.modality: s.nbytes / 1e6 for s in stored}, "build_peak_rss_mb": peak_rss_mb(),
            "queries": q, "truth": truth}


# --- The city map served: `epg serve` answering over HTTP (bench_serve's server and client). ---

NODES_BOX_M = 200.0
"""Side of the box of the city whose nodes GET /api/maps/NAME/nodes is asked for (a zoomed-in
map view: four blocks a side, every node and edge in it), at the first corner."""


def city_images(count: int, seed: int = 0) -> list[bytes]:
    """`count` different 640 x 480 JPEGs of random colour blocks: query images for the map's
    colour-histogram encoder (different, so no cache answers a repeat)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        blocks = rng.integers(0, 256, size=(6, 8, 3), dtype=np.uint8)
        image = cv2.resize(blocks, (640, 480), interpolation=cv2.INTER_NEAREST)
        out.append(cv2.imencode(".jpg", image)[1].tobytes())
    return out


def stored_positions(path: Path) -> NDArray[np.float64]:
    """The nodes' positions [N, 3] memory-mapped from the map file: the benchmark picks its
    routes without loading a second copy of the map beside the server's."""
    header, _, start = storage.read_header(path)
    info = header["node/position"]
    return np.memmap(path, np.float64, "r", start + info["data_offsets"][0], tuple(info["shape"]))


def route_bodies(positions: NDArray[np.float64]) -> dict[str, list[dict[str, Any]]]:
    """POST /api/navigate bodies: corner to corner along both diagonals, and the short route
    (`near_node`), each from a corner's position to a node id."""
    a, b, c, d = far_corners(positions)

    def body(start: int, goal: int) -> dict[str, Any]:
        x, y, z = (float(v) for v in positions[start])
        return {"goal": goal, "from": {"x": x, "y": y, "z": z}}

    return {"corner": [body(a, b), body(c, d)], "near": [body(a, near_node(positions, a))]}


def city_requests(name: str, nodes: int, routes: dict[str, list[dict[str, Any]]], count: int
                  ) -> dict[str, tuple[Any, int]]:
    """What the benchmark asks the served map, by name: (make(client, i) -> response, count)."""
    images = city_images(24)

    def image(client: httpx.Client, i: int) -> httpx.Response:
        return client.post("/api/query", data={"map": name, "k": "10"},
                           files={"image": (f"q{i}.jpg", images[i % len(images)], "image/jpeg")})

    def route(kind: str) -> Any:
        bodies = routes[kind]
        return lambda client, i: client.post("/api/navigate", json={"map": name} | bodies[i % len(bodies)])

    asked: dict[str, tuple[Any, int]] = {  # the server's first answer (~0.5 s, any kind) is the list's
        "maps": (lambda client, i: client.get("/api/maps"), count),
        "map_info": (lambda client, i: client.get(f"/api/maps/{name}"), count),
        "image_query": (image, count), "navigate_corner": (route("corner"), max(2, count // 5)),
        "navigate_near": (route("near"), count)}
    x, y = routes["corner"][0]["from"]["x"], routes["corner"][0]["from"]["y"]
    box = {"x0": x, "y0": y, "x1": x + NODES_BOX_M, "y1": y + NODES_BOX_M}
    nodes_url = f"/api/maps/{name}/nodes"
    asked["nodes"] = (lambda client, i: client.get(nodes_url), max(2, count // 20))
    asked["nodes_box"] = (lambda client, i: client.get(nodes_url, params=box), max(2, count // 5))
    return asked


def served_figures(url: str, asked: dict[str, tuple[Any, int]]) -> dict[str, Any]:
    """Per request kind: the first request's time (checked: a refusal is reported, not timed
    further) and the warm p50/p99 of `count` more from one client."""
    out: dict[str, Any] = {}
    with httpx.Client(base_url=url, timeout=600) as client:
        for kind, (make, count) in asked.items():
            t0 = time.perf_counter()
            first = make(client, count)
            out[kind] = {"first_ms": (time.perf_counter() - t0) * 1e3, "bytes": len(first.content)}
            if first.status_code != 200:
                out[kind]["refused"] = f"{first.status_code}: {first.text[:300]}"
                continue
            seconds, errors, _ = bench_serve.timed_requests(url, make, count, 1)
            ms = np.asarray(seconds) * 1e3
            out[kind] |= {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                          "requests": count, "errors": errors}
    return out


def city_http(path: Path, count: int, say: Any, flags: tuple[str, ...] = ()) -> dict[str, Any]:
    """`epg serve` on the city map (bench_serve's server, one thread): seconds until it
    listens (map held as `--map-memory auto` decides: a city map is privately copied and
    mapped; and warmed), then `served_figures` of `city_requests`, and the
    server's resident memory when ready and after the requests (VmRSS, peak VmHWM); `flags`:
    more `epg serve` flags (`--map-memory read` for the figures of a map read whole)."""
    positions = stored_positions(path)
    nodes, routes = len(positions), route_bodies(positions)
    del positions
    t0 = time.perf_counter()
    process, url = bench_serve.start_server(path, 1, flags=flags)
    out: dict[str, Any] = {"ready_s": time.perf_counter() - t0,
                           "rss_ready_mb": bench_serve.rss_mb(process.pid)}
    say(f"server ready in {out['ready_s']:.1f} s, RSS {out['rss_ready_mb']:.0f} MB")
    try:
        out |= served_figures(url, city_requests(path.stem, nodes, routes, count))
        out["rss_mb"] = bench_serve.rss_mb(process.pid)
        out["peak_rss_mb"] = bench_serve.rss_mb(process.pid, "VmHWM")
    finally:
        bench_serve.stop_server(process)
    return out


def city_main(nodes: int, folder: Path, queries: int, code_model: bool = False, seed: int = 0,
              serve: bool = False, requests: int = 100) -> dict[str, Any]:
    """The city figures: build in one process, open and serve in a fresh one (`city_figures`)."""
    say = city_say(f"city {nodes}")
    faiss.omp_set_num_threads(1)
    path = folder / f"city{nodes}.epg"
    built = city_build(nodes, path, queries, seed, code_model, say)
    query_file = queries_file(path)
    np.savez(query_file, **built.pop("queries"), **{f"truth_{m}": t for m, t in built.pop("truth").items()})
    os.sync()
    return built | city_figures(path, query_file, serve, requests, say)


CITY_MERGE = """
import json, sys, time
sys.path.insert(0, sys.argv[3])
from bench_storage import peak_rss_mb, rss_mb
from epg.graph.storage import load_map, save_map
from epg.mapping.merge import merge_maps
t0 = time.perf_counter()
a, b = load_map(sys.argv[1] + "/a.epg"), load_map(sys.argv[1] + "/b.epg")
t1 = time.perf_counter(); merged = merge_maps(a, b); t2 = time.perf_counter()
after = rss_mb()
save_map(merged, sys.argv[2])
print(json.dumps({"nodes": len(merged), "codes_only": not merged.embeddings, "open_s": t1 - t0,
                  "merge_s": t2 - t1, "save_s": time.perf_counter() - t2, "rss_after_merge_mb": after,
                  "peak_rss_mb": peak_rss_mb()}))
"""


def city_merge(path: Path, say: Any) -> dict[str, Any]:
    """Merge at city scale (issue 33): the map split by node order into two halves that share
    its codec, then `merge_maps` of the halves and the save, timed in a fresh process (its
    peak RSS is the merge's, not the split's)."""
    graph = storage.load_map(path)
    half = len(graph) // 2
    with tempfile.TemporaryDirectory(dir=path.parent) as folder:
        t0 = time.perf_counter()
        for name, rows in (("a", np.arange(half)), ("b", np.arange(half, len(graph)))):
            storage.save_map(graph.subset(rows), Path(folder) / f"{name}.epg")
        split_s = time.perf_counter() - t0
        del graph
        say(f"split into two halves in {split_s:.1f} s; merging")
        done = subprocess.run([sys.executable, "-c", CITY_MERGE, folder, str(Path(folder) / "merged.epg"),
                               str(Path(__file__).parent)], check=True, stdout=subprocess.PIPE, text=True)
    return {"split_s": split_s} | json.loads(done.stdout.strip().splitlines()[-1])


def city_fp16_map(nodes: int, path: Path, seed: int, say: Any) -> dict[str, Any]:
    """`--compress`'s input: the city map with the fp16 embeddings `city_build` encodes (the same
    rows, chunk by chunk) and no codes, as `epg build` would write it; each chunk is made and
    written to the file as `save_map` reaches it (`storage.ChunkedRows`), so neither an [N, d]
    array nor a temporary copy of the 25.6 GB a 10 M map holds exists."""
    blocks = city_blocks(nodes)
    lanes = city_lanes(blocks)
    basis = city_basis(seed)
    t0 = time.perf_counter()
    graph = city_graph(lanes, blocks, {}, {})
    rows = CHUNK_LANES * LANE_NODES
    streamed = {m: storage.ChunkedRows(len(graph), d, rows, lambda i, m=m, d=d: chunk_embeddings(
        lanes, i, d, basis[m], seed)) for m, d in CITY_DIMS.items()}
    say(f"{len(graph)} nodes; writing {sum(r.nbytes for r in streamed.values()) / 1e9:.2f} GB of fp16 "
        f"embeddings in chunks of {rows}")
    storage.save_map(graph, path, streamed=streamed)
    return {"nodes": len(graph), "write_s": time.perf_counter() - t0, "file_mb": path.stat().st_size / 1e6,
            "fp16_mb": sum(r.nbytes for r in streamed.values()) / 1e6, "write_peak_rss_mb": peak_rss_mb()}


CITY_COMPRESS = """
import json, sys, time
sys.path.insert(0, sys.argv[3])
from bench_storage import peak_rss_mb, reset_peak_rss, rss_mb, rss_parts_mb
from epg.graph.compress import compress_graph
from epg.graph.storage import load_map, save_map
from epg.tasks.verdict import calibrate_and_store
out = {}
t0 = time.perf_counter()
graph = load_map(sys.argv[1], mmap=True, verify=True)
out["load_s"], out["rss_load_mb"] = time.perf_counter() - t0, rss_mb()
t0 = time.perf_counter()
small = compress_graph(graph, log=lambda m: print(m, file=sys.stderr, flush=True))
out["compress_s"], out["rss_compress_mb"], out["rss_compress_parts_mb"] = (
    time.perf_counter() - t0, rss_mb(), rss_parts_mb())
out["peak_compress_rss_mb"] = peak_rss_mb()
reset_peak_rss()
t0 = time.perf_counter()
thresholds = calibrate_and_store(small)
out["verdict_s"], out["peak_verdict_rss_mb"] = time.perf_counter() - t0, peak_rss_mb()
out["rss_verdict_mb"], out["rss_verdict_parts_mb"] = rss_mb(), rss_parts_mb()
out["thresholds"] = {k: getattr(thresholds, k) for k in ("simple", "bundle", "appearance", "source",
                                                          "samples", "undetermined", "nodes")}
out["decoded_whole"] = sorted(small._decoded)
t0 = time.perf_counter()
save_map(small, sys.argv[2])
out["save_s"] = time.perf_counter() - t0
out["codes_only"] = not small.embeddings and sorted(small.codes) == ["localization", "semantic"]
out["codes_mb"] = sum(c.nbytes for c in small.codes.values()) / 1e6
out["poses_as_stored"] = not hasattr(small.pose_table, "shape")
out["rss_mb"], out["rss_parts_mb"] = rss_mb(), rss_parts_mb()
out["peak_rss_mb"] = max(out["peak_compress_rss_mb"], peak_rss_mb())
print(json.dumps(out))
"""


def city_compress(path: Path, say: Any) -> dict[str, Any]:
    """Compress at city scale (issue 33): what `epg compress MAP -o SMALL` runs (cli/compress_cmd:
    `load_map(mmap=True, verify=True)`, `compress_graph` to opq64, `calibrate_and_store` on the
    whole compressed map, `save_map`), step by step in a fresh process, with each step's time
    and the peak RSS of the compress and, separately (the peak reset between), of the
    verdict's calibration. The output is removed."""
    out_path = path.with_name(path.stem + ".opq64.epg")
    say(f"compressing {path.name} ({path.stat().st_size / 1e9:.2f} GB) in a fresh process")
    try:
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", CITY_COMPRESS, str(path), str(out_path),
                               str(Path(__file__).parent)], check=True, stdout=subprocess.PIPE, text=True)
        figures = json.loads(done.stdout.strip().splitlines()[-1])
        return {"input_mb": path.stat().st_size / 1e6, "output_mb": out_path.stat().st_size / 1e6,
                "process_s": time.perf_counter() - t0} | figures
    finally:
        out_path.unlink(missing_ok=True)


def city_compress_main(nodes: int, folder: Path, seed: int = 0) -> dict[str, Any]:
    """`--city N --compress`: the fp16 city map written in streams, then compressed in a fresh
    process (`city_compress`)."""
    say = city_say(f"city {nodes} fp16")
    path = folder / f"city{nodes}.fp16.epg"
    written = city_fp16_map(nodes, path, seed, say)
    os.sync()
    return {"written": written, "compress": city_compress(path, say)}


def city_say(prefix: str) -> Any:
    return lambda m: print(f"[{prefix}] {m}", file=sys.stderr, flush=True)


def queries_file(path: Path) -> Path:
    """Where the queries and their exact top-10 of the city map at `path` are kept."""
    return path.with_suffix(".queries.npz")


def evict_from_page_cache(path: Path) -> None:
    """Drop the file's pages from the page cache (posix_fadvise DONTNEED; this file only, the
    machine's other files keep theirs), so the next open reads it from disk, as after a boot."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def city_figures(path: Path, query_file: Path, serve: bool, requests: int, say: Any,
                 serve_flags: tuple[str, ...] = (), cold: bool = False) -> dict[str, Any]:
    """A city map's figures: bytes per tensor; open, queries and routes in a fresh process
    (CITY_SERVE, when `query_file` is there; `cold`: the file evicted from the page cache
    first); with `serve`, `epg serve`'s over HTTP."""
    header, meta, _ = storage.read_header(path)
    if serve and VERDICT_KEY not in meta.get("build", {}):
        sys.exit(f"bench_storage: {path} stores no verdict thresholds (built before --serve existed): "
                 "epg serve's warm-up would calibrate it, an exact scan of the whole map; rebuild it")
    out: dict[str, Any] = {"file_mb": path.stat().st_size / 1e6,
                           "bytes_per_node": tensor_bytes(path, header["node/position"]["shape"][0])}
    if query_file.is_file():
        if cold:
            evict_from_page_cache(path)
        out["cold"] = cold
        done = subprocess.run([sys.executable, "-c", CITY_SERVE, str(path), str(query_file),
                               str(Path(__file__).parent)], check=True, stdout=subprocess.PIPE, text=True)
        out |= json.loads(done.stdout.strip().splitlines()[-1])
    else:
        say(f"no {query_file}: the in-process queries are skipped")
    if serve:
        out["http"] = city_http(path, requests, say, serve_flags)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", type=int, default=1_000_000)
    parser.add_argument("--semantic", type=int, default=768)
    parser.add_argument("--localization", type=int, default=512)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--city", type=int, default=None, metavar="NODES",
                        help="instead: a codes-only street-grid map of about NODES nodes, generated, "
                             "encoded and indexed in streams, then opened, queried and routed on in a "
                             "fresh process (issue 33: 10000000)")
    parser.add_argument("--queries", type=int, default=100, help="--city: queries per modality")
    parser.add_argument("--code-model", action="store_true",
                        help="--city: draw the codes in code space instead of encoding embeddings "
                             "(recall is then against exact search over the codes' reconstructions)")
    parser.add_argument("--out", type=Path, default=Path("."), help="--city: where the map is written")
    parser.add_argument("--keep", action="store_true",
                        help="--city: keep the map and its queries file in --out (for --city-map)")
    parser.add_argument("--serve", action="store_true",
                        help="--city, --city-map: also time `epg serve`'s HTTP answers on the map")
    parser.add_argument("--requests", type=int, default=100, help="--serve: requests per kind")
    parser.add_argument("--map-memory", choices=("auto", "read", "private-copy"), default="auto",
                        help="--city-map --serve: how the server holds the map (epg serve --map-memory)")
    parser.add_argument("--cold", action="store_true",
                        help="--city-map: evict the map file from the page cache before the fresh "
                             "process opens it (the figures after a boot)")
    parser.add_argument("--merge", action="store_true",
                        help="--city-map: instead, split the map into halves and time merging them back")
    parser.add_argument("--compress", action="store_true",
                        help="--city: instead, write the city map with fp16 embeddings (in streams) and "
                             "time `compress_graph` of it in a fresh process; --city-map: compress that "
                             "fp16 map")
    parser.add_argument("--city-map", type=Path, default=None, metavar="PATH",
                        help="instead: the figures of a city map built before (--keep), without building: "
                             "the fresh-process ones when its queries file is beside it, and with --serve "
                             "the HTTP ones")
    args = parser.parse_args()
    if args.city_map is not None and args.merge:
        print(json.dumps(city_merge(args.city_map, city_say(args.city_map.name)), indent=2))
        return
    if args.city_map is not None and args.compress:
        print(json.dumps(city_compress(args.city_map, city_say(args.city_map.name)), indent=2))
        return
    if args.city_map is not None:
        faiss.omp_set_num_threads(1)
        print(json.dumps(city_figures(args.city_map, queries_file(args.city_map), args.serve, args.requests,
                                      city_say(args.city_map.name), ("--map-memory", args.map_memory),
                                      args.cold),
                         indent=2))
        return
    if args.city is not None and args.compress:
        if args.keep:
            print(json.dumps(city_compress_main(args.city, args.out), indent=2))
            return
        with tempfile.TemporaryDirectory(dir=args.out) as folder:
            print(json.dumps(city_compress_main(args.city, Path(folder)), indent=2))
        return
    if args.city is not None:
        city = (args.city, args.queries, args.code_model, 0, args.serve, args.requests)
        if args.keep:
            print(json.dumps(city_main(args.city, args.out, *city[1:]), indent=2))
            return
        with tempfile.TemporaryDirectory(dir=args.out) as folder:
            print(json.dumps(city_main(args.city, Path(folder), *city[1:]), indent=2))
        return
    dims = {"semantic": args.semantic, "localization": args.localization}
    graph = synthetic_map(args.nodes, dims)
    with tempfile.TemporaryDirectory(dir=".") as folder:
        path = Path(folder) / "big.epg"
        t0 = time.perf_counter()
        storage.save_map(graph, path)
        save_s = time.perf_counter() - t0
        size = path.stat().st_size
        header, _, _ = storage.read_header(path)
        checked = sum(int(np.prod(info["shape"])) * np.dtype(storage._DTYPES[info["dtype"]]).itemsize
                      for name, info in header.items() if name.startswith(storage.LOAD_CHECKED_PREFIXES)
                      and not name.startswith(storage.LAZILY_CHECKED_PREFIXES))
        print(f"map: {args.nodes} nodes, {size / 1e9:.2f} GB ({checked / 1e6:.0f} MB checked on load); "
              f"saved in {save_s:.2f} s (checksums included)")

        load_s = timed(lambda: storage.load_map(path), args.repeat)
        real = storage.LOAD_CHECKED_PREFIXES
        storage.LOAD_CHECKED_PREFIXES = ()  # type: ignore[assignment]
        try:
            base_s = timed(lambda: storage.load_map(path), args.repeat)
        finally:
            storage.LOAD_CHECKED_PREFIXES = real  # type: ignore[misc]
        print(f"load_map: {load_s:.3f} s with the node-table checksums; baseline without them "
              f"{base_s:.3f} s (+{load_s - base_s:.3f} s)")

        loaded = storage.load_map(path)
        finite_s = timed(lambda: [first_non_finite_row(e) for e in loaded.embeddings.values()], args.repeat)
        print(f"first use of the embeddings: finite check {finite_s:.2f} s for "
              f"{sum(e.nbytes for e in loaded.embeddings.values()) / 1e9:.2f} GB")

        def first_reads() -> None:
            fresh = storage.load_map(path)
            for modality in fresh.embeddings:
                fresh.embedding(modality)

        first_s = timed(first_reads, args.repeat) - load_s
        gigabytes = sum(e.nbytes for e in loaded.embeddings.values()) / 1e9
        print(f"first read of every modality (checksum + finite check, paid by its first query): "
              f"{first_s:.2f} s, {gigabytes / first_s:.2f} GB/s")
        whole_s = timed(lambda: storage.load_map(path, verify=True), args.repeat)
        print(f"load_map(verify=True) (compress, index, merge): {whole_s:.2f} s")

        t0 = time.perf_counter()
        report = storage.verify_map(path)
        verify_s = time.perf_counter() - t0
        print(f"verify_map (epg verify): {verify_s:.2f} s, ok={report.ok}, "
              f"{report.bytes / 1e9 / verify_s:.2f} GB/s")

        data = np.fromfile(path, dtype=np.uint8, count=min(size, 512 << 20))
        crc_s = timed(lambda: zlib.crc32(memoryview(data)), 1)
        sha_s = timed(lambda: hashlib.sha256(memoryview(data)).digest(), 1)
        print(f"throughput on {data.nbytes / 1e6:.0f} MB: crc32 {data.nbytes / 1e9 / crc_s:.2f} GB/s, "
              f"sha256 {data.nbytes / 1e9 / sha_s:.2f} GB/s")


if __name__ == "__main__":
    main()
