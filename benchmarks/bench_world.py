"""Speed of the synthetic world generator (moderngl + EGL; on a CPU, Mesa's llvmpipe).

    python benchmarks/bench_world.py [--rooms 3] [--frames 900] [--width 640] [--height 480]

1. Renderer alone: colour + metric depth + labels at 640x480 along the map walk, read
   back into numpy (no encoding). Target: >= 50 frames/s on the 2-core dev machine.
2. Whole `generate_world` with the default arguments: scene, walks, rendering, JPEG/PNG
   encoding (in 2 threads, overlapping the rendering) and writing both walks.
The machine's load average is printed: on a shared 2-core machine other processes change
these numbers a lot, so compare runs made at similar load.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from epg.world import DEFAULT_FRAMES, DEFAULT_ROOMS
from epg.world.generate import default_intrinsics, generate_world
from epg.world.render import Renderer
from epg.world.scene import build_scene
from epg.world.trajectory import plan_walks


def renderer_rate(rooms: int, frames: int, width: int, height: int) -> tuple[float, str]:
    scene = build_scene(0, rooms)
    walk, _ = plan_walks(scene, frames, 0)
    with Renderer(scene, default_intrinsics(width, height)) as renderer:
        renderer.render(walk.poses[0])
        t0 = time.perf_counter()
        for T in walk.poses:
            renderer.render(T)
        rate = len(walk.poses) / (time.perf_counter() - t0)
        return rate, renderer.ctx.info["GL_RENDERER"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rooms", type=int, default=DEFAULT_ROOMS)
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    rate, gl = renderer_rate(args.rooms, min(args.frames, 600), args.width, args.height)
    print(f"renderer ({gl}), {args.width}x{args.height} RGB + depth + labels: "
          f"{rate:.0f} frames/s")

    out = Path(tempfile.mkdtemp(prefix="bench-world-")) / "world"
    try:
        t0 = time.perf_counter()
        info = generate_world(out, rooms=args.rooms, frames=args.frames, width=args.width,
                              height=args.height)
        total = time.perf_counter() - t0
        n = 2 * args.frames
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
        t = info.timings
        print(f"generate_world rooms={args.rooms} frames={args.frames} x 2 walks: {total:.1f} s, "
              f"{n / total:.0f} frames/s overall ({n / t['write_s']:.0f} frames/s rendering + "
              f"encoding + writing; scene {t['scene_s']:.2f} s, walks {t['trajectory_s']:.2f} s, "
              f"render calls {t['render_s']:.1f} s), {size:.0f} MiB")
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
