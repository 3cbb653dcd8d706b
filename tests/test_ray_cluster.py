"""`epg build --ray ADDRESS` on an existing multi-process Ray cluster (a head and a worker node
started by `ray start`): the map equals the local build, and an encoder actor killed mid-build
is restarted by Ray with no frame lost or duplicated."""

from __future__ import annotations

import json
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
from moved import moved_session, yaw_move
from raycluster import RayCluster, cluster_env

from epg.cli.main import main
from epg.errors import EpgError
from epg.geometry.poses import pose_errors, transform_poses
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping.distributed import check_batch_frames

ENCODERS = ("--semantic", "none", "--localization", "effnet-vlad", "--batch-size", "2",
            "--frames", "0:240")
FLEET_ENCODERS = ("--semantic", "none", "--localization", "color-histogram", "--scene-cloud")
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


def fleet(sessions: list[Path], out: Path, address: str, *extra: str) -> subprocess.CompletedProcess[str]:
    """`epg fleet SESSION... --ray ADDRESS` in a driver process of its own."""
    return subprocess.run([sys.executable, "-m", "epg", "fleet", *map(str, sessions), "-o", str(out),
                           "--ray", address, *FLEET_ENCODERS, "--json", "-q", *extra],
                          env=cluster_env(), capture_output=True, text=True, timeout=BUILD_TIMEOUT_S,
                          check=False)


def transform_error(found: np.ndarray, moved_by: np.ndarray) -> tuple[float, float]:
    """Worst position (metres, over a 6 m box) and angle (degrees) error of `found` as the
    inverse of `moved_by`."""
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = [[x, y, 1.4] for x in (-3, 3) for y in (-3, 3)]
    dxyz, dang = pose_errors(transform_poses(found @ moved_by, poses), poses)
    return float(dxyz.max()), float(dang.max())


@pytest.mark.slow
class TestFleet:
    def test_sessions_built_on_the_cluster_merge_in_the_first_ones_frame(
            self, cluster: RayCluster, small_world: Path, second_world: Path, tmp_path: Path) -> None:
        """A reference walk, the other walk of the place recorded in another frame, and a walk
        of another place, with scene clouds from their depth: built in parallel on the
        cluster; the second is put back in the first's frame (verified by ICP), the stranger is
        left out and said so; --require-all refuses it."""
        move = yaw_move(2.0, 12.0, -3.0)
        sessions = [small_world / "walk1", moved_session(small_world / "walk2", tmp_path / "robot2", move),
                    moved_session(second_world / "walk1", tmp_path / "stranger", yaw_move(1.0, 5.0, 5.0))]
        out = tmp_path / "fleet.epg"
        done = fleet(sessions, out, cluster.address)
        assert done.returncode == 0, done.stderr
        record = json.loads(done.stdout)["sessions"]
        assert [s["state"] for s in record] == ["reference", "merged", "left out"]
        assert "left out 02-stranger" in done.stderr and "cannot align" in record[2]["reason"]
        dxyz, dang = transform_error(np.array(record[1]["transform"]), move)
        assert dxyz < 0.1 and dang < 1.0, (dxyz, dang)
        graph = load_map(out)
        assert graph.build["fleet"]["sessions"] == record
        assert sorted(set(graph.sequence.tolist())) == [0, 1]
        maps = [load_map(s["map"]) for s in record]
        assert all(s["seconds"] > 0 for s in record)
        assert [len(m) for m in maps] == [s["nodes"] for s in record]
        assert len(graph) >= max(len(m) for m in maps[:2])

        refused = tmp_path / "all.epg"
        again = fleet([Path(s["map"]) for s in record], refused, cluster.address, "--require-all")
        assert again.returncode == 2 and "1 of 3 sessions do not align" in again.stderr
        assert not refused.exists()
