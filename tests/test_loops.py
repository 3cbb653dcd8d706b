"""Loop closure (`epg loops`, `close_loops`): a generated world walked with injected odometry
drift gets its loops closed (APE falls, every accepted loop is right by ground truth, the
rejected ones keep their reason); a map without revisits is left as it was; RedKitchen's
first 1000 frames (skipped without EPG_DATA)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from epg.cli.main import main
from epg.data.detect import open_sequence
from epg.data.trajectory import read_trajectory
from epg.errors import EpgError
from epg.eval.trajectory import trajectory_error, umeyama
from epg.geometry.poses import pose_errors
from epg.graph.storage import load_map
from epg.mapping.loops import IncrementalPoseGraph, LoopEdge, map_trajectory, optimise_poses
from epg.tasks import loops
from epg.tasks.loops import NO_LOOPS, close_loops, identity_in_reach

CORRECT_M, CORRECT_DEG = 0.3, 5.0
"""An accepted loop is right when its measured relative pose is this close to the truth."""


def build_drifting(folder: Path, out: Path, frames: str | None = None, drift: str = "2,1"
                   ) -> tuple[Path, Path]:
    """The true map and the map built on drifting odometry (`drift`: PCT,DEG_PER_M; seed 0)."""
    extra = ["--frames", frames] if frames else []
    assert main(["build", str(folder), "-o", str(out / "true.epg"), "-q", "--semantic", "none",
                 "--localization", "color-histogram", *extra]) == 0
    assert main(["correct", str(out / "true.epg"), "--drift", drift, "--seed", "0",
                 "-o", str(out / "drift.epg")]) == 0
    assert main(["trajectory", str(folder), "--out", str(out / "gt.tum")]) == 0
    return out / "drift.epg", out / "gt.tum"


def check_loops(report_path: Path, drift_map: Path, folder: Path) -> tuple[int, int]:
    """(accepted, wrong) loops of a report, judged by the dataset's true poses."""
    report = json.loads(report_path.read_text())
    graph = load_map(drift_map)
    truth = open_sequence(folder, "auto").pose_table()
    row = {int(i): r for r, i in enumerate(truth.indices.tolist())}
    wrong = 0
    for loop in report["loops"]:
        assert loop["accepted"] or loop["reason"], loop
        if loop["accepted"]:
            a, b = (truth.poses[row[int(graph.frame_index[n])]] for n in (loop["earlier"], loop["later"]))
            dt, da = pose_errors(np.asarray(loop["relative"]), np.linalg.inv(a) @ b)
            wrong += int(dt[0] > CORRECT_M or da[0] > CORRECT_DEG)
    return report["accepted"], wrong


@pytest.fixture(scope="module")
def revisiting_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-room world walked for 50 s (it tours back to the first room)."""
    pytest.importorskip("moderngl")
    pytest.importorskip("gtsam")
    from epg.errors import EpgError
    from epg.world.generate import generate_world

    out = tmp_path_factory.mktemp("loops") / "world"
    try:
        generate_world(out, seed=1, rooms=2, frames=1500, width=160, height=120)
    except EpgError as exc:
        if "EGL" in str(exc):
            pytest.skip(f"no EGL here: {exc}")
        raise
    return out


class TestPoseGraph:
    def test_a_loop_pulls_a_drifting_square_shut(self) -> None:
        truth = np.tile(np.eye(4), (9, 1, 1))
        truth[:, 0, 3] = [0, 1, 2, 2, 2, 1, 0, 0, 0]
        truth[:, 1, 3] = [0, 0, 0, 1, 2, 2, 2, 1, 0]
        drift = truth.copy()
        drift[:, :3, 3] += np.linspace(0, 0.25, 9)[:, None] * [1, 0, 0]
        chain = [np.arange(9, dtype=np.int64)]
        fixed = optimise_poses(drift, chain, [LoopEdge(0, 8, np.linalg.inv(truth[0]) @ truth[8])])
        assert np.linalg.norm(fixed[8, :3, 3] - truth[8, :3, 3]) < 0.05 < np.linalg.norm(drift[8, :3, 3])
        live = IncrementalPoseGraph()
        for k in range(9):
            live.add_node(k, drift[k])
        live.add_loop(LoopEdge(0, 8, np.linalg.inv(truth[0]) @ truth[8]))
        assert np.linalg.norm(live.poses()[8][:3, 3] - truth[8, :3, 3]) < 0.08  # iSAM2: a few steps


class TestWithoutDepth:
    def test_a_candidate_without_depth_says_it_needs_depth(self) -> None:
        from epg.tasks.loops import NEEDS_DEPTH, LoopCandidate, verify_candidate

        class NoDepth:
            def __call__(self, node: int) -> None:
                return None

        candidate = verify_candidate(LoopCandidate(0, 1, 3.0, 0.9, None), np.tile(np.eye(4), (2, 1, 1)),
                                     NoDepth())  # type: ignore[arg-type]
        assert not candidate.accepted and candidate.reason == NEEDS_DEPTH and candidate.relative is None


class TestIdentityInReach:
    def test_the_identity_is_tried_only_near_the_odometry(self) -> None:
        odometry = np.eye(4)
        odometry[:3, 3] = [0.5, 0.2, 0.0]
        assert identity_in_reach(odometry, 0.2, 5.0)
        odometry[:3, 3] = [3.0, 0.0, 0.0]
        assert not identity_in_reach(odometry, 0.2, 5.0)
        assert identity_in_reach(odometry, 2.5, 5.0)
        turned = np.eye(4)
        turned[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
        assert not identity_in_reach(turned, 0.2, 5.0)


class TestGeneratedWorld:
    def test_closing_loops_undoes_the_drift(self, revisiting_world: Path, tmp_path: Path) -> None:
        folder = revisiting_world / "walk1"
        drift_map, gt = build_drifting(folder, tmp_path)
        # one candidate per node (the most alike): a quarter of the ICP of the default three,
        # and still 9 loops on this walk (docs/design.md section 29)
        assert main(["loops", str(drift_map), "--out", str(tmp_path / "fixed.epg"), "--candidates", "1",
                     "--report", str(tmp_path / "loops.json")]) == 0
        accepted, wrong = check_loops(tmp_path / "loops.json", drift_map, folder)
        assert accepted >= 3 and wrong == 0
        for name in ("drift", "fixed"):
            assert main(["trajectory", str(tmp_path / f"{name}.epg"),
                         "--out", str(tmp_path / f"{name}.tum")]) == 0
        before, after = (trajectory_error(read_trajectory(tmp_path / f"{n}.tum"), read_trajectory(gt))
                         for n in ("drift", "fixed"))
        assert after.ape_rmse_m * 3 < before.ape_rmse_m, (before.ape_rmse_m, after.ape_rmse_m)
        fixed = load_map(tmp_path / "fixed.epg", verify=True)
        assert fixed.build["loops"]["accepted"] == accepted
        assert "thresholds" in json.dumps(fixed.build) or fixed.build.get("verdict") is not None

    def test_a_walk_without_revisits_is_left_as_it_was(self, revisiting_world: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
        assert main(["build", str(revisiting_world / "walk1"), "-o", str(tmp_path / "short.epg"), "-q",
                     "--semantic", "none", "--localization", "color-histogram", "--frames", "0:240"]) == 0
        capsys.readouterr()
        assert main(["loops", str(tmp_path / "short.epg"), "--out", str(tmp_path / "same.epg")]) == 0
        assert NO_LOOPS in capsys.readouterr().err
        before, after = load_map(tmp_path / "short.epg"), load_map(tmp_path / "same.epg")
        assert np.array_equal(before.poses, after.poses)
        assert np.array_equal(before.frame_index, after.frame_index)
        graph, report = close_loops(before)
        assert graph is before and report.accepted == 0 and report.message == NO_LOOPS
        assert np.allclose(map_trajectory(after).poses, map_trajectory(before).poses)
        from fastapi.testclient import TestClient

        from epg.serve.app import create_app
        from epg.serve.service import MapService

        client = TestClient(create_app(MapService({"short": tmp_path / "short.epg"}, device="cpu")))
        answer = client.get("/api/maps/short/loops")
        assert answer.status_code == 200 and answer.json()["message"] == NO_LOOPS
        assert answer.json()["candidates"] == len(answer.json()["loops"]) == report.candidates
        assert client.get("/api/maps/nowhere/loops").status_code == 404
        monkeypatch.setattr(loops, "LOOPS_ANSWER_MAX_NODES", len(before) - 1)
        monkeypatch.setattr(before, "embedding", lambda *a: pytest.fail("read the embeddings"))
        refused = client.get("/api/maps/short/loops")
        assert refused.status_code == 400 and "epg loops MAP" in refused.json()["error"]
        with pytest.raises(EpgError, match="limited to"):
            loops.loops_answer(before)


@pytest.mark.slow
class TestRedKitchen:
    def test_a_slice_with_drift(self, redkitchen: Path, tmp_path: Path) -> None:
        pytest.importorskip("gtsam")
        drift_map, gt = build_drifting(redkitchen, tmp_path, "0:1000", drift="3,2")
        assert main(["loops", str(drift_map), "--out", str(tmp_path / "fixed.epg"),
                     "--report", str(tmp_path / "loops.json")]) == 0
        accepted, wrong = check_loops(tmp_path / "loops.json", drift_map, redkitchen)
        assert wrong == 0
        for name in ("drift", "fixed"):
            assert main(["trajectory", str(tmp_path / f"{name}.epg"),
                         "--out", str(tmp_path / f"{name}.tum")]) == 0
        before, after = (trajectory_error(read_trajectory(tmp_path / f"{n}.tum"), read_trajectory(gt))
                         for n in ("drift", "fixed"))
        # 7-Scenes' poses disagree with its depth by 1-3 cm (docs/design.md section 29): the
        # drift must be the larger error for the closed map to come nearer to them
        assert accepted > 0 and after.ape_rmse_m < before.ape_rmse_m


class TestLiveMap:
    def test_a_live_map_closes_its_loops_as_it_grows(self, revisiting_world: Path, tmp_path: Path) -> None:
        from epg.data.trajectory import Trajectory
        from epg.mapping.correct import drifting_trajectory
        from epg.mapping.loops import dataset_trajectory
        from epg.tasks.live import LiveFrame, create_live_map

        sequence = open_sequence(revisiting_world / "walk1", "auto")
        drift = drifting_trajectory(sequence, 2.0, 1.0, seed=0)
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none", close_loops=True)
        frames = [sequence.frame(i) for i in range(0, sequence.num_frames, 3)]  # 10 Hz
        for half in (frames[:len(frames) // 2], frames[len(frames) // 2:]):
            for start in range(0, len(half), 50):
                live.add_many([LiveFrame(f.image(), drift.poses[f.index], f.timestamp, depth=f.depth(),
                                         intrinsics=f.intrinsics) for f in half[start:start + 50]])
            live.compact()
        live.close()
        graph = load_map(tmp_path / "walk.epg", verify=True)
        assert graph.build["live"]["close_loops"] is True
        truth = dataset_trajectory(sequence)
        found, _ = drift.at(graph.timestamps)
        order = np.argsort(graph.timestamps)
        drifting = Trajectory(graph.timestamps[order], found[order])
        before = trajectory_error(drifting, truth).ape_rmse_m
        after = trajectory_error(map_trajectory(graph), truth).ape_rmse_m
        assert after * 2 < before, (before, after)


def true_node_poses(graph_path: Path, folders: list[Path]) -> np.ndarray:
    """Each node's true pose: its frame's in its sequence's dataset (`folders`, in the map's
    sequence order; a merge without an offset keeps them in the world frame)."""
    graph = load_map(graph_path)
    tables = [open_sequence(f, "auto").pose_table() for f in folders]
    rows = [{int(i): r for r, i in enumerate(t.indices.tolist())} for t in tables]
    return np.stack([tables[s].poses[rows[s][int(f)]]
                     for s, f in zip(graph.sequence.tolist(), graph.frame_index)])


def node_ape(poses: np.ndarray, truth: np.ndarray) -> float:
    """APE (RMSE after SE(3) Umeyama alignment) of node positions: a merged map's sequences
    share stamps, so they make no one trajectory."""
    R, t, _ = umeyama(poses[:, :3, 3], truth[:, :3, 3], False)
    return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] @ R.T + t - truth[:, :3, 3]) ** 2, axis=1))))


class TestMergedMap:
    def test_loops_close_across_the_sequences_of_a_merged_map(self, revisiting_world: Path,
                                                              tmp_path: Path) -> None:
        """Two drifting walks of one world, merged: loops between them are found, every accepted
        loop is right by ground truth, and the merged map comes nearer the truth."""
        walks = [revisiting_world / "walk1", revisiting_world / "walk2"]
        for name, walk, seed, frames in (("a", walks[0], "0", "0:1500"), ("b", walks[1], "1", "0:750")):
            assert main(["build", str(walk), "-o", str(tmp_path / f"{name}_true.epg"), "-q", "--semantic",
                         "none", "--localization", "color-histogram", "--frames", frames]) == 0
            assert main(["correct", str(tmp_path / f"{name}_true.epg"), "--drift", "2,1", "--seed", seed,
                         "-o", str(tmp_path / f"{name}.epg")]) == 0
        merged = tmp_path / "merged.epg"
        assert main(["merge", str(tmp_path / "a.epg"), str(tmp_path / "b.epg"), "-o", str(merged)]) == 0
        assert main(["loops", str(merged), "--out", str(tmp_path / "fixed.epg"), "--candidates", "1",
                     "--report", str(tmp_path / "loops.json")]) == 0
        report = json.loads((tmp_path / "loops.json").read_text())
        truth = true_node_poses(merged, walks)
        accepted = [loop for loop in report["loops"] if loop["accepted"]]
        for loop in accepted:
            dt, da = pose_errors(np.asarray(loop["relative"]),
                                 np.linalg.inv(truth[loop["earlier"]]) @ truth[loop["later"]])
            assert dt[0] <= CORRECT_M and da[0] <= CORRECT_DEG, loop
        assert sum(loop["across"] for loop in accepted) >= 2
        before = node_ape(load_map(merged).poses, truth)
        after = node_ape(load_map(tmp_path / "fixed.epg", verify=True).poses,
                         true_node_poses(tmp_path / "fixed.epg", walks))
        assert after * 3 < before, (before, after)

    def test_a_loop_across_sequences_needs_another_that_agrees(self) -> None:
        """Two loops between two sequences agree when the cycle through both sequences'
        odometry closes; a lone one, or one 1 m off its partner, is rejected."""
        from epg.tasks.loops import LoopCandidate, LoopSettings, agree_across

        poses = np.tile(np.eye(4), (4, 1, 1))
        poses[:, 0, 3] = [0.0, 2.0, 0.1, 2.1]  # sequence 0: nodes 0, 1; sequence 1: nodes 2, 3
        graph = type("G", (), {"sequence": np.array([0, 0, 1, 1]), "poses": poses})()

        def loop(earlier: int, later: int, shift: float = 0.0) -> LoopCandidate:
            relative = np.linalg.inv(poses[earlier]) @ poses[later]
            relative[1, 3] += shift
            return LoopCandidate(earlier, later, 4.0, 0.9, None, True, True, relative=relative.tolist())

        arc = np.array([0.0, 2.0, 0.0, 2.0])
        good = [loop(0, 2), loop(1, 3)]
        agree_across(good, graph, arc, LoopSettings())  # type: ignore[arg-type]
        assert all(c.accepted for c in good)
        off = [loop(0, 2), loop(1, 3, shift=1.0)]
        agree_across(off, graph, arc, LoopSettings())  # type: ignore[arg-type]
        assert not any(c.accepted for c in off) and "agree" in str(off[0].reason)
        alone = [loop(0, 2)]
        agree_across(alone, graph, arc, LoopSettings())  # type: ignore[arg-type]
        assert not alone[0].accepted


class TestServerLiveSetting:
    def test_the_create_map_body_takes_close_loops(self, tmp_path: Path) -> None:
        """POST /api/maps with `close_loops` (JSON or multipart) records the live setting that
        makes each compaction close loops; a value that is not a boolean is a 422, as any invalid body."""
        from fastapi.testclient import TestClient

        from epg.serve.app import create_app
        from epg.serve.client import multipart
        from epg.serve.service import MapService

        service = MapService({}, live_dir=tmp_path, warm=False)
        with TestClient(create_app(service)) as client:
            plain = {"semantic": "none", "localization": "color-histogram"}
            made = client.post("/api/maps", json={"name": "a", **plain, "close_loops": True})
            assert made.status_code == 200, made.text
            assert client.post("/api/maps", json={"name": "b", **plain}).status_code == 200
            body, kind = multipart({"name": "c", **plain, "close_loops": "true"}, [])
            assert client.post("/api/maps", content=body, headers={"content-type": kind}).status_code == 200
            bad = client.post("/api/maps", json={"name": "d", **plain, "close_loops": "maybe"})
            assert bad.status_code == 422 and "close_loops" in bad.json()["error"]
            loops = client.get("/api/maps/a/loops")
            assert loops.status_code == 200 and loops.json()["message"] == NO_LOOPS
        service.close()
        settings = {n: load_map(tmp_path / f"{n}.epg").build["live"] for n in "abc"}
        assert settings["a"].get("close_loops") is True and settings["c"].get("close_loops") is True
        assert "close_loops" not in settings["b"]

    def test_epg_live_close_loops_makes_a_map_that_closes_them(self, revisiting_world: Path,
                                                                tmp_path: Path) -> None:
        """`epg live --close-loops` creates the server's map with the setting (frames streamed
        as fast as the server takes them)."""
        from epg.serve.server import ServerThread
        from epg.serve.service import MapService

        service = MapService({}, live_dir=tmp_path, warm=False)
        with ServerThread(service) as server:
            assert main(["live", str(revisiting_world / "walk1"), "--to", server.url, "--map", "w",
                         "--semantic", "none", "--localization", "color-histogram", "--rate", "0",
                         "--frames", "0:20", "--close-loops", "-q"]) == 0
        service.close()
        assert load_map(tmp_path / "w.epg").build["live"].get("close_loops") is True
