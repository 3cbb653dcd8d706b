"""`epg ros2` on a loopback Cyclone DDS bus: a robot's 640x480 colour + depth at 30 Hz.

    python benchmarks/bench_ros2.py [--minutes 10] [--dataset DIR] [--semantic conse]

A publisher process (`epg ros2 replay`, looped with shifted stamps for as long as
asked) sends the 7-Scenes RedKitchen frames (640x480 rgb8 + 16UC1 depth, tf, CameraInfo) at
30 Hz; the participant runs in this process into a live map (`--live-dir`, the offline
encoders `conse` + `color-histogram`), and a second node of this process asks a question on
/epg/query every half second. Figures:

- node-visible latency: visit end to searchable (the live map's own p50/p95) and bus to map
  (a colour image taken off the bus to the map's acknowledgement, p50/p95); their p95 sum
  bounds the end-to-end p95 (target <= 1 s);
- the share of frames dropped (and why), and images DDS reports lost in transport;
- CPU (share of one core) and resident memory of this process, sampled every 10 s (flat);
- warm /epg/query -> /epg/status and -> /epg/goal, p50/p95, measured at the asking node
  (target p95 <= 100 ms), beside the same question answered by a direct call (the baseline).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_live import rss_mb

from epg.ros2 import messages as m
from epg.ros2.bus import Bus, loopback_config, take
from epg.ros2.participant import Participant, Ros2Config
from epg.ros2.qos import default_qos

QUESTIONS = ["a kettle", "a sink", "a refrigerator", "a coffee machine", "a window", "a chair", "a cupboard",
             "a kitchen", "a shelf", "a table", "a microwave", "a door", "a computer", "a bottle"]


def cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def percentiles(values: list[float]) -> str:
    if not values:
        return "n/a"
    a = np.asarray(values) * 1e3
    return f"p50 {np.percentile(a, 50):.0f} ms, p95 {np.percentile(a, 95):.0f} ms (n={len(a)})"


def publisher(dataset: Path, domain: int, hz: float, minutes: float, frames: int) -> subprocess.Popen[str]:
    """One publisher process: the first `frames` frames decoded up front, looped at `hz` with
    shifted stamps for `minutes`."""
    loops = max(1, math.ceil(minutes * 60 * hz / frames))
    cmd = [
        sys.executable,
        "-m",
        "epg.cli.main",
        "ros2",
        "replay",
        str(dataset),
        "--domain",
        str(domain),
        "--hz",
        str(hz),
        "--frames",
        f"0:{frames}",
        "--loops",
        str(loops),
        "--preload",
        "--wait",
        "60",
    ]
    return subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True, env=os.environ.copy()
    )


class Asker:
    """A node asking questions and timing the status and goal that come back."""

    def __init__(self, domain: int) -> None:
        self.bus = Bus(domain)
        self.ask = self.bus.writer("/epg/query", m.String, default_qos())
        self.status = self.bus.reader("/epg/status", m.String, default_qos())
        self.goal = self.bus.reader("/epg/goal", m.PoseStamped, default_qos())
        self.to_status: list[float] = []
        self.to_goal: list[float] = []
        self.found = 0

    def once(self, text: str, timeout_s: float = 5.0) -> None:
        take(self.status, m.String, 64)
        take(self.goal, m.PoseStamped, 64)
        start = time.perf_counter()
        self.ask.write(m.String(text))
        status = None
        goal_at = None
        deadline = start + timeout_s
        while time.perf_counter() < deadline:
            got, _ = take(self.status, m.String, 4)
            if got and status is None:
                status = json.loads(got[-1].data)
                self.to_status.append(time.perf_counter() - start)
            if take(self.goal, m.PoseStamped, 4)[0] and goal_at is None:
                goal_at = time.perf_counter() - start
            if status is not None and (goal_at is not None or not status.get("found")):
                break
            time.sleep(0.0005)
        if status is not None and status.get("found") and goal_at is not None:
            self.found += 1
            self.to_goal.append(goal_at)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument(
        "--dataset",
        type=Path,
        default=Path(os.environ.get("EPG_DATA", "../shared/data")) / "7scenes-redkitchen",
    )
    p.add_argument("--frames", type=int, default=150, help="the first N frames, looped (150: 5 s)")
    p.add_argument("--hz", type=float, default=30.0)
    p.add_argument("--semantic", default="conse")
    p.add_argument("--localization", default="color-histogram")
    p.add_argument("--work", type=Path, default=None)
    a = p.parse_args()
    os.environ.setdefault("CYCLONEDDS_URI", loopback_config())
    domain = 100 + os.getpid() % 100
    work = a.work or Path(tempfile.mkdtemp(prefix="bench_ros2_"))
    work.mkdir(parents=True, exist_ok=True)
    from epg.data.detect import detect_format, open_sequence

    up = [float(v) for v in open_sequence(a.dataset, detect_format(a.dataset)).up]
    config = Ros2Config(
        "robot",
        live_dir=work,
        domain=domain,
        create={"semantic": a.semantic, "localization": a.localization, "up": up},
    )
    participant = Participant(config, lambda s: print(s, file=sys.stderr, flush=True))
    sender = publisher(a.dataset, domain, a.hz, a.minutes, a.frames)
    participant.choose()
    until = time.monotonic() + a.minutes * 60
    stop = threading.Event()
    runner = threading.Thread(target=participant.run, args=(stop, 30.0), daemon=True)
    runner.start()
    asker = Asker(domain)
    samples: list[tuple[float, float, float, int]] = []
    t0, c0 = time.monotonic(), cpu_s()
    last_t, last_c, next_sample = t0, c0, t0 + 10.0
    questions: Any = None
    load = os.getloadavg()
    try:
        while time.monotonic() < until:
            if questions is None and participant.status().get("nodes", 0) >= 5:
                holds = [participant.sink.navigate(q, [0.0, 0.0, 0.0], None).get("found") for q in QUESTIONS]
                found = [q for q, yes in zip(QUESTIONS, holds) if yes]
                print(f"questions the map holds now: {found}", file=sys.stderr, flush=True)
                questions = itertools.cycle(found[:3] + [q for q in QUESTIONS if q not in found][:3])
            if questions is not None:
                asker.once(next(questions))
            now = time.monotonic()
            if now >= next_sample:
                c = cpu_s()
                samples.append((now - t0, (c - last_c) / (now - last_t), rss_mb(), participant.counters.fed))
                print(
                    f"t {now - t0:5.0f} s  cpu {samples[-1][1] * 100:5.1f} %  rss {samples[-1][2]:7.1f} MB  "
                    f"fed {samples[-1][3]}",
                    file=sys.stderr,
                    flush=True,
                )
                last_t, last_c, next_sample = now, c, next_sample + 10.0
            time.sleep(0.5)
        time.sleep(2.0)
    finally:
        stop.set()
        runner.join(timeout=60)
        sender.kill()
        sender.wait()
    report(participant, asker, samples, a)
    print(f"machine load average (1, 5, 15 min) at the start {load}, at the end {os.getloadavg()} "
          f"on {os.cpu_count()} cores")
    baseline = [_direct(participant, q) for q in QUESTIONS * 3]
    print(f"baseline: the same question by a direct call (no bus): {percentiles(baseline)}")
    participant.close()
    asker.bus.close()


def _direct(participant: Participant, text: str) -> float:
    start = time.perf_counter()
    pose = participant.latest_pose
    participant.sink.navigate(text, [0.0, 0.0, 0.0] if pose is None else pose[:3, 3].tolist(), None)
    return time.perf_counter() - start


def report(
    participant: Participant, asker: Asker, samples: list[tuple[float, float, float, int]], a: Any
) -> None:
    c = participant.counters
    live = participant.status()
    dropped = participant.drops.to_json()
    print(
        f"\n{a.minutes:g} min of {a.hz:g} Hz 640x480 colour + depth from {a.dataset.name}; encoders "
        f"{a.semantic} + {a.localization}"
    )
    print(
        f"frames: {c.received} received, {c.fed} fed, {live.get('nodes')} nodes; dropped {dropped}; "
        f"backlog drops {c.backlog_dropped}; lost in transport {participant.lost()}"
    )
    share = 1.0 - c.fed / c.received if c.received else float("nan")
    print(f"share of frames dropped: {share * 100:.2f} %")
    print(
        f"visit end -> searchable (live map): p50 {live.get('visible_p50_s')} s, "
        f"p95 {live.get('visible_p95_s')} s"
    )
    print(f"bus -> map (take to acknowledgement): {percentiles(list(participant.feed_delays))}")
    print(f"/epg/query -> /epg/status: {percentiles(asker.to_status)}")
    print(f"/epg/query -> /epg/goal ({asker.found} found): {percentiles(asker.to_goal)}")
    print(f"participant: query taken -> answered: {percentiles(list(participant.answer_times))}")
    if samples:
        rss = np.asarray([s[2] for s in samples])
        cpu = np.asarray([s[1] for s in samples])
        print(
            f"CPU (share of one core) mean {cpu.mean() * 100:.0f} %, max {cpu.max() * 100:.0f} %; RSS first "
            f"{rss[0]:.0f} MB, after 1 min {rss[min(5, len(rss) - 1)]:.0f} MB, last {rss[-1]:.0f} MB, "
            f"max {rss.max():.0f} MB"
        )


if __name__ == "__main__":
    main()
