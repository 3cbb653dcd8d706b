"""Encoding throughput of `epg build`: local against Ray Data with 1 and 2 encoder actors.

    python benchmarks/bench_ray.py [--frames 600] [--localization effnet-vlad] [--batch-size 8]
        [--address HOST:PORT]

One synthetic sequence (textured frames along a random walk, decoded per frame like a
dataset) is built three times in the same run: locally, and with `--ray` on a local 2-CPU
cluster (or the running cluster at `--address`, e.g. `ray start --head` plus a `ray start
--address` worker node: separate processes, as on real machines) with 1 and 2 workers.
Prints node frames encoded per second of the encoding stage and checks that the three maps
are identical. On a real cluster the same stage runs with one
GPU per actor (`ray start` on every node, then `epg build ... --ray auto`).
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np

from epg.data.memory import InMemorySequence
from epg.encoders.base import create_encoder
from epg.geometry.camera import Intrinsics
from epg.geometry.trajectory import random_walk
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import save_map
from epg.mapping.builder import BuildConfig, SequenceInput, build_map
from epg.mapping.distributed import connect, ray_encode_stage


def textured(index: int, size: tuple[int, int] = (240, 320)) -> np.ndarray:
    """A deterministic textured RGB frame (blurred noise, so encoders have structure)."""
    import cv2

    rng = np.random.default_rng(index)
    image = rng.integers(0, 255, size=(size[0] // 8, size[1] // 8, 3), dtype=np.uint8)
    return cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_CUBIC)


def fingerprint(graph: EmbeddingPoseGraph) -> str:
    """SHA-256 of the map file the graph is written as."""
    with tempfile.TemporaryDirectory() as tmp:
        return hashlib.sha256(save_map(graph, Path(tmp) / "m.epg").read_bytes()).hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--localization", default="effnet-vlad")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--address", default=None, help="an existing Ray cluster (default: a local one)")
    args = parser.parse_args()
    poses, times = random_walk(args.frames, seed=0)
    sequence = InMemorySequence(poses, times, textured, Intrinsics(250, 250, 160, 120, 320, 240),
                                up=(0, 0, 1), name="walk")
    inputs = [SequenceInput(sequence, "walk")]
    config = BuildConfig()
    results = {}
    import ray

    started = (connect(args.address, log_to_driver=False) if args.address else
               connect("local", num_cpus=2, _node_ip_address="127.0.0.1", log_to_driver=False))
    try:
        stages = (("local", None), ("ray x1", ray_encode_stage(1)), ("ray x2", ray_encode_stage(2)))
        for label, stage in stages:
            encoder = create_encoder(args.localization)
            t0 = time.perf_counter()
            graph, report = build_map(inputs, {"localization": encoder}, config, args.batch_size,
                                      progress=False, encode_stage=stage)
            total = time.perf_counter() - t0
            stage_s = total - report.pose_pass_s - sum(report.fit_s.values())
            results[label] = (len(graph), stage_s, total, fingerprint(graph))
            print(f"{label:>7}: {len(graph)} nodes, encoding stage {stage_s:.1f} s "
                  f"({len(graph) / stage_s:.1f} frames/s), build {total:.1f} s", flush=True)
    finally:
        if started:
            ray.shutdown()
    same = len({r[3] for r in results.values()}) == 1
    base = results["local"][1]
    for label, (_, stage_s, _, _) in results.items():
        print(f"{label:>7}: speed-up {base / stage_s:.2f}x over local")
    print(f"maps identical: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
