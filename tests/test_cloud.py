"""Scene clouds: back-projection, voxel averaging, streaming fusion, cloud files, `epg cloud`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from boxroom import CAMERA, HIGH, LOW, camera, room_depth, room_sequence
from scipy.spatial import cKDTree

from epg.cli.main import main
from epg.data.cloudfile import load_scene_cloud, save_scene_cloud
from epg.data.detect import open_sequence
from epg.data.fusion import fuse_scene_cloud, scene_cloud_for
from epg.errors import CloudFileError, DatasetError, EpgError
from epg.geometry import points as cloud_module
from epg.geometry.camera import backproject, project
from epg.geometry.points import SceneCloud, VoxelAccumulator, voxel_downsample, voxel_keys
from epg.graph.scene import attach_scene_cloud, graph_scene_cloud
from epg.graph.storage import load_map, save_map
from epg.mapping.builder import SequenceInput, build_map


def distance_to_room(points: np.ndarray) -> np.ndarray:
    """Distance of points inside the room to its nearest wall."""
    return np.minimum(np.abs(points - LOW), np.abs(HIGH - points)).min(axis=1)


class TestBackproject:
    def test_round_trip_to_pixels(self) -> None:
        rng = np.random.default_rng(0)
        depth = rng.uniform(0.5, 5.0, (CAMERA.height, CAMERA.width)).astype(np.float32)
        pose = camera((1.0, 2.0, 1.5), (3.0, 1.0, 1.0))
        points = backproject(depth, CAMERA, pose)
        uv, z = project(points, CAMERA, pose)
        v, u = np.mgrid[0:CAMERA.height, 0:CAMERA.width]
        np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-6)
        np.testing.assert_allclose(z, depth.ravel(), rtol=1e-6)

    def test_invalid_dropped_and_stride(self) -> None:
        depth = np.full((CAMERA.height, CAMERA.width), 2.0, np.float32)
        depth[0, :] = np.nan
        depth[1, :] = 0.0
        depth[2, :] = 9.0
        assert backproject(depth, CAMERA).shape == ((CAMERA.height - 2) * CAMERA.width, 3)
        assert backproject(depth, CAMERA, max_depth=5.0).shape[0] == (CAMERA.height - 3) * CAMERA.width
        strided = backproject(depth, CAMERA, stride=4)
        assert strided.shape[0] == (CAMERA.height // 4 - 1) * (CAMERA.width // 4)

    def test_room_depth_lies_on_walls(self) -> None:
        pose = camera((1.0, 1.0, 1.0), (4.0, 3.0, 0.0))
        points = backproject(room_depth(pose), CAMERA, pose)
        assert distance_to_room(points).max() < 1e-4


class TestVoxelDownsample:
    def test_one_centroid_per_voxel(self) -> None:
        rng = np.random.default_rng(1)
        points = rng.uniform(-1.0, 1.0, (5000, 3))
        out = voxel_downsample(points, 0.25)
        keys = voxel_keys(points, 0.25)
        assert out.shape[0] == np.unique(keys).size
        out_keys = voxel_keys(out, 0.25)
        assert np.unique(out_keys).size == out.shape[0]
        first = keys[0]
        np.testing.assert_allclose(out[out_keys == first][0], points[keys == first].mean(axis=0))

    def test_deterministic_and_order_free(self) -> None:
        rng = np.random.default_rng(2)
        points = rng.normal(size=(3000, 3))
        a = voxel_downsample(points, 0.1)
        b = voxel_downsample(points[rng.permutation(len(points))], 0.1)
        np.testing.assert_allclose(a, b, atol=1e-12)

    def test_bad_voxel_and_empty(self) -> None:
        with pytest.raises(ValueError):
            voxel_downsample(np.zeros((3, 3)), 0.0)
        assert voxel_downsample(np.zeros((0, 3)), 0.1).shape == (0, 3)

    def test_accumulator_matches_batch(self, monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.setattr(cloud_module, "_MERGE_ROWS", 50)
        rng = np.random.default_rng(3)
        chunks = [rng.uniform(0, 1, (400, 3)) for _ in range(6)]
        acc = VoxelAccumulator(0.1)
        for chunk in chunks:
            acc.add(chunk)
        expected = voxel_downsample(np.concatenate(chunks), 0.1)
        np.testing.assert_allclose(acc.centroids(), expected, atol=1e-12)
        assert acc.frames.max() <= len(chunks)
        assert acc.centroids(min_frames=len(chunks) + 1).shape[0] == 0


class TestFusion:
    def test_room_cloud(self) -> None:
        cloud = fuse_scene_cloud(room_sequence(), every=2, voxel=0.05, max_depth=6.0)
        assert cloud.info["frames"] == 20
        assert distance_to_room(cloud.points.astype(np.float64)).max() < 0.05
        np.testing.assert_allclose(cloud.extent[:2], (HIGH - LOW)[:2], atol=0.1)
        assert 1.5 < cloud.extent[2] <= HIGH[2]
        assert cloud.nbytes == cloud.points.nbytes and cloud.build_seconds > 0
        assert cloud.points.dtype == np.float32

    def test_offset_and_frame_range(self) -> None:
        seq = room_sequence()
        base = fuse_scene_cloud(seq, frames=slice(0, 10), every=1, voxel=0.1, min_frames=1)
        moved = fuse_scene_cloud(seq, frames=slice(0, 10), every=1, voxel=0.1, min_frames=1,
                                 offset=(10.0, 0.0, 0.0))
        assert base.info["frames"] == 10
        np.testing.assert_allclose(moved.points.min(axis=0) - base.points.min(axis=0),
                                   [10.0, 0.0, 0.0], atol=0.1)

    def test_needs_depth(self) -> None:
        seq = room_sequence()
        seq._depth = None
        with pytest.raises(DatasetError, match="no depth"):
            fuse_scene_cloud(seq)

    @pytest.mark.realdata
    def test_redkitchen(self, redkitchen: Path) -> None:
        seq = open_sequence(redkitchen)
        cloud = fuse_scene_cloud(seq, frames=slice(0, 200), every=20, voxel=0.05)
        extent = cloud.extent
        assert np.all(extent > 1.5) and np.all(extent < 10.0)
        frame = seq.frame(150)
        points = backproject(frame.depth(), frame.intrinsics, frame.pose, stride=8, max_depth=4.0)
        dist, _ = cKDTree(cloud.points).query(points)
        assert np.median(dist) < 0.03


class TestFiles:
    def cloud(self) -> SceneCloud:
        rng = np.random.default_rng(4)
        normals = rng.normal(size=(100, 3)).astype(np.float32)
        return SceneCloud(points=rng.uniform(0, 1, (100, 3)).astype(np.float32),
                          normals=normals / np.linalg.norm(normals, axis=1, keepdims=True),
                          voxel=0.05, source="test")

    @pytest.mark.parametrize("suffix", [".ply", ".npz"])
    def test_round_trip(self, tmp_path: Path, suffix: str) -> None:
        if suffix == ".ply":
            pytest.importorskip("plyfile")
        cloud = self.cloud()
        back = load_scene_cloud(save_scene_cloud(cloud, tmp_path / f"c{suffix}"))
        np.testing.assert_array_equal(back.points, cloud.points)
        np.testing.assert_array_equal(back.normals, cloud.normals)
        assert back.voxel == 0.05

    @pytest.mark.parametrize("text", [True, False])
    def test_mesh_vertices(self, tmp_path: Path, text: bool) -> None:
        plyfile = pytest.importorskip("plyfile")
        vertex = np.array([(0, 0, 0, 255, 0, 0, 255), (1, 0, 0, 0, 255, 0, 255),
                           (0, 1, 0, 0, 0, 255, 255)],
                          dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"),
                                 ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
        face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
        path = tmp_path / "scene_vh_clean_2.ply"
        plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"),
                         plyfile.PlyElement.describe(face, "face")], text=text).write(str(path))
        cloud = load_scene_cloud(path)
        np.testing.assert_array_equal(cloud.points, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
        assert cloud.normals is None and cloud.voxel is None

    def test_scene_cloud_for_prefers_mesh(self, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
        pytest.importorskip("plyfile")
        mesh = save_scene_cloud(self.cloud(), tmp_path / "mesh.ply")
        seq = room_sequence()
        monkeypatch.setattr(type(seq), "scene_mesh_path", property(lambda self: mesh))
        cloud = scene_cloud_for(seq, voxel=0.5)
        assert cloud.source.startswith("mesh") and len(cloud) <= 8

    def test_errors_name_the_file(self, tmp_path: Path) -> None:
        with pytest.raises(CloudFileError, match="missing"):
            load_scene_cloud(tmp_path / "nope.ply")
        bad = tmp_path / "c.xyz"
        bad.write_text("1 2 3\n")
        with pytest.raises(CloudFileError, match=r"c\.xyz.*unknown cloud file type"):
            load_scene_cloud(bad)
        (tmp_path / "junk.npz").write_text("no zip")
        with pytest.raises(CloudFileError, match=r"junk\.npz: not an npz file"):
            load_scene_cloud(tmp_path / "junk.npz")
        junk = tmp_path / "junk.ply"
        junk.write_bytes(b"not a ply")
        pytest.importorskip("plyfile")
        with pytest.raises(EpgError, match=r"junk\.ply"):
            load_scene_cloud(junk)

    def test_attach_to_map(self, tmp_path: Path) -> None:
        graph, _ = build_map([SequenceInput(room_sequence())], {}, progress=False)
        assert graph_scene_cloud(graph) is None
        cloud = self.cloud()
        attach_scene_cloud(graph, cloud)
        save_map(graph, tmp_path / "room.epg")
        back = graph_scene_cloud(load_map(tmp_path / "room.epg"))
        assert back is not None and back.voxel == pytest.approx(0.05)
        np.testing.assert_array_equal(back.points, cloud.points)


class TestCli:
    def test_room_dataset_mistakes(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["cloud", str(tmp_path), "-o", str(tmp_path / "c.txt")]) == 2
        assert "expected .ply or .npz" in capsys.readouterr().err

    @pytest.mark.realdata
    def test_redkitchen(self, redkitchen: Path, tmp_path: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "kitchen.npz"
        assert main(["cloud", str(redkitchen), "-o", str(out), "--frames", "0:100",
                     "--every", "25", "--voxel", "0.1"]) == 0
        assert "points, voxel 0.1 m" in capsys.readouterr().err
        assert len(load_scene_cloud(out)) > 300
