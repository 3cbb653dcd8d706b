"""A fleet of robot sessions built in parallel on a Ray cluster and merged aligned (`epg fleet`),
against the same sessions built one after another in this process.

    python benchmarks/bench_fleet.py [--sessions 8] [--frames 400] [--walk-frames 800] [--workers 2]
        [--address HOST:PORT] [--localization effnet-vlad]

The sessions are overlapping stretches of a generated world's two walks (seed 1, 2 rooms,
`--walk-frames` a walk at 160x120), each but the first moved into a frame of its own (a random
yaw and floor-plane offset, as robots with their own odometry origins record), with scene
clouds fused from their depth (so each alignment is verified by ICP). Without
`--address` a cluster of `--workers` one-CPU worker nodes (and a head with no CPUs) is started
here with `ray.cluster_utils.Cluster`. Prints the vocabulary fit, the sequential build, the
cluster build and the merge in seconds, which sessions were merged, and each merged session's
transform error against the truth.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from moved import moved_session, yaw_move

from epg.geometry.points import SCENE_CLOUD_VOXEL_M
from epg.geometry.poses import pose_errors, transform_poses
from epg.mapping import build
from epg.mapping.build import BuildSettings
from epg.tasks.fleet import (
    FleetResult,
    build_fleet,
    fleet_sessions,
    merge_sessions,
    pinned_settings,
    store_verdict,
)
from epg.tasks.settings import FleetSettings
from epg.world.generate import generate_world


def make_sessions(world: Path, out: Path, count: int, frames: int, walk_frames: int, seed: int = 0
                  ) -> tuple[list[Path], list[np.ndarray]]:
    """`count` sessions of `frames` frames, alternating between the walks, spread over each;
    the first in the world frame, the others moved. Returns the folders and their moves."""
    rng = np.random.default_rng(seed)
    per_walk = (count + 1) // 2
    starts = np.linspace(0, walk_frames - frames, per_walk).astype(int)
    folders, moves = [], []
    for i in range(count):
        walk, start = world / f"walk{i % 2 + 1}", int(starts[i // 2])
        move = np.eye(4) if i == 0 else yaw_move(rng.uniform(-np.pi, np.pi), *rng.uniform(-20, 20, 2))
        folders.append(moved_session(walk, out / f"robot{i}", move, slice(start, start + frames)))
        moves.append(move)
    return folders, moves


def error(found: list[list[float]], move: np.ndarray) -> tuple[float, float]:
    """Worst position (m, over a 6 m box) and angle (deg) error of `found` as move's inverse."""
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = [[x, y, 1.4] for x in (-3, 3) for y in (-3, 3)]
    dxyz, dang = pose_errors(transform_poses(np.asarray(found) @ move, poses), poses)
    return float(dxyz.max()), float(dang.max())


def sequential(folders: list[Path], out: Path, settings: BuildSettings) -> float:
    """Build the sessions one after another here and merge them; the build seconds."""
    sessions = fleet_sessions(folders, out)
    t0 = time.perf_counter()
    for s in sessions:
        build.main([s.source], s.map_path, settings, progress=False, before_save=store_verdict)
    seconds = time.perf_counter() - t0
    merge_sessions(sessions)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=8)
    parser.add_argument("--frames", type=int, default=400, help="frames a session")
    parser.add_argument("--walk-frames", type=int, default=800, help="frames of each generated walk")
    parser.add_argument("--workers", type=int, default=2, help="worker nodes of the local cluster")
    parser.add_argument("--address", default=None, help="an existing cluster instead")
    parser.add_argument("--localization", default="effnet-vlad")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        generate_world(root / "world", seed=1, rooms=2, frames=args.walk_frames, width=160, height=120)
        folders, moves = make_sessions(root / "world", root, args.sessions, args.frames, args.walk_frames)
        settings = BuildSettings(semantic="none", localization=args.localization,
                                 scene_cloud=SCENE_CLOUD_VOXEL_M)
        (root / "seq").mkdir()
        t0 = time.perf_counter()
        pinned = pinned_settings(settings, folders, root / "seq", lambda _m: None)
        print(f"vocabulary fitted once on all sessions: {time.perf_counter() - t0:.1f} s", flush=True)
        local_s = sequential(folders, root / "seq", pinned)
        print(f"sequential, this process: built {len(folders)} sessions in {local_s:.1f} s", flush=True)
        cluster, address = None, args.address
        if address is None:
            from ray.cluster_utils import Cluster

            cluster = Cluster(initialize_head=True, enable_token_auth=False,
                              head_node_args={"num_cpus": 0, "temp_dir": str(root / "ray")})
            for _ in range(args.workers):
                cluster.add_node(num_cpus=1, object_store_memory=150 * 2**20)
            address = cluster.address
        try:
            result = build_fleet(folders, root / "fleet.epg", replace(settings, vocab=pinned.vocab),
                                 FleetSettings(address=address, sessions_dir=root / "fleet"))
        finally:
            if cluster is not None:
                cluster.shutdown()
    report(result, moves, local_s, args.workers if args.address is None else None)


def report(result: FleetResult, moves: list[np.ndarray], local_s: float, workers: int | None) -> None:
    where = f"{workers} worker nodes" if workers else "the given cluster"
    print(f"cluster ({where}): built {len(result.sessions)} sessions in {result.build_s:.1f} s "
          f"(speed-up {local_s / result.build_s:.2f}x), merged in {result.merge_s:.1f} s")
    for s, move in zip(result.sessions, moves):
        line = f"  {s.name}: {s.nodes} nodes, built in {s.seconds:.1f} s, {s.state}"
        if s.alignment is not None:
            dxyz, dang = error(s.alignment.transform.tolist(), move)
            line += f", transform error {dxyz:.3f} m / {dang:.2f} deg"
        print(line + (f" ({s.reason})" if s.state == "left out" else ""))
    merged = sum(s.state != "left out" for s in result.sessions)
    print(f"merged map: {len(result.graph)} nodes from {merged} of {len(result.sessions)} sessions")


if __name__ == "__main__":
    main()
