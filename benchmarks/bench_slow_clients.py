"""Normal requests beside slow clients, against the idle server in the same run.

    python benchmarks/bench_slow_clients.py [--map rk.epg] [--slow 300] [--requests 60]

Without --map, builds the 7-Scenes RedKitchen map (EPG_DATA) with the weight-free colour
histogram into --work once. Starts the real server (`epg serve MAP --port 0`, a subprocess on
127.0.0.1), then times `--requests` normal requests (image queries and map lists, one client
on 127.0.0.1):

- idle: nothing else connected;
- beside `--slow` slow connections from 30 other loopback addresses (127.0.0.10 ...): a third
  send nothing, a third stop mid-headers, a third send headers and stop mid-body;

and reports p50/p99/max latency and errors of each, how many slow connections the server had
dropped when the normal requests ended, and after the server's header/body deadlines
(`--wait`, default 15 s). Every socket is closed at the end; the server is stopped by pid.
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from bench_serve import start_server

PARTIAL_HEADERS = b"GET /api/maps HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: "
PARTIAL_BODY = (b"POST /api/query HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: 100000\r\n\r\n{\"text\": \"")


def build_map(work: Path) -> Path:
    out = work / "redkitchen-histogram.epg"
    if out.is_file():
        return out
    data = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    dataset = data / "7scenes-redkitchen"
    if not dataset.is_dir():
        sys.exit(f"bench_slow_clients: {dataset} not found (set EPG_DATA or pass --map)")
    work.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "epg.cli.main", "build", str(dataset), "-o", str(out),
                    "--semantic", "none", "--localization", "color-histogram", "--quiet"], check=True)
    return out


def normal_requests(url: str, image: bytes, count: int) -> tuple[list[float], int]:
    seconds, errors = [], 0
    with httpx.Client(base_url=url, timeout=60) as client:
        for i in range(count):
            start = time.perf_counter()
            try:
                if i % 2:
                    reply = client.get("/api/maps")
                else:
                    reply = client.post("/api/query", data={"k": "3"}, files={"image": ("q.jpg", image)})
                errors += reply.status_code != 200
            except httpx.HTTPError:
                errors += 1
            seconds.append(time.perf_counter() - start)
    return seconds, errors


def slow_connections(port: int, count: int) -> list[socket.socket]:
    sockets = []
    for i in range(count):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.bind((f"127.0.0.{10 + i % 30}", 0))
        sock.settimeout(10)
        try:
            sock.connect(("127.0.0.1", port))
            payload = (b"", PARTIAL_HEADERS, PARTIAL_BODY)[i % 3]
            if payload:
                sock.sendall(payload)
        except OSError:
            sock.close()
            continue
        sockets.append(sock)
    return sockets


def dropped(sockets: list[socket.socket], closed: set[socket.socket], wait_s: float) -> int:
    """Count of `sockets` the server has closed, reading for up to `wait_s`."""
    deadline = time.monotonic() + wait_s
    while True:
        open_ = [s for s in sockets if s not in closed]
        remaining = deadline - time.monotonic()
        if not open_ or remaining <= 0:
            return len(closed)
        ready, _, _ = select.select(open_, [], [], min(remaining, 0.5))
        for sock in ready:
            try:
                data = sock.recv(65536)
            except OSError:
                data = b""
            if not data:
                closed.add(sock)


def figures(name: str, seconds: list[float], errors: int) -> str:
    ms = np.asarray(seconds) * 1e3
    return (f"{name:<28} p50 {np.percentile(ms, 50):7.1f} ms  p99 {np.percentile(ms, 99):7.1f} ms  "
            f"max {ms.max():7.1f} ms  errors {errors}/{len(seconds)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, help="map to serve (default: build RedKitchen into --work)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/epg-bench-slow"))
    parser.add_argument("--slow", type=int, default=300, help="slow connections (300)")
    parser.add_argument("--requests", type=int, default=60, help="normal requests per run (60)")
    parser.add_argument("--wait", type=float, default=15.0, help="seconds to wait for the drops (15)")
    args = parser.parse_args()
    map_path = args.map or build_map(args.work)
    from epg.graph.storage import load_map

    graph = load_map(map_path)
    image = (Path(graph.sequences[0]["root"]) / graph.frame_paths[0]).read_bytes()
    process, url = start_server(map_path, threads=1)
    sockets: list[socket.socket] = []
    try:
        port = int(url.rsplit(":", 1)[1])
        normal_requests(url, image, 6)
        idle, idle_errors = normal_requests(url, image, args.requests)
        print(figures("idle", idle, idle_errors))
        opened = time.monotonic()
        sockets = slow_connections(port, args.slow)
        busy, busy_errors = normal_requests(url, image, args.requests)
        print(figures(f"beside {len(sockets)} slow connections", busy, busy_errors))
        closed: set[socket.socket] = set()
        print(f"slow connections dropped by the server: {dropped(sockets, closed, 0.2)} when the normal "
              f"requests ended ({time.monotonic() - opened:.1f} s after opening), "
              f"{dropped(sockets, closed, args.wait)} of {len(sockets)} after "
              f"{time.monotonic() - opened:.1f} s")
    finally:
        for sock in sockets:
            sock.close()
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()


if __name__ == "__main__":
    main()
