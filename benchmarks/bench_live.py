"""Live maps: a generated world's walk replayed into `epg serve --live-dir` as a live robot.

    python benchmarks/bench_live.py [--work DIR] [--frames 900] [--soak-loops 40]

In one run, with the offline encoders (`conse` + `effnet-vlad`, its vocabulary and PCA
fitted once on the walk with `epg fit-vocab`), against a real server (ServerThread, 127.0.0.1):

- the walk (30 Hz) replayed at 1x, 2x and as fast as the server accepts (`stream_dataset`, what
  `epg live` runs): frames/s accepted, nodes/s encoded, node-visible latency (visit end to
  searchable) p50/p95, the largest ingest lag;
- text queries (POST /api/query) p50/p99 during the 1x replay beside the same queries on the
  idle map afterwards (the baseline);
- journal bytes per node and per frame, fsync count and mean cost;
- memory: a 20-minute-equivalent replay (the walk looped `--soak-loops` times with its stamps
  shifted, in-process `LiveMap`, the weight-free `color-histogram` encoder so that it runs in
  about a minute) and the process's resident memory sampled along it (flat expected).
"""

from __future__ import annotations

import argparse
import itertools
import os
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from epg.data.detect import open_sequence
from epg.mapping import vocab as vocab_fit
from epg.serve.client import stream_dataset
from epg.serve.server import ServerThread
from epg.serve.service import MapService
from epg.tasks.live import LiveBusyError, LiveFrame, create_live_map
from epg.world.generate import generate_world

TEXTS = ["a chair", "a sofa", "a lamp", "a plant", "a table", "a bed", "a bookshelf", "a door"]
SERIAL = itertools.count()


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def percentiles(values: list[float]) -> str:
    if not values:
        return "n/a"
    a = np.asarray(values) * 1000
    return f"p50 {np.percentile(a, 50):.0f} ms, p99 {np.percentile(a, 99):.0f} ms (n={len(a)})"


def text_queries(url: str, name: str, stop: threading.Event, out: list[float], limit: int = 400) -> None:
    with httpx.Client(base_url=url, timeout=60) as client:
        while not stop.is_set() and len(out) < limit:
            start = time.perf_counter()
            text = f"{TEXTS[len(out) % len(TEXTS)]} {next(SERIAL)}"
            reply = client.post("/api/query", json={"map": name, "text": text, "k": 5})
            if reply.status_code == 200:
                out.append(time.perf_counter() - start)
            time.sleep(0.2)


def prepare(work: Path, frames: int) -> tuple[Path, Path]:
    world = work / "world"
    if not (world / "world.json").is_file():
        t0 = time.perf_counter()
        generate_world(world, seed=3, rooms=3, frames=frames)
        print(f"generated the world ({frames} frames per walk, 640x480) in "
              f"{time.perf_counter() - t0:.0f} s")
    vocab = work / "vocab.safetensors"
    if not vocab.is_file():
        t0 = time.perf_counter()
        vocab_fit.main([world / "walk1"], vocab, "effnet-vlad", images=200)
        print(f"fitted the effnet-vlad vocabulary and PCA in {time.perf_counter() - t0:.0f} s")
    return world / "walk1", vocab


def replay(server: ServerThread, service: MapService, walk: Path, vocab: Path, name: str, rate: float,
           queries: list[float] | None = None) -> None:
    stop = threading.Event()
    worker = None
    if queries is not None:
        worker = threading.Thread(target=text_queries, args=(server.url, name, stop, queries))
    started = threading.Event()

    def on_batch(sent: int, answer: dict) -> None:
        if worker is not None and not started.is_set() and answer["live"]["nodes"] >= 3:
            started.set()
            worker.start()

    report = stream_dataset(walk, server.url, name, "conse", "effnet-vlad", vocab, rate=rate,
                            on_batch=on_batch)
    stop.set()
    if worker is not None and started.is_set():
        worker.join()
    live = service.maps[name].live
    assert live is not None
    status = live.status()
    journal = live.journal
    label = f"{rate:g}x" if rate else "as fast as accepted"
    print(f"{label:>20}: {report.frames / report.seconds:6.1f} frames/s accepted ({report.frames} frames in "
          f"{report.seconds:.1f} s), {live.encoded / report.seconds:5.2f} nodes/s encoded "
          f"({live.encode_seconds / max(live.encoded, 1) * 1000:.0f} ms/node), node-visible p50 "
          f"{status['visible_p50_s']} s p95 {status['visible_p95_s']} s, "
          f"largest lag {report.max_lag_s:.2f} s; "
          f"journal {journal.size / max(status['nodes'], 1) / 1e3:.1f} kB/node, "
          f"{journal.size / report.frames / 1e3:.2f} kB/frame; fsync {journal.sync_count}x, mean "
          f"{journal.sync_seconds / max(journal.sync_count, 1) * 1000:.2f} ms")


def soak(work: Path, walk: Path, loops: int) -> None:
    sequence = open_sequence(walk, "auto")
    frames = list(sequence.frames())
    period = frames[-1].timestamp - frames[0].timestamp + 1 / 30
    folder = Path(tempfile.mkdtemp(dir=work))
    live = create_live_map(folder, "soak", semantic="none", localization="color-histogram")
    images = {f.index: (f.image_path.read_bytes(), f) for f in frames}
    samples = []
    t0 = time.perf_counter()
    for loop in range(loops):
        batch = [LiveFrame(data, f.pose, f.timestamp + loop * period, intrinsics=f.intrinsics)
                 for data, f in images.values()]
        for a in range(0, len(batch), 30):
            while True:
                try:
                    live.add_many(batch[a:a + 30])
                    break
                except LiveBusyError as busy:
                    time.sleep(busy.retry_after_s)
        if loop % max(loops // 8, 1) == 0 or loop == loops - 1:
            live.wait_encoded()
            samples.append((loop + 1, len(live.graph), rss_mb(), live.journal.size / 1e6))
            print(f"  loop {loop + 1:3d}: {samples[-1][1]:4d} nodes, RSS {samples[-1][2]:6.0f} MB, journal "
                  f"{samples[-1][3]:6.1f} MB, {time.perf_counter() - t0:.0f} s", flush=True)
    seconds = time.perf_counter() - t0
    total = loops * len(frames)
    print(f"soak: {total} frames ({total / 30 / 60:.1f} min at 30 Hz) in {seconds:.0f} s "
          f"({total / seconds:.0f} frames/s accepted, batches of 30); RSS {samples[0][2]:.0f} -> "
          f"{samples[-1][2]:.0f} MB")
    t1 = time.perf_counter()
    live.close()
    print(f"  compaction of {total} journalled frames: {time.perf_counter() - t1:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "epg-bench-live")
    parser.add_argument("--frames", type=int, default=900)
    parser.add_argument("--soak-loops", type=int, default=40)
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    walk, vocab = prepare(args.work, args.frames)
    live_dir = Path(tempfile.mkdtemp(dir=args.work))
    service = MapService({}, live_dir=live_dir, warm=False)
    print(f"cores {os.cpu_count()}; walk {walk} ({args.frames} frames, 30 Hz); encoders conse + effnet-vlad")
    with ServerThread(service) as server:
        during: list[float] = []
        replay(server, service, walk, vocab, "at1x", 1.0, during)
        replay(server, service, walk, vocab, "at2x", 2.0)
        replay(server, service, walk, vocab, "fast", 0.0)
        idle: list[float] = []
        stop = threading.Event()
        threading.Timer(20.0, stop.set).start()
        text_queries(server.url, "at1x", stop, idle, limit=len(during) or 40)
        print(f"text query during the 1x ingest: {percentiles(during)}; "
              f"idle map (baseline): {percentiles(idle)}")
    t0 = time.perf_counter()
    service.close()
    print(f"clean shutdown (3 maps compacted, profile and verdict calibrated): "
          f"{time.perf_counter() - t0:.1f} s")
    soak(args.work, walk, args.soak_loops)


if __name__ == "__main__":
    main()
