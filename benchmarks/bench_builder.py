"""Speed of the grid + sampling stage, and how few frames a real sequence needs encoded.

    python benchmarks/bench_builder.py [--frames 1000000] [--repeat 3]

1. 1 M poses of a synthetic random walk (30 Hz hand-held-like motion) through the
   CellSampler in 64 k chunks, as `epg build` does: keys, centering scores, visits, revisit
   rule. No image decoding, no encoder. Target: >= 1 M frames/s on the 2-core dev machine.
   Baseline in the same run: the same stage written as a per-frame Python loop (what a naive
   streaming builder does), on a slice of the input.
2. frames seen / frames encoded on 7-Scenes RedKitchen at dl = 0.4 m, 30 deg, 30 deg
   (skipped when the data are absent; set EPG_DATA).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from epg.geometry.grid import Grid, GridConfig
from epg.geometry.trajectory import random_walk
from epg.mapping.builder import BuildConfig, SequenceInput, plan_nodes
from epg.mapping.sampler import POSE_CHUNK, CellSampler, final_selection


def sampler_rate(poses: np.ndarray, times: np.ndarray, repeat: int) -> tuple[float, int]:
    best = np.inf
    for _ in range(repeat):
        sampler = CellSampler(Grid(GridConfig()))
        t0 = time.perf_counter()
        writes = []
        for a in range(0, len(poses), POSE_CHUNK):
            writes += sampler.push(poses[a:a + POSE_CHUNK], times[a:a + POSE_CHUNK])
        writes += sampler.close()
        nodes = len(final_selection(writes))
        best = min(best, time.perf_counter() - t0)
    return len(poses) / best, nodes


def per_frame_rate(poses: np.ndarray, times: np.ndarray) -> float:
    """Baseline: one push per frame (keys and scores computed frame by frame)."""
    sampler = CellSampler(Grid(GridConfig()))
    t0 = time.perf_counter()
    for n in range(len(poses)):
        sampler.push(poses[n:n + 1], times[n:n + 1])
    sampler.close()
    return len(poses) / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    poses, times = random_walk(args.frames, seed=0)
    rate, nodes = sampler_rate(poses, times, args.repeat)
    baseline = per_frame_rate(poses[:20000], times[:20000])
    print(f"grid + sampling, {args.frames} poses ({args.frames / 30 / 3600:.1f} h at 30 Hz):")
    print(f"  chunked (epg build)   {rate / 1e6:8.2f} M frames/s   -> {nodes} nodes "
          f"({args.frames / nodes:.0f} frames per node)")
    print(f"  per-frame loop        {baseline / 1e6:8.3f} M frames/s   (baseline, 20 k poses)")
    print(f"  speed-up              {rate / baseline:8.0f} x   target >= 1 M frames/s: "
          f"{'met' if rate >= 1e6 else 'NOT met'}")

    root = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    kitchen = root / "7scenes-redkitchen"
    if not kitchen.is_dir():
        print(f"7-Scenes RedKitchen: skipped ({kitchen} not found; set EPG_DATA)")
        return
    from epg.data.detect import open_sequence

    sequence = open_sequence(kitchen, "7scenes")
    config = BuildConfig(grid=GridConfig(0.4, 30, 30, tuple(sequence.up)))
    t0 = time.perf_counter()
    plan = plan_nodes([SequenceInput(sequence)], config)
    dt = time.perf_counter() - t0
    seen, kept = plan.stats.frames, len(plan.frame_index)
    print(f"7-Scenes RedKitchen (dl 0.4 m, 30 deg, 30 deg): {seen} frames seen, {kept} encoded "
          f"({kept / seen:.1%}), {plan.stats.visits} visits, {plan.stats.skipped_recent} "
          f"revisits within 10 s skipped, {plan.stats.replaced} replaced; pose pass {dt * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
