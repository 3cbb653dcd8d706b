"""`epg build --ray ADDRESS` on an existing multi-process Ray cluster (a head and a worker node
started by `ray start`): the map equals the local build, and an encoder actor killed mid-build
is restarted by Ray with no frame lost or duplicated."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from raycluster import RayCluster, cluster_env

from epg.cli.main import main
from epg.errors import EpgError
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping.distributed import check_batch_frames

ENCODERS = ("--semantic", "none", "--localization", "effnet-vlad", "--batch-size", "2",
            "--frames", "0:240")
ACTOR = "MapBatches(_EncoderActor)"
BUILD_TIMEOUT_S = 420


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RayCluster]:
    pytest.importorskip("ray")
    pytest.importorskip("ray.data")
    started = RayCluster(tmp_path_factory.mktemp("ray"), workers=1, cpus=1)
    try:
        yield started
    finally:
        started.stop()


@pytest.fixture(scope="module")
def encoders(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, ...]:
    """The offline effnet encoder with a vocabulary fitted once (no build fits its own)."""
    vocab = tmp_path_factory.mktemp("vocab") / "vocab.safetensors"
    assert main(["fit-vocab", str(small_world / "walk1"), "-o", str(vocab), "--images", "60",
                 "--quiet"]) == 0
    return (*ENCODERS, "--vocab", str(vocab))


@pytest.fixture(scope="module")
def local_map(small_world: Path, encoders: tuple[str, ...],
              tmp_path_factory: pytest.TempPathFactory) -> EmbeddingPoseGraph:
    out = tmp_path_factory.mktemp("local") / "local.epg"
    assert main(["build", str(small_world / "walk1"), "-o", str(out), "--quiet", *encoders]) == 0
    return load_map(out)


def ray_build(dataset: Path, out: Path, address: str, cwd: Path, encoders: tuple[str, ...]
              ) -> subprocess.Popen[str]:
    """`epg build --ray ADDRESS` in a process of its own: a driver that joins the cluster."""
    return subprocess.Popen([sys.executable, "-m", "epg", "build", str(dataset), "-o", str(out),
                             "--ray", address, "--ray-workers", "2", *encoders],
                            env=cluster_env(), cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def finish(build: subprocess.Popen[str]) -> str:
    try:
        output, _ = build.communicate(timeout=BUILD_TIMEOUT_S)
    finally:
        build.kill()
    assert build.returncode == 0, output
    return output


def assert_same_map(local: EmbeddingPoseGraph, remote: EmbeddingPoseGraph) -> None:
    """The same nodes (keys, frames, poses) and embeddings within fp16 and kernel tolerance."""
    assert len(remote) == len(local) > 8
    np.testing.assert_array_equal(remote.keys, local.keys)
    np.testing.assert_array_equal(remote.sequence, local.sequence)
    np.testing.assert_array_equal(remote.frame_index, local.frame_index)
    np.testing.assert_allclose(remote.poses, local.poses)
    np.testing.assert_allclose(remote.embedding("localization").astype(np.float32),
                               local.embedding("localization").astype(np.float32), atol=2e-3)


@pytest.mark.slow
class TestClusterBuild:
    def test_killed_worker_is_retried_and_the_map_equals_the_local_build(
            self, cluster: RayCluster, small_world: Path, encoders: tuple[str, ...],
            local_map: EmbeddingPoseGraph, tmp_path: Path) -> None:
        """`epg build walk1 --ray ADDRESS` (a relative path, read on the nodes from the
        driver's folder); SIGKILL an encoder actor while it encodes a batch: Ray restarts it
        and reruns the batch; the driver's frame-id check and the map show nothing lost or
        twice, and the map is the local build's."""
        out = tmp_path / "ray.epg"
        build = ray_build(Path("walk1"), out, cluster.address, small_world, encoders)
        seen: set[int] = set()
        killed: list[int] = []

        def watch() -> None:
            deadline = time.monotonic() + BUILD_TIMEOUT_S
            while build.poll() is None and time.monotonic() < deadline:
                seen.update(cluster.workers(ACTOR))
                busy = cluster.workers(f"{ACTOR}).submit")
                if busy and not killed:
                    os.kill(busy[0], signal.SIGKILL)
                    killed.append(busy[0])
                time.sleep(0.05)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        finish(build)
        watcher.join(timeout=10)
        assert killed, "no encoder actor was seen encoding"
        assert len(seen - set(killed)) >= 2, "the killed actor was not restarted"
        assert_same_map(local_map, load_map(out))


class TestBatchFrames:
    FRAMES = ((0, 3), (0, 5), (1, 2), (1, 9), (1, 11))

    def test_accepts_the_plan_rows(self) -> None:
        check_batch_frames(2, np.array([[1, 11]]), self.FRAMES, 2, seen=False)

    def test_refuses_a_batch_twice(self) -> None:
        with pytest.raises(EpgError, match="batch 1 twice"):
            check_batch_frames(1, np.array([[1, 2], [1, 9]]), self.FRAMES, 2, seen=True)

    @pytest.mark.parametrize("got", [[[1, 2]], [[1, 9], [1, 2]], [[1, 2], [1, 9], [1, 11]]])
    def test_refuses_lost_or_swapped_frames(self, got: list[list[int]]) -> None:
        with pytest.raises(EpgError, match="other frames for batch 1"):
            check_batch_frames(1, np.array(got), self.FRAMES, 2, seen=False)

