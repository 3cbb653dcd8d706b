"""Cold CLI queries: `epg query MAP "TEXT" --json` and `epg query MAP --image PATH --json`, each in
a fresh process, on ONNX Runtime with the epg cache filled, beside today's torch path measured in
the same run; optionally `epg demo`.

    python benchmarks/bench_cold.py [MAP.epg] [--repeats 3] [--baseline-src ../main/src] [--demo]
                                    [--busy 2]

Without MAP it builds one from 7-Scenes RedKitchen frames 0-299 ($EPG_DATA, default
../shared/data) with the offline encoders (conse + effnet-vlad). Paths timed:
  onnx         this tree, backend auto (ONNX Runtime), epg cache warm (exports made first, once)
  torch-cached this tree, EPG_BACKEND=torch, class-sentence table read from the cache
  torch-today  EPG_BACKEND=torch with an empty cache each run (what every process paid before
               the cache: 1000 class sentences embedded per text query); with --baseline-src,
               that source tree instead (e.g. the main branch) with its own code paths.
Figures: median wall and child CPU (user + sys) seconds over the repeats, the top hit of each
path (they must agree), and the load average before and after (the dev machine is shared: wall
time under load is several times the CPU time). Targets (issue 23): cold text query <= 2 s and
>= 6x faster than today's; cold image query <= 2 s; `epg demo` <= 60 s on an idle 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("EPG_DATA", REPO.parent / "shared" / "data"))


def child_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_cold(args: list[str], env: dict[str, str], src: Path) -> tuple[float, float, str]:
    """(wall s, CPU s, stdout) of `epg ARGS` in a fresh interpreter with `src` on the path."""
    full = {**os.environ, **env, "PYTHONPATH": str(src)}
    cpu0, t0 = child_cpu(), time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "epg.cli.main", *args], env=full,
                            capture_output=True, text=True, timeout=900)
    wall, cpu = time.perf_counter() - t0, child_cpu() - cpu0
    if result.returncode != 0:
        raise SystemExit(f"epg {' '.join(args)} failed ({result.returncode}): {result.stderr[-800:]}")
    return wall, cpu, result.stdout


def top_node(stdout: str) -> int | None:
    results = json.loads(stdout).get("results", [])
    return int(results[0]["node"]) if results else None


def build_map(out: Path, src: Path, cache: Path) -> Path:
    dataset = DATA / "7scenes-redkitchen"
    if not dataset.is_dir():
        raise SystemExit(f"no MAP given and {dataset} is absent (set EPG_DATA)")
    run_cold(["build", str(dataset), "--frames", "0:300", "-o", str(out), "-q"],
             {"EPG_CACHE_DIR": str(cache)}, src)
    return out


def encoding_throughput(n: int) -> None:
    """Frames/s through conse (images) and effnet-vlad (local descriptors) on each backend."""
    from epg.data.frame import read_rgb
    from epg.encoders.base import create_encoder

    frames = [read_rgb(DATA / "7scenes-redkitchen" / f"frame-{i:06d}.color.jpg")
              for i in range(0, 10 * n, 10)]
    rates = {}
    for backend in ("torch", "onnx"):
        semantic = create_encoder("conse", backend=backend, device="cpu")
        localization = create_encoder("effnet-vlad", backend=backend, device="cpu")
        semantic.class_probabilities(frames[:2])
        localization.local_descriptors(frames[:2])
        cpu0, t0 = time.process_time(), time.perf_counter()
        semantic.class_probabilities(frames)
        localization.local_descriptors(frames)
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        rates[backend] = (n / wall, n / cpu)
        print(f"encoding {backend:5s}: {n / wall:5.1f} frames/s wall, {n / cpu:5.1f} frames/s of CPU "
              f"(conse + effnet-vlad, {n} frames)")
    print(f"encoding onnx / torch: {rates['onnx'][0] / rates['torch'][0]:.2f}x wall, "
          f"{rates['onnx'][1] / rates['torch'][1]:.2f}x CPU (target >= 1.5x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("map", nargs="?", type=Path)
    parser.add_argument("--text", default="a dining table")
    parser.add_argument("--image", type=Path, help="query image (default RedKitchen frame 500)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline-src", type=Path, help="source tree of today's epg (its src/)")
    parser.add_argument("--demo", action="store_true", help="also time `epg demo` (minutes; with "
                        "--baseline-src, that tree's demo too)")
    parser.add_argument("--busy", type=int, default=0, metavar="N",
                        help="N busy-loop processes compete with the demo (CI-like load; 0: none)")
    parser.add_argument("--throughput", type=int, default=16, metavar="N",
                        help="frames/s of the build's encoders on N RedKitchen frames, per backend "
                             "(in this process, after a warm-up; 0: skip)")
    args = parser.parse_args()
    src = REPO / "src"
    work = Path(tempfile.mkdtemp(prefix="bench-cold-"))
    # every path with its bytecode cached, as an installed package has it (a dev machine that
    # sets PYTHONDONTWRITEBYTECODE adds 0.5 s of compiling to each run otherwise)
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    os.environ["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    cache = work / "cache"
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on "
          f"{os.cpu_count()} CPUs")
    map_path = args.map or build_map(work / "rk.epg", src, cache)
    image = args.image or DATA / "7scenes-redkitchen" / "frame-000500.color.jpg"
    text_args = ["query", str(map_path), args.text, "--json"]
    image_args = ["query", str(map_path), "--image", str(image), "--json"]
    warm = {"EPG_CACHE_DIR": str(cache)}
    t0 = time.perf_counter()
    run_cold(["weights", "export"], warm, src)
    run_cold(text_args, {**warm, "EPG_BACKEND": "torch"}, src)  # the torch class table
    print(f"one-time export and class tables: {time.perf_counter() - t0:.1f} s")

    def today(n: int) -> tuple[dict[str, str], Path]:
        env = {"EPG_BACKEND": "torch", "EPG_CACHE_DIR": str(work / f"empty-{n}")}
        return env, args.baseline_src or src

    paths = {
        "onnx": lambda n: (warm, src),
        "torch-cached": lambda n: ({**warm, "EPG_BACKEND": "torch"}, src),
        "torch-today": today,
    }
    figures: dict[tuple[str, str], tuple[float, float, int | None]] = {}
    for kind, command in (("text", text_args), ("image", image_args)):
        for name, setup in paths.items():
            walls, cpus, tops = [], [], set()
            for n in range(args.repeats):
                env, tree = setup(n)
                wall, cpu, out = run_cold(command, env, tree)
                walls.append(wall)
                cpus.append(cpu)
                tops.add(top_node(out))
            figures[(kind, name)] = (statistics.median(walls), statistics.median(cpus),
                                     next(iter(tops)) if len(tops) == 1 else None)
            print(f"{kind:5s} {name:12s} wall {statistics.median(walls):6.2f} s "
                  f"(min {min(walls):.2f})  cpu {statistics.median(cpus):6.2f} s  top {sorted(tops)}")
    for kind, target in (("text", 2.0), ("image", 2.0)):
        wall, cpu, _ = figures[(kind, "onnx")]
        base_wall, base_cpu, _ = figures[(kind, "torch-today")]
        print(f"{kind}: onnx {wall:.2f} s wall / {cpu:.2f} s cpu vs today {base_wall:.2f} / "
              f"{base_cpu:.2f}: {base_wall / wall:.1f}x wall, {base_cpu / cpu:.1f}x cpu; target "
              f"<= {target:.0f} s: {'met' if wall <= target else 'NOT met'} (wall), "
              f"{'met' if cpu <= target else 'NOT met'} (cpu)")
    if args.throughput:
        encoding_throughput(args.throughput)
    if args.demo:
        trees = [("this tree", src)] + ([("baseline", args.baseline_src)] if args.baseline_src else [])
        for name, tree in trees:
            time_demo(name, tree, work / f"demo-{len(name)}", warm, args.busy)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


BUSY_LOOP = "while True: pass"


def time_demo(name: str, src: Path, out: Path, env: dict[str, str], busy: int) -> None:
    """Wall and CPU of `epg demo` from `src` into a fresh `out`, with `busy` busy-loop
    processes competing for the cores meanwhile (CI-like load; stopped after)."""
    loops = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(busy)]
    try:
        load = os.getloadavg()[0]
        cpu0, t0 = child_cpu(), time.perf_counter()
        result = subprocess.run([sys.executable, "-m", "epg.cli.main", "demo", "-o", str(out)],
                                env={**os.environ, **env, "PYTHONPATH": str(src)},
                                capture_output=True, text=True, timeout=1800)
        wall, cpu = time.perf_counter() - t0, child_cpu() - cpu0
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()
    print(f"epg demo ({name}, {busy} busy loops): "
          f"{'ok' if result.returncode == 0 else f'FAILED ({result.returncode})'} wall {wall:.1f} s, "
          f"cpu {cpu:.1f} s, load {load:.1f} -> {os.getloadavg()[0]:.1f} (target <= 60 s)")


if __name__ == "__main__":
    main()
