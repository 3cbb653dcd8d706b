"""Query latency, memory and recall of the node index, exact vs approximate.

    python benchmarks/bench_query.py [--sizes 1000,10000,100000,1000000] [--dims 512,768]

Embeddings with real structure: a mixture of N/200 unit-norm "places" with noise (a map's
nodes cluster by place; i.i.d. Gaussian vectors, where no index beats a scan, are not what a
map holds). For each N and d: exact (`IndexFlatIP`) single-query p50/p99 and batched
(100 queries) ms/query; approximate (`ivf`, IVF + fp16) build time, p50/p99, recall@10
against exact; index memory. Targets on the 2-core dev machine: exact batched < 5 ms/query at
100 k; ivf at 100 k < 2 ms p50 with recall@10 >= 0.99; ivf at 1 M < 5 ms p50 with
recall@10 >= 0.95.
"""

from __future__ import annotations

import argparse
import time

import faiss
import numpy as np

from epg.tasks.index import EmbeddingIndex


def clustered(n: int, d: int, seed: int = 0, per_place: int = 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    places = rng.normal(size=(max(n // per_place, 10), d)).astype(np.float32)
    places /= np.linalg.norm(places, axis=1, keepdims=True)
    out = np.empty((n, d), np.float32)
    for a in range(0, n, 100_000):
        b = min(n, a + 100_000)
        x = places[rng.integers(0, len(places), b - a)]
        x = x + rng.normal(scale=1.0 / np.sqrt(d), size=(b - a, d)).astype(np.float32)
        out[a:b] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def latencies(index: EmbeddingIndex, queries: np.ndarray, k: int = 10) -> tuple[float, float]:
    times = []
    for q in queries:
        t0 = time.perf_counter()
        index.search(q, k)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def batched_ms(index: EmbeddingIndex, queries: np.ndarray, k: int = 10) -> float:
    t0 = time.perf_counter()
    index.search(queries, k)
    return (time.perf_counter() - t0) * 1e3 / len(queries)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,10000,100000,1000000")
    parser.add_argument("--dims", default="512,768")
    parser.add_argument("--queries", type=int, default=100)
    args = parser.parse_args()
    print(f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} threads")
    header = (f"{'N':>8} {'d':>4} | {'exact p50':>9} {'p99':>7} {'batch/q':>8} {'MB':>7} | "
              f"{'ivf build s':>11} {'p50':>6} {'p99':>6} {'batch/q':>8} {'R@10':>6} {'MB':>7}")
    print(header)
    print("-" * len(header))
    for n in (int(s) for s in args.sizes.split(",")):
        for d in (int(s) for s in args.dims.split(",")):
            data = clustered(n + args.queries, d, seed=n + d)
            queries, base = data[: args.queries], data[args.queries:]
            exact = EmbeddingIndex(base, "exact")
            e50, e99 = latencies(exact, queries[:30])
            eb = batched_ms(exact, queries)
            truth = exact.search(queries, 10).ids
            emb = exact.to_bytes().nbytes / 1e6
            row = f"{n:>8} {d:>4} | {e50:9.2f} {e99:7.2f} {eb:8.2f} {emb:7.1f} | "
            if n >= 1000:
                t0 = time.perf_counter()
                ivf = EmbeddingIndex(base, "ivf")
                build = time.perf_counter() - t0
                a50, a99 = latencies(ivf, queries)
                ab = batched_ms(ivf, queries)
                got = ivf.search(queries, 10).ids
                recall = np.mean([len(set(t) & set(g)) / 10 for t, g in zip(truth, got)])
                row += (f"{build:11.1f} {a50:6.2f} {a99:6.2f} {ab:8.3f} {recall:6.3f} "
                        f"{ivf.to_bytes().nbytes / 1e6:7.1f}")
            print(row, flush=True)
            del exact, data, base
    print("times in ms; 'batch/q' = a batch of queries / their number; MB = index memory")


if __name__ == "__main__":
    main()
