"""What a live map's defences cost and save (docs/design.md sections 22 and 25, issue 35).

    python benchmarks/bench_live_hostile.py [--stops 3] [--flips 40] [--frames 90] [--work DIR]

- **stop**: `epg serve MAP` (a 200-frame color-histogram map of the tests' walk) and `epg serve
  --live-dir` with 200 frames sent are sent SIGTERM, `--stops` times each: seconds to the
  `epg serve: stopped` line (the server's own work, compaction included) and to the process's
  exit (the interpreter's teardown after it), and whether the journal was folded;
- **damage**: a crashed live map of `--frames` frames (`tests/hardening.crashed_live_map`), one
  byte flipped at `--flips` offsets spread over its journal: frames recovered against a clean
  replay of the same journal (min / median / max lost, refusals);
- **checks**: milliseconds to check a 640x480 frame's colour JPEG and 16-bit depth PNG
  (`check_live_frame`'s decoders), on 7-Scenes RedKitchen frame 150 when EPG_DATA has it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT / "tests")]
INTR = {"fx": 5, "fy": 5, "cx": 3, "cy": 2, "width": 6, "height": 4}


def stop_once(args: list[str], frames: int, live_dir: Path | None) -> tuple[float, float, bool]:
    """SIGTERM to `epg serve ARGS` after `frames` frames: (s to 'stopped', s to exit, folded)."""
    env = {**os.environ, "PYTHONPATH": f"{ROOT / 'src'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    process = subprocess.Popen(
        [sys.executable, "-m", "epg.cli.main", "serve", *args, "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert process.stdout is not None and process.stderr is not None
        select.select([process.stdout], [], [], 120)
        url = re.search(r"http://127\.0\.0\.1:\d+", process.stdout.readline())
        assert url, "the server did not start"
        with httpx.Client(base_url=url.group(0), timeout=60) as client:
            if frames:
                client.post(
                    "/api/maps", json={"name": "m", "semantic": "none", "localization": "color-histogram"}
                )
                records = [
                    {
                        "stamp": i * 0.5,
                        "position": [i * 0.1, 0, 0],
                        "quaternion": [0, 0, 0, 1],
                        "image": f"c{i}",
                        "raw": [6, 4],
                        "intrinsics": INTR,
                    }
                    for i in range(frames)
                ]
                files = {
                    f"c{i}": (f"c{i}", np.full((4, 6, 3), i % 256, np.uint8).tobytes()) for i in range(frames)
                }
                for start in range(0, frames, 50):
                    client.post(
                        "/api/maps/m/frames",
                        data={"frames": json.dumps(records[start : start + 50])},
                        files={k: files[k] for k in list(files)[start : start + 50]},
                    )
            client.get("/api/maps")
        time.sleep(0.5)
        lines: list[float] = []
        stderr = process.stderr

        def read() -> None:
            for line in stderr:
                if "stopped" in line:
                    lines.append(time.monotonic() - sent)

        sent = time.monotonic()
        process.send_signal(signal.SIGTERM)
        reader = threading.Thread(target=read)
        reader.start()
        process.wait(120)
        ended = time.monotonic() - sent
        reader.join()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    folded = live_dir is None or not (live_dir / "m.journal").exists()
    return (lines[0] if lines else float("nan")), ended, folded


def stops(work: Path, count: int) -> None:
    from test_builder import walk_sequence

    from epg.encoders.histogram import ColorHistogramEncoder
    from epg.graph.storage import save_map
    from epg.mapping.builder import BuildConfig, SequenceInput, build_map

    graph, _ = build_map(
        [SequenceInput(walk_sequence(200, seed=1))],
        {"localization": ColorHistogramEncoder()},
        BuildConfig(),
        progress=False,
    )
    path = save_map(graph, work / "map.epg")
    for label, frames in (("epg serve MAP", 0), ("epg serve --live-dir, 200 frames", 200)):
        runs = []
        for k in range(count):
            live = work / f"live-{frames}-{k}"
            live.mkdir()
            runs.append(
                stop_once(
                    ["--live-dir", str(live)] if frames else [str(path)], frames, live if frames else None
                )
            )
        print(
            f"{label}: stopped {', '.join(f'{r[0]:.2f}' for r in runs)} s; exit "
            f"{', '.join(f'{r[1]:.2f}' for r in runs)} s; folded {all(r[2] for r in runs)}"
        )


def damage(work: Path, frames: int, flips: int) -> None:
    from hardening import crashed_live_map, flip_byte, frame_records

    from epg.errors import EpgError
    from epg.tasks.live import LiveMap, live_paths

    base = crashed_live_map(work / "crashed", frames, seed=11).parent
    clean_dir = work / "clean"
    shutil.copytree(base, clean_dir)
    LiveMap(clean_dir / "walk.epg").close(compact=False)
    clean = set(frame_records(live_paths(clean_dir / "walk.epg")[1]))
    size = live_paths(base / "walk.epg")[1].stat().st_size
    lost, refused = [], 0
    for k in range(flips):
        copy = work / f"flip{k}"
        shutil.copytree(base, copy)
        journal = live_paths(copy / "walk.epg")[1]
        flip_byte(journal, int(size * (k + 0.5) / flips))
        try:
            LiveMap(copy / "walk.epg").close(compact=False)
        except EpgError:
            refused += 1
            continue
        lost.append(len(clean - set(frame_records(journal))))
    print(
        f"damage: {flips} flips over a {size}-byte journal of {frames} frames ({len(clean)} replay "
        f"clean): lost min {min(lost)} median {statistics.median(lost):g} max {max(lost)}; refused {refused}"
    )


def checks() -> None:
    import cv2

    from epg.tasks.live import _colour_size, _depth_metres

    data = Path(os.environ.get("EPG_DATA", "/nonexistent")) / "7scenes-redkitchen"
    if (data / "frame-000150.color.jpg").is_file():
        colour = (data / "frame-000150.color.jpg").read_bytes()
        depth = (data / "frame-000150.depth.png").read_bytes()
        source = "RedKitchen frame 150"
    else:
        rng = np.random.default_rng(0)
        image = cv2.GaussianBlur((rng.random((480, 640, 3)) * 255).astype(np.uint8), (9, 9), 3)
        colour = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        depth = cv2.imencode(".png", (rng.random((480, 640)) * 3000 + 500).astype(np.uint16))[1].tobytes()
        source = "synthetic 640x480"
    for name, check in (
        ("colour JPEG", lambda: _colour_size(colour, 0)),
        ("depth PNG16", lambda: _depth_metres(depth, 0.001, 0)),
    ):
        check()
        start = time.perf_counter()
        for _ in range(60):
            check()
        print(f"checks ({source}): {name} {(time.perf_counter() - start) / 60 * 1000:.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--stops", type=int, default=3)
    parser.add_argument("--flips", type=int, default=40)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_live_hostile-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"load average {os.getloadavg()[0]:.1f}, work {work}")
    checks()
    damage(work, args.frames, args.flips)
    stops(work, args.stops)


if __name__ == "__main__":
    main()
