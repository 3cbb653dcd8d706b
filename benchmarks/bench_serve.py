"""`epg serve` latency and a soak, against the cold CLI in the same run.

    python benchmarks/bench_serve.py [--map rk.epg] [--text 100] [--image 40] [--soak 1000]

Without --map, builds the 7-Scenes RedKitchen map (EPG_DATA) with the offline encoders
(`--semantic conse --localization effnet-vlad`) into --work once. Starts the real server
(`epg serve MAP --port 0`, a subprocess on 127.0.0.1), warms it with a few requests, then:

- text and image queries (POST /api/query), p50/p99 latency with 1 client and with 16
  concurrent clients (httpx, one connection each), requests/s, and the server's CPU per
  request (user + system of all its threads, from /proc: the figure a loaded machine does not
  inflate the way it inflates latency);
- the baseline: the same text and image query as a cold `epg query` subprocess (what a caller
  without the server pays: interpreter, torch, encoders and map load per query);
- a soak: 16 clients, a bounded count of mixed requests (text and image queries, ask,
  navigate, node lists and thumbnails), zero errors expected, and the server's resident memory
  (VmRSS) before and after (flat expected).
"""

from __future__ import annotations

import argparse
import itertools
import os
import re
import select
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

TEXTS = ["a coffee machine", "a kettle", "a microwave", "a refrigerator", "a sink", "a toaster",
         "a dining table", "a coffee mug", "a dishwasher", "a stove", "a cabinet", "a bottle"]
QUESTIONS = ["Where is the kettle?", "Where is the coffee machine?", "Where is my mug?"]
SERIAL = itertools.count()
"""Numbers that make each text new: the server keeps recent text embeddings, which would hide
the encoder's time."""


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    """Resident memory of process `pid` now (MB; `field` VmHWM: its peak)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (all its threads)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentiles(seconds: list[float]) -> str:
    ms = np.asarray(seconds) * 1e3
    return f"p50 {np.percentile(ms, 50):7.1f} ms  p99 {np.percentile(ms, 99):7.1f} ms"


def build_map(work: Path) -> Path:
    out = work / "redkitchen.epg"
    if out.is_file():
        return out
    data = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    dataset = data / "7scenes-redkitchen"
    if not dataset.is_dir():
        sys.exit(f"bench_serve: {dataset} not found (set EPG_DATA or pass --map)")
    work.mkdir(parents=True, exist_ok=True)
    print(f"building {out} from {dataset} ...", flush=True)
    subprocess.run([sys.executable, "-m", "epg.cli.main", "build", str(dataset), "-o", str(out),
                    "--semantic", "conse", "--localization", "effnet-vlad", "--quiet"], check=True)
    return out


def image_files(graph_root: Path, count: int) -> list[bytes]:
    frames = sorted(graph_root.glob("frame-*.color.jpg")) or sorted(graph_root.rglob("*.jpg"))
    step = max(1, len(frames) // count)
    return [f.read_bytes() for f in frames[::step][:count]]


def start_server(map_path: Path, threads: int, timeout_s: float = 600.0,
                 flags: tuple[str, ...] = ()) -> tuple[subprocess.Popen[str], str]:
    """`epg serve MAP --port 0 FLAGS` and its URL, once it says it listens (maps loaded and
    warmed); killed and an exit when it has not within `timeout_s`."""
    command = [sys.executable, "-m", "epg.cli.main", "serve", str(map_path), "--port", "0",
               "--threads", str(threads), *flags]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    ready = process.stdout is not None and select.select([process.stdout], [], [], timeout_s)[0]
    line = process.stdout.readline() if ready and process.stdout else ""
    match = re.search(r"http://127\.0\.0\.1:\d+", line)
    if not match:
        process.kill()
        process.wait()
        sys.exit(f"bench_serve: the server did not start within {timeout_s:g} s: {line!r}")
    return process, match.group(0)


def stop_server(process: subprocess.Popen[str], timeout_s: float = 30.0) -> None:
    """SIGTERM, then SIGKILL when the server has not stopped within `timeout_s`."""
    process.terminate()
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def timed_requests(url: str, make: Callable[[httpx.Client, int], httpx.Response], count: int,
                   clients: int) -> tuple[list[float], int, float]:
    """Latencies of `count` requests from `clients` concurrent clients, errors, wall seconds."""
    latencies: list[float] = []
    errors = 0
    counter = itertools.count()

    def worker() -> None:
        nonlocal errors
        with httpx.Client(base_url=url, timeout=120) as client:
            while (i := next(counter)) < count:
                t0 = time.perf_counter()
                try:
                    ok = make(client, i).status_code == 200
                except httpx.HTTPError:
                    ok = False
                latencies.append(time.perf_counter() - t0)
                errors += not ok

    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        for future in [pool.submit(worker) for _ in range(clients)]:
            future.result()
    return latencies, errors, time.perf_counter() - start


def cold_cli(map_path: Path, args: list[str], runs: int) -> list[float]:
    seconds = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "epg.cli.main", "query", str(map_path), *args, "--json"],
                       check=True, stdout=subprocess.DEVNULL)
        seconds.append(time.perf_counter() - t0)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, help="map to serve (default: build RedKitchen into --work)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/epg-bench-serve"))
    parser.add_argument("--text", type=int, default=100, help="text queries per setting (100)")
    parser.add_argument("--image", type=int, default=40, help="image queries per setting (40)")
    parser.add_argument("--soak", type=int, default=1000, help="requests in the soak (1000)")
    parser.add_argument("--cold-runs", type=int, default=3, help="cold CLI runs per query kind (3)")
    parser.add_argument("--threads", type=int, default=1,
                        help="the server's --threads (1; 0: torch's default)")
    args = parser.parse_args()
    map_path = args.map or build_map(args.work)
    from epg.graph.storage import load_map

    graph = load_map(map_path)
    root = Path(graph.sequences[0]["root"])
    images = image_files(root, 24)
    nodes = len(graph)
    print(f"map {map_path}: {nodes} nodes, encoders "
          f"{ {m: e['name'] for m, e in graph.encoders.items()} }; {os.cpu_count()} CPUs")

    t0 = time.perf_counter()
    process, url = start_server(map_path, args.threads)
    print(f"server {url} (pid {process.pid}, --threads {args.threads}) ready in "
          f"{time.perf_counter() - t0:.1f} s (maps and encoders loaded, warmed)")

    def text(client: httpx.Client, i: int) -> httpx.Response:
        return client.post("/api/query", json={"text": f"{TEXTS[i % len(TEXTS)]} {next(SERIAL)}", "k": 5})

    def image(client: httpx.Client, i: int) -> httpx.Response:
        return client.post("/api/query", data={"k": "5"},
                           files={"image": ("q.jpg", images[i % len(images)], "image/jpeg")})

    def mixed(client: httpx.Client, i: int) -> httpx.Response:
        kind = i % 6
        if kind == 0:
            return image(client, i)
        if kind == 1:
            question = f"{QUESTIONS[i % len(QUESTIONS)]} {next(SERIAL)}"
            return client.post("/api/ask", json={"question": question})
        if kind == 2:
            p = graph.positions[i % nodes]
            return client.post("/api/navigate", json={"goal": f"{TEXTS[i % len(TEXTS)]} {next(SERIAL)}",
                                                      "from": {"x": p[0], "y": p[1], "z": p[2]}})
        if kind == 3:
            return client.get(f"/api/maps/{map_path.stem}/nodes/{i % nodes}/image", params={"size": 160})
        if kind == 4:
            return client.get(f"/api/maps/{map_path.stem}/nodes")
        return text(client, i)

    try:
        timed_requests(url, mixed, 24, 4)  # warm-up: every endpoint once or more
        rows = []
        for name, make, count in (("text", text, args.text), ("image", image, args.image)):
            for clients in (1, 16):
                cpu0 = cpu_seconds(process.pid)
                lat, errors, wall = timed_requests(url, make, count, clients)
                cpu_ms = 1e3 * (cpu_seconds(process.pid) - cpu0) / count
                plural = "s" if clients > 1 else " "
                rows.append(f"  {name:<5} {clients:>2} client{plural}  {percentiles(lat)}  "
                            f"{count / wall:6.1f} req/s  server CPU {cpu_ms:5.1f} ms/req  errors {errors}")
        cold_text = cold_cli(map_path, [TEXTS[0]], args.cold_runs)
        query_image = args.work / "query.jpg"
        args.work.mkdir(parents=True, exist_ok=True)
        query_image.write_bytes(images[0])
        cold_image = cold_cli(map_path, ["--image", str(query_image)], args.cold_runs)
        print("warm server (POST /api/query):")
        print("\n".join(rows))
        print(f"cold CLI baseline (`epg query` subprocess, {args.cold_runs} runs each):")
        print(f"  text              median {np.median(cold_text):6.2f} s")
        print(f"  image             median {np.median(cold_image):6.2f} s")

        before = rss_mb(process.pid)
        lat, errors, wall = timed_requests(url, mixed, args.soak, 16)
        after = rss_mb(process.pid)
        print(f"soak: {args.soak} mixed requests from 16 clients in {wall:.1f} s "
              f"({args.soak / wall:.1f} req/s), {percentiles(lat)}, errors {errors}")
        print(f"server RSS: {before:.0f} MB before, {after:.0f} MB after ({after - before:+.0f} MB)")
        if errors:
            sys.exit(1)
    finally:
        stop_server(process)


if __name__ == "__main__":
    main()
