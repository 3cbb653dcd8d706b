"""A real multi-process Ray cluster on this machine for tests: `ray start --head` and
`ray start --address` workers in a temp dir of the test's own, stopped by killing exactly the
processes of that temp dir (never `ray stop`, which stops every Ray on the machine)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import epg

RAY = str(Path(sys.executable).with_name("ray"))
SRC = str(Path(epg.__file__).resolve().parents[1])
START_TIMEOUT_S = 90
OBJECT_STORE_BYTES = 100_000_000


def cluster_env() -> dict[str, str]:
    """This environment with epg's sources first on the path (as on nodes with epg installed)."""
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    env["PYTHONPATH"] = os.pathsep.join([SRC, *filter(None, [env.get("PYTHONPATH")])])
    return env


class RayCluster:
    """A head and `workers` worker nodes of `cpus` CPUs each; `address` is the head's GCS."""

    def __init__(self, temp_dir: Path, workers: int = 1, cpus: int = 1) -> None:
        self.temp_dir = temp_dir.resolve()
        self.temp_dir.mkdir(parents=True, exist_ok=True)
        self.address = ""
        try:
            head = self._ray("start", "--head", "--port", "0", "--num-cpus", str(cpus),
                             "--temp-dir", str(self.temp_dir), "--include-dashboard=false")
            found = re.search(r"ray start --address='([^']+)'", head)
            if found is None:
                raise RuntimeError(f"no head address in 'ray start' output:\n{head}")
            self.address = found.group(1)
            for _ in range(workers):
                self._ray("start", "--address", self.address, "--num-cpus", str(cpus))
        except BaseException:
            self.stop()
            raise

    def _ray(self, *args: str) -> str:
        done = subprocess.run([RAY, *args, "--node-ip-address", "127.0.0.1", "--disable-usage-stats",
                               "--object-store-memory", str(OBJECT_STORE_BYTES)],
                              env=cluster_env(), capture_output=True, text=True,
                              timeout=START_TIMEOUT_S, check=False)
        if done.returncode:
            raise RuntimeError(f"ray {args[0]} failed:\n{done.stdout}\n{done.stderr}")
        return done.stdout + done.stderr

    def raylets(self) -> list[int]:
        """Pids of this cluster's own processes (their command lines name its temp dir)."""
        return [pid for pid, cmd in processes() if str(self.temp_dir) in cmd]

    def workers(self, title: str = "") -> list[int]:
        """Pids of the worker processes the cluster's raylets started whose title has `title`."""
        own = set(self.raylets())
        return [pid for pid, cmd in processes() if parent(pid) in own and title in cmd]

    def stop(self) -> None:
        """Kill this cluster's processes (workers first), waiting at most 10 s for them to go."""
        for pid in [*self.workers(), *self.raylets()]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while self.raylets() and time.monotonic() < deadline:
            time.sleep(0.1)


def processes() -> Iterator[tuple[int, str]]:
    """(pid, command line) of every process this user may read."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                yield int(entry.name), (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue


def parent(pid: int) -> int:
    """The parent pid of `pid` (0 once it is gone)."""
    try:
        return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return 0
