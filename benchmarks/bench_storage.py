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
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from epg.geometry.grid import Grid, GridConfig
from epg.geometry.trajectory import random_walk
from epg.graph import storage
from epg.graph.epg import EmbeddingPoseGraph, first_non_finite_row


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", type=int, default=1_000_000)
    parser.add_argument("--semantic", type=int, default=768)
    parser.add_argument("--localization", type=int, default=512)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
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
