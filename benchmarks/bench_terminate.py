"""SIGTERM during `epg build`'s encoding: seconds from the signal to the process's exit.

    python benchmarks/bench_terminate.py [DATASET] [--repeats 4] [--after 1.0] [--baseline-src DIR]
                                         [-- BUILD FLAGS...]

Starts `epg build DATASET -o OUT` (default 7-Scenes RedKitchen from $EPG_DATA, default encoders),
waits until it prints "encoding nodes", waits `--after` seconds more, sends SIGTERM and times
the exit. Prints each run's seconds, exit status and last line ("interrupted": the command
unwound; "terminated": the watcher ended it), then the median, beside the same runs of
`--baseline-src` (e.g. ../main/src) when given, and the load average before and after: the
figure is a wall time, and on a loaded machine the process waits for the CPU like any other.
Target (docs/design.md section 22): about a second.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("EPG_DATA", REPO.parent / "shared" / "data"))
READY = b"encoding nodes"


def one_run(src: Path, dataset: Path, flags: list[str], after: float, out: Path) -> tuple[float, int, str]:
    """(seconds from SIGTERM to exit, exit status, last stderr line) of one killed build."""
    env = dict(os.environ, PYTHONPATH=str(src))
    command = [sys.executable, "-m", "epg", "build", str(dataset), "-o", str(out), *flags]
    child = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env)
    assert child.stderr is not None
    os.set_blocking(child.stderr.fileno(), False)
    seen = b""
    deadline = time.monotonic() + 600
    while READY not in seen and child.poll() is None and time.monotonic() < deadline:
        seen += child.stderr.read(65536) or b""
        time.sleep(0.01)
    time.sleep(after)
    sent = time.monotonic()
    child.send_signal(signal.SIGTERM)
    status = child.wait()
    seconds = time.monotonic() - sent
    os.set_blocking(child.stderr.fileno(), True)
    tail = (seen + child.stderr.read()).decode(errors="replace").replace("\r", "\n").strip().splitlines()
    return seconds, status, tail[-1] if tail else ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", nargs="?", type=Path, default=DATA / "7scenes-redkitchen")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--after", type=float, default=1.0, help="seconds into encoding to send SIGTERM")
    parser.add_argument("--baseline-src", type=Path, help="another source tree to time the same way")
    parser.add_argument("flags", nargs="*", help="more `epg build` flags (after --)")
    args = parser.parse_args()
    trees = [("this tree", REPO / "src")] + ([("baseline", args.baseline_src)] if args.baseline_src else [])
    print(f"load average before: {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as folder:
        for name, src in trees:
            runs = [one_run(src, args.dataset, args.flags, args.after, Path(folder) / "m.epg")
                    for _ in range(args.repeats)]
            for seconds, status, last in runs:
                print(f"{name}: {seconds:.2f} s, exit {status}, {last!r}")
            print(f"{name}: median {statistics.median(r[0] for r in runs):.2f} s, "
                  f"max {max(r[0] for r in runs):.2f} s over {len(runs)} runs")
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
