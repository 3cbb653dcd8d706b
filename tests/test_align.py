"""Session alignment (`epg align`, `merge --align`): sessions recorded in other odometry frames
are put into a map's frame by its own re-localization (docs/design.md section 26)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from boxroom import room_points
from places import FieldEncoder, build, walk

from epg.cli.main import main
from epg.errors import EpgError, MapFileError
from epg.geometry.points import SceneCloud
from epg.geometry.poses import pose_errors, transform_poses
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import attach_scene_cloud, graph_scene_cloud
from epg.graph.storage import load_map, save_map
from epg.mapping.merge import move_map
from epg.tasks.align import align_sessions
from epg.tasks.verdict import calibrate_and_store

MOVE = np.array([[np.cos(2.0), -np.sin(2.0), 0.0, 12.0],
                 [np.sin(2.0), np.cos(2.0), 0.0, -7.0],
                 [0.0, 0.0, 1.0, 0.5],
                 [0.0, 0.0, 0.0, 1.0]])
"""Where the second session's odometry frame lies: 115 deg of yaw and 14 m away."""


def session(rows: slice, encoder: FieldEncoder, cloud: bool = True) -> EmbeddingPoseGraph:
    """A session of frames `rows` of one 60 s walk (sessions overlap where their rows do)."""
    graph = build(walk(1800, 1, name=f"walk{rows.start}", rows=rows), encoder)
    if cloud:
        attach_scene_cloud(graph, SceneCloud(room_points(0.1).astype(np.float32), voxel=0.1))
    calibrate_and_store(graph)
    return graph


@pytest.fixture(scope="module")
def maps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("align")
    place = FieldEncoder(0)
    elsewhere = FieldEncoder(7)
    elsewhere.seed = 0
    later = slice(600, 1800)
    graphs = {"map": session(slice(0, 1200), place), "again": move_map(session(later, place), MOVE),
              "bare": move_map(session(later, place, cloud=False), MOVE),
              "other": move_map(session(later, elsewhere), MOVE)}
    for name, graph in graphs.items():
        calibrate_and_store(graph)
        save_map(graph, out / f"{name}.epg")
    return {name: out / f"{name}.epg" for name in graphs}


def recovered(transform: np.ndarray) -> tuple[float, float]:
    """Position (metres, worst over a 3 m box) and angle (degrees) error of a found transform."""
    corners = np.array([[x, y, 1.4] for x in (-3, 3) for y in (-3, 3)])
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = corners
    dxyz, dang = pose_errors(transform_poses(np.asarray(transform) @ MOVE, poses), poses)
    return float(dxyz.max()), float(dang.max())


class TestAlign:
    def test_align_recovers_the_session_frame_with_clouds(self, maps: dict[str, Path],
                                                           capsys: pytest.CaptureFixture) -> None:
        capsys.readouterr()
        assert main(["align", str(maps["again"]), "--to", str(maps["map"]), "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert np.asarray(out["transform"]).shape == (4, 4)
        dxyz, dang = recovered(out["transform"])
        assert dxyz < 0.05 and dang < 1.0, (dxyz, dang, out)
        assert out["verdict"] == "known" and out["icp"]["accepted"]
        assert out["agreeing_bundles"] >= 3 and out["scale"] == pytest.approx(1.0)

    def test_align_without_clouds_is_unverified_and_coarse(self, maps: dict[str, Path]) -> None:
        alignment = align_sessions(load_map(maps["bare"]), load_map(maps["map"]))
        dxyz, dang = recovered(alignment.transform)
        assert alignment.verdict == "undetermined" and alignment.unverified and not alignment.icp
        assert "cannot be verified" in alignment.reason
        with pytest.raises(EpgError, match="--unverified accepts it"):
            alignment.require_overlap()
        assert alignment.require_overlap(accept_unverified=True) is alignment
        assert dxyz < 0.25 and dang < 3.0, (dxyz, dang)

    def test_the_cli_refuses_an_unverified_alignment_unless_asked(self, maps: dict[str, Path],
                                                                 capsys: pytest.CaptureFixture) -> None:
        capsys.readouterr()
        assert main(["align", str(maps["bare"]), "--to", str(maps["map"]), "--json"]) == 2
        captured = capsys.readouterr()
        assert captured.out == "" and len(captured.err.strip().splitlines()) == 1
        assert "--unverified" in captured.err
        assert main(["align", str(maps["bare"]), "--to", str(maps["map"]), "--json", "--unverified"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["unverified"] and not out["verified"] and out["verdict"] == "undetermined"
        assert main(["align", str(maps["again"]), "--to", str(maps["map"]), "--no-icp"]) == 2

    def test_another_place_without_clouds_is_refused_even_unverified(self, maps: dict[str, Path]) -> None:
        other = load_map(maps["other"])
        other.extras = {k: v for k, v in other.extras.items() if not k.startswith("scene_")}
        assert graph_scene_cloud(other) is None
        alignment = align_sessions(other, load_map(maps["map"]))
        assert not alignment.unverified and alignment.verdict != "known"
        with pytest.raises(EpgError, match="cannot align"):
            alignment.require_overlap(accept_unverified=True)

    def test_scale_is_estimated_for_maps_of_another_scale(self, maps: dict[str, Path]) -> None:
        session = move_map(load_map(maps["bare"]), np.diag([1.25, 1.25, 1.25, 1.0]))
        rigid = align_sessions(session, load_map(maps["map"]))
        scaled = align_sessions(session, load_map(maps["map"]), scale=True)
        assert rigid.scale == pytest.approx(1.0)
        assert scaled.unverified and scaled.scale == pytest.approx(0.8, rel=0.02)
        dxyz, dang = recovered(scaled.transform @ np.diag([1.25, 1.25, 1.25, 1.0]))
        assert dxyz < 0.25 and dang < 3.0, (dxyz, dang)

    def test_align_and_merge_refuse_another_place(self, maps: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
        capsys.readouterr()
        out = tmp_path / "merged.epg"
        assert main(["merge", str(maps["map"]), str(maps["other"]), "--align", "-o", str(out)]) == 2
        assert not out.exists() and "cannot align" in capsys.readouterr().err
        assert main(["align", str(maps["other"]), "--to", str(maps["map"]), "--json"]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""
        assert len(captured.err.strip().splitlines()) == 1 and "cannot align" in captured.err

    def test_merge_align_puts_the_session_in_place_and_records_the_transform(
            self, maps: dict[str, Path], tmp_path: Path) -> None:
        out = tmp_path / "merged.epg"
        assert main(["merge", str(maps["map"]), str(maps["again"]), "--align", "-o", str(out)]) == 0
        merged = load_map(out)
        record = merged.build["merged"]
        assert recovered(record["transform_b"])[0] < 0.05
        assert record["alignment"]["verdict"] == "known"
        cloud = graph_scene_cloud(merged)
        assert cloud is not None and np.abs(cloud.points).max() < 10

    def test_sessions_with_separately_fitted_embeddings_are_refused(self, maps: dict[str, Path]) -> None:
        graph = load_map(maps["again"])
        graph.encoders["localization"] = graph.encoders["localization"] | {"config": {"seed": 5}}
        with pytest.raises(MapFileError, match="encoders differ"):
            align_sessions(graph, load_map(maps["map"]))


class TestMoveMap:
    def test_moving_a_map_moves_nodes_held_out_frames_and_cloud(self, maps: dict[str, Path]) -> None:
        graph = load_map(maps["map"])
        moved = move_map(graph, MOVE)
        dxyz, dang = pose_errors(moved.poses, MOVE @ graph.poses)
        assert dxyz.max() < 1e-9 and dang.max() < 0.1
        assert np.allclose(moved.extras["heldout/pose"], MOVE @ graph.extras["heldout/pose"])
        before, after = graph_scene_cloud(graph), graph_scene_cloud(moved)
        assert before is not None and after is not None
        assert np.allclose(after.points, before.points @ MOVE[:3, :3].T + MOVE[:3, 3], atol=1e-4)
        back = move_map(moved, np.linalg.inv(MOVE))
        assert np.array_equal(back.keys, graph.keys)

    def test_a_transform_that_is_not_a_similarity_is_refused(self, maps: dict[str, Path]) -> None:
        from epg.errors import ConfigError
        with pytest.raises(ConfigError, match="similarity"):
            move_map(load_map(maps["map"]), np.diag([1.0, 2.0, 1.0, 1.0]))
