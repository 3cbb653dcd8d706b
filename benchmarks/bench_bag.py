"""Pose pass over a ROS bag vs the same frames in the folder layout.

    python benchmarks/bench_bag.py [--frames 10000] [--repeat 3] [--size 32x24]

Writes (once, into a temporary folder) a smooth walk of N camera frames at 30 Hz (about
0.3 m/s, turning up to 40 deg/s) as
- the generic folder layout (`camera.json` + `poses.csv`), the baseline, and
- a robot's bag in each storage (ROS 1 `.bag`, ROS 2 sqlite3, ROS 2 MCAP): small rgb8 images,
  camera_info, tf `odom -> base_link` at 100 Hz (3 ms out of phase with the camera) and a static
  camera mount,
then times, best of `--repeat`, what `epg build`'s pose pass needs: opening the dataset and its
pose table (for the bag: the header stamps of every image, the whole tf, interpolation and
composition at each stamp; no pixels decoded), and the sampler's pose pass on that table.
Target: a bag at most a few times slower than the folder.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from epg.data.bagwrite import BagRecipe, write_bag
from epg.data.detect import open_sequence
from epg.data.memory import InMemorySequence
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import look_at, pose_errors
from epg.mapping.builder import BuildConfig, SequenceInput, plan_nodes


def smooth_walk(n: int, rate_hz: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """Poses [n, 4, 4] (z up, OpenCV camera axes) and times [n] of a smooth looping walk."""
    t = np.arange(n) / rate_hz
    position = np.stack([2.0 * np.sin(0.05 * t) + 0.5 * np.sin(0.31 * t), 1.5 * np.sin(0.07 * t),
                         1.4 + 0.05 * np.sin(0.9 * t)], axis=1)
    yaw = 0.3 * t + 0.8 * np.sin(0.5 * t)
    ahead = np.stack([np.cos(yaw), np.sin(yaw), 0.2 * np.sin(0.4 * t)], axis=1)
    return np.stack([look_at(p, p + a, (0, 0, 1)) for p, a in zip(position, ahead)]), t


def write_folder(folder: Path, poses: np.ndarray, times: np.ndarray, intr: Intrinsics) -> Path:
    folder.mkdir()
    (folder / "camera.json").write_text(json.dumps(intr.to_dict() | {"up": [0, 0, 1]}))
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    rows = ["image,timestamp,tx,ty,tz,qx,qy,qz,qw"]
    rows += [f"images/{i:06d}.png,{t:.9f}," + ",".join(f"{v:.9f}" for v in (*p[:3, 3], *qq))
             for i, (t, p, qq) in enumerate(zip(times, poses, q))]
    (folder / "poses.csv").write_text("\n".join(rows) + "\n")
    return folder


def open_with_table(path: Path) -> object:
    sequence = open_sequence(path)
    sequence.pose_table()
    return sequence


def best_time(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--size", default="32x24", help="image size WxH (32x24)")
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    intr = Intrinsics(0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2, w, h)
    poses, times = smooth_walk(args.frames)
    pixels = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    memory = InMemorySequence(poses, times, lambda i: pixels, intr, up=(0, 0, 1))

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        folder = write_folder(root / "folder", poses, times, intr)
        rows = [("folder (baseline)", folder, 0.0)]
        for storage in ("rosbag1", "sqlite3", "mcap"):
            path = root / ("walk.bag" if storage == "rosbag1" else f"walk_{storage}")
            t0 = time.perf_counter()
            write_bag(memory, path, BagRecipe(storage=storage, depth=False), image=lambda i: pixels)
            rows.append((f"bag {storage}", path, time.perf_counter() - t0))

        config = BuildConfig()
        print(f"pose pass over {args.frames} camera frames at 30 Hz ({args.frames / 30:.0f} s), "
              f"{w}x{h} images, tf at 100 Hz; best of {args.repeat}:")
        print(f"  {'dataset':<20} {'open + pose table':>18} {'+ sampler':>10} {'vs folder':>10} "
              f"{'size':>9}  {'max error':>18}")
        base = None
        for name, path, _ in rows:
            dt, seq = best_time(lambda p=path: open_with_table(p), args.repeat)
            assert seq is not None
            table = seq.pose_table()  # type: ignore[attr-defined]
            ds, _ = best_time(lambda s=seq: plan_nodes([SequenceInput(s)], config), args.repeat)
            base = dt + ds if base is None else base
            dxyz, dang = pose_errors(table.poses, poses[table.indices])
            size = sum(f.stat().st_size for f in ([path] if path.is_file() else path.rglob("*")))
            print(f"  {name:<20} {dt:>16.3f} s {ds:>8.3f} s {(dt + ds) / base:>9.1f}x "
                  f"{size / 1e6:>7.1f} MB  {dxyz.max() * 1e3:.3f} mm {dang.max():.3f} deg")
        print("  (bag writing, not timed above: "
              + ", ".join(f"{name.split()[1]} {t:.1f} s" for name, _, t in rows[1:]) + ")")


if __name__ == "__main__":
    main()
