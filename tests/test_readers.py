"""Dataset readers: one tiny on-disk fixture per layout, plus the real 7-Scenes and fox data."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from epg.cli.main import main
from epg.data.detect import FORMATS, detect_format, open_sequence
from epg.data.folder import FolderSequence
from epg.data.frame import PoseTable
from epg.data.kitti import KittiSequence
from epg.data.nerf import NerfSequence
from epg.data.options import ReaderOptions
from epg.data.scannet import ScanNetSequence
from epg.data.sevenscenes import SevenScenesSequence
from epg.data.tum import TumSequence
from epg.errors import DatasetError
from epg.geometry.poses import pose_problems, translation

RNG = np.random.default_rng(0)


def pose(rotvec: tuple[float, float, float], t: tuple[float, float, float]) -> NDArray[np.float64]:
    """T_world_cam from a rotation vector (radians) and a translation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def write_image(path: Path, width: int = 16, height: int = 12, grey: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    shape = (height, width) if grey else (height, width, 3)
    assert cv2.imwrite(str(path), RNG.integers(0, 255, shape, dtype=np.uint8))


def write_depth(path: Path, values: NDArray[np.uint16]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), values.astype(np.uint16))


def write_text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def matrix_text(M: NDArray[np.float64]) -> str:
    return "\n".join(" ".join(f"{v:.12g}" for v in row) for row in np.atleast_2d(M)) + "\n"


DEPTH_MM = np.array([[0, 1500, 65535, 2000]] * 3, dtype=np.uint16)
"""A 4x3 depth image in millimetres with invalid 0 and 65535 pixels."""
REFLECTION = np.diag([1.0, 1.0, -1.0, 1.0])


# --------------------------------------------------------------------------- 7-Scenes


@pytest.fixture
def sevenscenes(tmp_path: Path) -> tuple[Path, list[NDArray[np.float64]]]:
    poses = [pose((0.1, 0.2, 0.3), (1, 2, 3)), REFLECTION, pose((0, -0.5, 0), (0, 0, 1))]
    for i, T in enumerate(poses):
        write_image(tmp_path / f"frame-{i:06d}.color.png")
        write_depth(tmp_path / f"frame-{i:06d}.depth.png", DEPTH_MM)
        write_text(tmp_path / f"frame-{i:06d}.pose.txt", matrix_text(T))
    write_text(tmp_path / "camera-intrinsics.txt", matrix_text(np.array(
        [[500.0, 0, 8], [0, 501, 6], [0, 0, 1]])))
    write_text(tmp_path / "gravity-direction.txt", "0\n2\n0\n")
    return tmp_path, poses


class TestSevenScenes:
    def test_smoke(self, sevenscenes: tuple[Path, list[NDArray[np.float64]]]) -> None:
        root, poses = sevenscenes
        seq = SevenScenesSequence(root)
        assert seq.num_frames == 3 and seq.has_depth and seq.timestamps_nominal
        table = seq.pose_table()
        assert table.indices.tolist() == [0, 2]
        np.testing.assert_allclose(table.timestamps, [0.0, 2 / 30])
        np.testing.assert_allclose(table.poses, [poses[0], poses[2]], atol=1e-9)
        assert seq.pose_table() is table
        assert detect_format(root) == "7scenes"

    def test_skipped_reflection(self, sevenscenes: tuple[Path, list[NDArray[np.float64]]]) -> None:
        seq = SevenScenesSequence(sevenscenes[0])
        assert [(s.index, s.source) for s in seq.skipped] == [(1, "frame-000001.pose.txt")]
        assert "determinant" in seq.skipped[0].reason
        with pytest.raises(DatasetError, match="no usable pose"):
            seq.frame(1)

    def test_frame_and_depth(self, sevenscenes: tuple[Path, list[NDArray[np.float64]]]) -> None:
        seq = SevenScenesSequence(sevenscenes[0])
        frame = seq.frame(2)
        assert frame.frame_id == "frame-000002.color.png"
        assert frame.timestamp == pytest.approx(2 / 30)
        assert frame.image().shape == (12, 16, 3)
        depth = frame.depth()
        assert depth is not None and depth.dtype == np.float32
        assert np.isnan(depth[:, [0, 2]]).all()
        np.testing.assert_allclose(depth[0, [1, 3]], [1.5, 2.0])
        assert seq.intrinsics.fx == 500 and seq.intrinsics.cy == 6 and seq.intrinsics.width == 640

    def test_up_is_minus_gravity(self, sevenscenes: tuple[Path, list[NDArray[np.float64]]]) -> None:
        np.testing.assert_allclose(SevenScenesSequence(sevenscenes[0]).up, [0, -1, 0])

    def test_defaults(self, sevenscenes: tuple[Path, list[NDArray[np.float64]]]) -> None:
        root = sevenscenes[0]
        (root / "camera-intrinsics.txt").unlink()
        (root / "gravity-direction.txt").unlink()
        seq = SevenScenesSequence(root)
        assert seq.up is None
        assert seq.intrinsics.to_dict() == {"fx": 585, "fy": 585, "cx": 320, "cy": 240,
                                            "width": 640, "height": 480}

    @pytest.mark.parametrize(("text", "match"), [
        ("1 2 3\n" * 5, "expected 16 numbers"),
        ("1 0 0 0\n0 1 0 0\n0 0 one 0\n0 0 0 1\n", r"non-numeric value 'one' \(line 3\)"),
    ])
    def test_bad_pose_file(self, sevenscenes: tuple[Path, list[NDArray[np.float64]]],
                           text: str, match: str) -> None:
        root = sevenscenes[0]
        write_text(root / "frame-000002.pose.txt", text)
        with pytest.raises(DatasetError, match=match) as info:
            SevenScenesSequence(root)
        assert info.value.path is not None and info.value.path.endswith("frame-000002.pose.txt")

    def test_empty_folder(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match=r"no frame-XXXXXX\.pose\.txt"):
            SevenScenesSequence(tmp_path)


# --------------------------------------------------------------------------- ScanNet


@pytest.fixture
def scannet(tmp_path: Path) -> Path:
    root = tmp_path / "scene0000_00"
    for i in range(12):
        write_image(root / "color" / f"{i}.jpg", 16, 12)
        write_depth(root / "depth" / f"{i}.png", np.full((6, 8), 1000 + i, dtype=np.uint16))
        T = np.full((4, 4), -np.inf) if i == 3 else pose((0, 0, 0.1 * i), (i, 0, 0))
        write_text(root / "pose" / f"{i}.txt", matrix_text(T))
    K_color = np.array([[20.0, 0, 8, 0], [0, 21, 6, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    K_depth = np.array([[10.0, 0, 4, 0], [0, 10.5, 3, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    write_text(root / "intrinsic" / "intrinsic_color.txt", matrix_text(K_color))
    write_text(root / "intrinsic" / "intrinsic_depth.txt", matrix_text(K_depth))
    write_text(tmp_path / "scene0000_00_vh_clean_2.ply", "ply\n")
    return root


class TestScanNet:
    def test_smoke(self, scannet: Path) -> None:
        seq = ScanNetSequence(scannet)
        assert seq.num_frames == 12 and seq.timestamps_nominal and seq.has_depth
        table = seq.pose_table()
        assert table.indices.tolist() == [i for i in range(12) if i != 3]
        np.testing.assert_allclose(table.timestamps, table.indices / 30)
        np.testing.assert_allclose(table.poses[:, 0, 3], table.indices, atol=1e-9)
        np.testing.assert_allclose(seq.up, [0, 0, 1])
        assert seq.scene_mesh_path == scannet.parent / "scene0000_00_vh_clean_2.ply"
        assert detect_format(scannet) == "scannet"

    def test_numeric_order(self, scannet: Path) -> None:
        seq = ScanNetSequence(scannet)
        assert [seq.frame(i).frame_id for i in (2, 10, 11)] == [
            "color/2.jpg", "color/10.jpg", "color/11.jpg"]

    def test_lost_tracking_skipped(self, scannet: Path) -> None:
        seq = ScanNetSequence(scannet)
        assert [(s.index, s.source) for s in seq.skipped] == [(3, "pose/3.txt")]
        assert "not finite" in seq.skipped[0].reason
        assert seq.describe()["skipped_poses"] == 1

    def test_intrinsics_and_depth(self, scannet: Path) -> None:
        seq = ScanNetSequence(scannet)
        frame = seq.frame(10)
        K = frame.intrinsics
        assert (K.fx, K.width, K.height) == (20, 16, 12)
        assert frame.depth_intrinsics is not None
        assert frame.depth_intrinsics.to_dict() == {"fx": 10, "fy": 10.5, "cx": 4, "cy": 3,
                                                    "width": 8, "height": 6}
        depth = frame.depth()
        assert depth is not None and depth.shape == (6, 8)
        np.testing.assert_allclose(depth, 1.010, rtol=1e-6)

    def test_short_pose_file(self, scannet: Path) -> None:
        write_text(scannet / "pose" / "5.txt", " ".join(["1"] * 11))
        with pytest.raises(DatasetError, match=r"expected 16 numbers.*found 11") as info:
            ScanNetSequence(scannet)
        assert "5.txt" in str(info.value)

    def test_missing_colour(self, scannet: Path) -> None:
        (scannet / "color" / "7.jpg").unlink()
        with pytest.raises(DatasetError, match="no colour image for frame 7"):
            ScanNetSequence(scannet)


# --------------------------------------------------------------------------- KITTI

KITTI_P0 = "7.188560e+02 0 6.071928e+02 0 0 7.188560e+02 1.852157e+02 0 0 0 1 0"
KITTI_P2 = ("7.188560e+02 0 6.071928e+02 4.538225e+01 0 7.188560e+02 1.852157e+02 "
            "-1.130887e-01 0 0 1 3.779761e-03")


@pytest.fixture
def kitti(tmp_path: Path) -> tuple[Path, NDArray[np.float64]]:
    root = tmp_path / "dataset" / "sequences" / "00"
    for i in range(3):
        write_image(root / "image_0" / f"{i:06d}.png", 20, 10, grey=True)
        write_image(root / "image_2" / f"{i:06d}.png", 20, 10)
    calib = (f"P0: {KITTI_P0}\nP1: {KITTI_P0}\nP2: {KITTI_P2}\nP3: {KITTI_P2}\n"
             f"Tr: {' '.join(['0'] * 12)}\n")
    write_text(root / "calib.txt", calib)
    write_text(root / "times.txt", "0.000000e+00\n1.036690e-01\n2.073460e-01\n")
    poses = np.stack([np.eye(4), pose((0, 0.3, 0), (0.1, 0, 1.5)), np.diag([2.0, 1, 1, 1])])
    write_text(tmp_path / "dataset" / "poses" / "00.txt",
               "".join(" ".join(f"{v:.12g}" for v in T[:3].ravel()) + "\n" for T in poses))
    return root, poses


class TestKitti:
    def test_smoke_camera_2(self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        root, poses = kitti
        seq = KittiSequence(root)
        assert seq.camera == 2 and seq.num_frames == 3 and not seq.has_depth
        assert not seq.timestamps_nominal
        table = seq.pose_table()
        assert table.indices.tolist() == [0, 1]
        np.testing.assert_allclose(table.timestamps, [0.0, 0.103669])
        fx, cx = 718.856, 607.1928
        t2 = np.array([(45.38225 - cx * 3.779761e-3) / fx,
                       (-0.1130887 - 185.2157 * 3.779761e-3) / fx, 3.779761e-3])
        np.testing.assert_allclose(t2[0], 0.06, atol=2e-3)
        np.testing.assert_allclose(table.poses[1], poses[1] @ translation(-t2), atol=1e-9)
        np.testing.assert_allclose(table.poses[0][:3, 3], -t2, atol=1e-9)
        frame = seq.frame(1)
        assert frame.frame_id == "image_2/000001.png"
        assert (frame.intrinsics.fx, frame.intrinsics.cx) == (fx, cx)
        assert (frame.intrinsics.width, frame.intrinsics.height) == (20, 10)
        np.testing.assert_allclose(seq.up, [0, -1, 0])
        assert detect_format(root) == "kitti"

    def test_bad_rotation_skipped(self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        seq = KittiSequence(kitti[0])
        assert [(s.index, s.source) for s in seq.skipped] == [(2, "00.txt:3")]
        assert "orthonormal" in seq.skipped[0].reason

    def test_camera_0_grey_as_rgb(self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        root, poses = kitti
        seq = KittiSequence(root, camera=0)
        np.testing.assert_allclose(seq.pose_table().poses, poses[:2], atol=1e-9)
        image = seq.frame(0).image()
        assert image.shape == (10, 20, 3) and image.dtype == np.uint8
        assert seq.frame(0).frame_id == "image_0/000000.png"

    def test_nominal_times_and_local_poses(self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        root, _ = kitti
        (root / "times.txt").unlink()
        (root.parents[1] / "poses" / "00.txt").rename(root / "poses.txt")
        seq = KittiSequence(root)
        assert seq.timestamps_nominal
        np.testing.assert_allclose(seq.pose_table().timestamps, [0.0, 0.1])
        assert seq.skipped[0].source == "poses.txt:3"

    def test_short_row(self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        root, _ = kitti
        pose_file = root.parents[1] / "poses" / "00.txt"
        lines = pose_file.read_text().splitlines()
        lines[1] = " ".join(lines[1].split()[:11])
        pose_file.write_text("\n".join(lines) + "\n")
        with pytest.raises(DatasetError, match=r"found 11 \(line 2\)") as info:
            KittiSequence(root)
        assert info.value.path == str(pose_file)

    def test_part_of_a_sequence_matches_images_by_frame_number(
            self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        root, poses = kitti
        (root / "image_2" / "000000.png").unlink()
        seq = KittiSequence(root)  # 2 images, 3 pose lines: 000001.png is line 2
        assert seq.num_frames == 2 and seq.frame_numbers.tolist() == [1, 2]
        np.testing.assert_allclose(seq.frame(0).pose[:3, :3], poses[1][:3, :3], atol=1e-9)
        np.testing.assert_allclose(seq.pose_table().timestamps, [0.103669])
        assert [(s.index, s.source) for s in seq.skipped] == [(1, "00.txt:3")]
        assert seq.environment == "outdoor"

    def test_a_frame_number_without_a_pose_line_is_refused(
            self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        root, _ = kitti
        write_image(root / "image_2" / "000007.png", 20, 10)
        with pytest.raises(DatasetError, match=r"1 images have no pose line .*000007.png needs line 8"):
            KittiSequence(root)
        (root / "image_2" / "000007.png").rename(root / "image_2" / "left.png")
        with pytest.raises(DatasetError, match=r"'left\.png' is not a frame number"):
            KittiSequence(root)

    def test_missing_poses(self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        root, _ = kitti
        (root.parents[1] / "poses" / "00.txt").unlink()
        with pytest.raises(DatasetError, match="no ground-truth poses"):
            KittiSequence(root)


# --------------------------------------------------------------------------- TUM


@pytest.fixture
def tum(tmp_path: Path) -> Path:
    root = tmp_path / "rgbd_dataset_freiburg3_xyz"
    times = [100.0, 100.05, 100.10, 105.0]
    write_text(root / "rgb.txt", "# color images\n# timestamp filename\n"
               + "".join(f"{t:.6f} rgb/{t:.6f}.png\n" for t in times))
    write_text(root / "depth.txt", "# depth\n" + "".join(
        f"{t:.6f} depth/{t:.6f}.png\n" for t in (100.005, 100.06, 100.25)))
    for t in times:
        write_image(root / "rgb" / f"{t:.6f}.png")
    write_depth(root / "depth" / "100.005000.png", np.full((3, 4), 5000, dtype=np.uint16))

    def gt(t: float, p: tuple[float, float, float], rotvec: tuple[float, float, float]) -> str:
        q = Rotation.from_rotvec(rotvec).as_quat()
        return f"{t:.4f} {p[0]} {p[1]} {p[2]} {q[0]} {q[1]} {q[2]} {q[3]}\n"

    write_text(root / "groundtruth.txt", "# ground truth\n# timestamp tx ty tz qx qy qz qw\n"
               + gt(99.99, (0, 0, 0), (0, 0, 0))
               + gt(100.01, (1, 0, 0), (0, 0, np.pi / 2))
               + gt(100.04, (0, 1, 0), (0, 0, 0))
               + gt(100.06, (0, 3, 0), (np.pi / 3, 0, 0))
               + gt(100.09, (5, 5, 5), (0, 0.2, 0))
               + gt(100.30, (9, 9, 9), (0, 0, 0)))
    return root


class TestTum:
    def test_smoke(self, tum: Path) -> None:
        seq = TumSequence(tum)
        assert seq.num_frames == 4 and not seq.timestamps_nominal and seq.up is None
        table = seq.pose_table()
        assert table.indices.tolist() == [0, 1, 2]
        np.testing.assert_allclose(table.timestamps, [100.0, 100.05, 100.10])
        assert seq.intrinsics.fx == 535.4 and seq.intrinsics.cy == 247.6
        assert seq.camera_origin == "the published freiburg3 calibration (folder name)"
        assert seq.camera_distortion == "no distortion"
        assert detect_format(tum) == "tum"

    def test_interpolated_and_nearest_poses(self, tum: Path) -> None:
        poses = TumSequence(tum).pose_table().poses
        np.testing.assert_allclose(poses[0], pose((0, 0, np.pi / 4), (0.5, 0, 0)), atol=1e-9)
        np.testing.assert_allclose(poses[1], pose((np.pi / 6, 0, 0), (0, 2, 0)), atol=1e-9)
        np.testing.assert_allclose(poses[2], pose((0, 0.2, 0), (5, 5, 5)), atol=1e-9)

    def test_quaternion_order_xyzw(self, tum: Path) -> None:
        s = np.sqrt(0.5)
        write_text(tum / "groundtruth.txt", f"100.0 1 2 3 0 0 {s:.17g} {s:.17g}\n")
        seq = TumSequence(tum)
        np.testing.assert_allclose(seq.frame(0).pose, pose((0, 0, np.pi / 2), (1, 2, 3)), atol=1e-9)
        assert [s.index for s in seq.skipped] == [1, 2, 3]

    def test_no_groundtruth_skipped(self, tum: Path) -> None:
        seq = TumSequence(tum)
        assert [(s.index, s.source) for s in seq.skipped] == [(3, "rgb.txt:6")]
        assert "no groundtruth" in seq.skipped[0].reason

    def test_depth_association(self, tum: Path) -> None:
        seq = TumSequence(tum)
        frames = [seq.frame(i) for i in range(3)]
        assert frames[0].frame_id == "rgb/100.000000.png"
        assert [f.depth_path.name if f.depth_path else None for f in frames] == [
            "100.005000.png", "100.060000.png", None]
        depth = frames[0].depth()
        assert depth is not None
        np.testing.assert_allclose(depth, 1.0)

    def test_camera_json_override(self, tum: Path) -> None:
        write_text(tum / "camera.json", json.dumps({"fx": 1, "fy": 2, "cx": 3, "cy": 4}))
        assert TumSequence(tum).intrinsics.to_dict() == {"fx": 1, "fy": 2, "cx": 3, "cy": 4,
                                                         "width": 640, "height": 480}

    def test_camera_is_never_silent(self, tum: Path, capsys: pytest.CaptureFixture[str]) -> None:
        plain = tum.rename(tum.parent / "my_kitchen")
        seq = TumSequence(plain)
        assert seq.intrinsics.fx == 525.0 and seq.camera_origin == "the ROS default"
        assert any("pass --camera fr1|fr2|fr3" in note for note in seq.notes)
        fr1 = open_sequence(plain, reader_options=ReaderOptions(camera="fr1"))
        assert fr1.camera_origin == "the published freiburg1 calibration (--camera fr1)"
        assert "plumb_bob distortion [0.2624" in fr1.camera_distortion
        assert fr1.intrinsics.fx != 517.3 and fr1.describe()["reader_options"] == {"camera": "fr1"}
        with pytest.raises(DatasetError, match=r"image is 16x12 but the camera .* is for 640x480"):
            fr1.frame(0).image()
        write_text(plain / "camera.json", json.dumps({"fx": 500, "fy": 500, "cx": 319.5, "cy": 239.5,
                                                      "distortion": [0.1, -0.2, 0, 0, 0]}))
        seq = TumSequence(plain)
        assert seq.camera_origin == str(plain / "camera.json") and seq.camera.undistort
        with pytest.raises(DatasetError, match="--camera applies to TUM datasets"):
            open_sequence(plain.parent, "folder", ReaderOptions(camera="fr2"))
        (plain / "camera.json").unlink()
        assert main(["build", str(plain), "-o", str(plain.parent / "m.epg"), "--camera", "fr1",
                     "--semantic", "none", "--localization", "none"]) in (0, 2)
        err = capsys.readouterr().err
        assert "camera: fx" in err and "(--camera fr1); distortion: plumb_bob" in err

    def test_bad_groundtruth_line(self, tum: Path) -> None:
        with (tum / "groundtruth.txt").open("a") as f:
            f.write("100.5 1 2 3 0 0 0\n")
        with pytest.raises(DatasetError, match=r"expected 8 numbers, found 7 \(line 9\)") as info:
            TumSequence(tum)
        assert info.value.path == str(tum / "groundtruth.txt")

    def test_bad_rgb_line(self, tum: Path) -> None:
        write_text(tum / "rgb.txt", "abc rgb/x.png\n")
        with pytest.raises(DatasetError, match=r"non-numeric timestamp 'abc' \(line 1\)"):
            TumSequence(tum)


# --------------------------------------------------------------------------- NeRF

NERF_GL = pose((0.3, -0.2, 0.1), (1, 2, 3))


@pytest.fixture
def nerf(tmp_path: Path) -> Path:
    frames = [
        {"file_path": "./images/a", "transform_matrix": NERF_GL.tolist()},
        {"file_path": "images/b.png", "transform_matrix": NERF_GL[:3].tolist(), "fl_x": 30.0},
        {"file_path": "images/c.png", "transform_matrix": (2 * NERF_GL).tolist()},
    ]
    for name in ("a", "b", "c"):
        write_image(tmp_path / "images" / f"{name}.png", 16, 12)
    write_text(tmp_path / "transforms.json", json.dumps({
        "fl_x": 20.0, "fl_y": 21.0, "cx": 8.0, "cy": 6.0, "w": 16, "h": 12,
        "k1": 0.1, "p1": 0.01, "frames": frames}, indent=2))
    return tmp_path


class TestNerf:
    def test_smoke(self, nerf: Path) -> None:
        seq = NerfSequence(nerf)
        assert seq.num_frames == 3 and seq.timestamps_nominal and seq.describe()["metric"] is False
        table = seq.pose_table()
        assert table.indices.tolist() == [0, 1]
        np.testing.assert_allclose(table.timestamps, [0.0, 1.0])
        np.testing.assert_allclose(seq.up, [0, 0, 1])
        assert detect_format(nerf) == "nerf"
        assert detect_format(nerf / "transforms.json") == "nerf"

    def test_opengl_to_opencv(self, nerf: Path) -> None:
        T = NerfSequence(nerf).frame(0).pose
        np.testing.assert_allclose(T[:, 0], NERF_GL[:, 0], atol=1e-12)
        np.testing.assert_allclose(T[:, 1:3], -NERF_GL[:, 1:3], atol=1e-12)
        np.testing.assert_allclose(T[:, 3], NERF_GL[:, 3], atol=1e-12)

    def test_frames_and_intrinsics(self, nerf: Path) -> None:
        seq = NerfSequence(nerf / "transforms.json")
        assert [seq.frame(i).frame_id for i in (0, 1)] == ["images/a.png", "images/b.png"]
        assert seq.frame(0).image().shape == (12, 16, 3)
        assert seq.frame(0).intrinsics.to_dict() == {"fx": 20, "fy": 21, "cx": 8, "cy": 6,
                                                     "width": 16, "height": 12}
        assert seq.frame(1).intrinsics.fx == 30.0
        assert seq.describe()["distortion"] == {"k1": 0.1, "p1": 0.01}

    def test_scaled_matrix_skipped(self, nerf: Path) -> None:
        seq = NerfSequence(nerf)
        assert [(s.index, s.source) for s in seq.skipped] == [(2, "transforms.json:frames[2]")]

    def test_camera_angle_and_image_size(self, nerf: Path) -> None:
        d = json.loads((nerf / "transforms.json").read_text())
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            del d[key]
        d["camera_angle_x"] = 0.5
        write_text(nerf / "transforms.json", json.dumps(d))
        K = NerfSequence(nerf).intrinsics
        assert K.fx == pytest.approx(8 / np.tan(0.25)) and K.fy == K.fx
        assert (K.cx, K.cy, K.width, K.height) == (8, 6, 16, 12)

    def test_bad_json(self, nerf: Path) -> None:
        write_text(nerf / "transforms.json", '{\n "frames": [\n  {"file_path": "a",}\n ]\n}')
        with pytest.raises(DatasetError, match=r"invalid JSON.*\(line 3\)"):
            NerfSequence(nerf)

    def test_bad_matrix(self, nerf: Path) -> None:
        frames = [{"file_path": "a.png", "transform_matrix": [1]}]
        write_text(nerf / "transforms.json", json.dumps({"fl_x": 1, "w": 2, "h": 2,
                                                         "frames": frames}))
        with pytest.raises(DatasetError, match=r"frames\[0\]: 'transform_matrix' must be a 4x4"):
            NerfSequence(nerf)


# --------------------------------------------------------------------------- generic folder

FOLDER_POSES = [pose((0.1, 0.2, 0.3), (1, 2, 3)), pose((0, 0, 0), (0, 0, 0)),
                pose((-0.4, 0, 0.2), (0.5, -1, 2))]


def write_folder(root: Path, matrix: bool = False, timestamps: bool = True,
                 camera: dict[str, object] | None = None) -> None:
    """The generic layout: camera.json and poses.csv with three frames (the middle one bad)."""
    cols = (["r00", "r01", "r02", "t0", "r10", "r11", "r12", "t1", "r20", "r21", "r22", "t2"]
            if matrix else ["tx", "ty", "tz", "qx", "qy", "qz", "qw"])
    header = ["image", *(["timestamp"] if timestamps else []), "depth", *cols, "note"]
    rows = [",".join(header)]
    for i, T in enumerate(FOLDER_POSES):
        if matrix:
            values = (REFLECTION if i == 1 else T)[:3].ravel().tolist()
        else:
            q = [0, 0, 0, 0] if i == 1 else Rotation.from_matrix(T[:3, :3]).as_quat().tolist()
            values = [*T[:3, 3], *q]
        cells = [f"rgb/{i:04d}.png", *([f"{0.5 * i}"] if timestamps else []),
                 f"depth/{i:04d}.png" if i != 2 else "", *(f"{v:.15g}" for v in values), "x"]
        rows.append(",".join(cells))
        write_image(root / "rgb" / f"{i:04d}.png", 16, 12)
        write_depth(root / "depth" / f"{i:04d}.png", DEPTH_MM)
    write_text(root / "poses.csv", "\n".join(rows) + "\n")
    if camera is None:
        camera = {"fx": 20, "fy": 21, "cx": 8, "cy": 6, "width": 16, "height": 12,
                  "depth_scale": 0.0005, "up": [0, 0, 2], "mesh": "mesh.ply"}
        write_text(root / "mesh.ply", "ply\n")
    write_text(root / "camera.json", json.dumps(camera))


class TestFolder:
    def test_smoke_quaternions(self, tmp_path: Path) -> None:
        write_folder(tmp_path)
        seq = FolderSequence(tmp_path)
        assert seq.num_frames == 3 and not seq.timestamps_nominal and seq.has_depth
        table = seq.pose_table()
        assert table.indices.tolist() == [0, 2]
        np.testing.assert_allclose(table.timestamps, [0.0, 1.0])
        np.testing.assert_allclose(table.poses, [FOLDER_POSES[0], FOLDER_POSES[2]], atol=1e-12)
        assert [(s.index, s.source) for s in seq.skipped] == [(1, "poses.csv:3")]
        np.testing.assert_allclose(seq.up, [0, 0, 1])
        assert seq.scene_mesh_path == tmp_path / "mesh.ply"
        assert seq.intrinsics.to_dict() == {"fx": 20, "fy": 21, "cx": 8, "cy": 6,
                                            "width": 16, "height": 12}
        assert detect_format(tmp_path) == "folder"

    def test_frames_and_depth(self, tmp_path: Path) -> None:
        write_folder(tmp_path)
        seq = FolderSequence(tmp_path)
        frame = seq.frame(0)
        assert frame.frame_id == "rgb/0000.png" and frame.depth_scale == 0.0005
        depth = frame.depth()
        assert depth is not None
        np.testing.assert_allclose(depth[0], [np.nan, 0.75, 32.7675, 1.0], rtol=1e-6)
        assert seq.frame(2).depth() is None

    def test_matrix_columns_nominal_rate(self, tmp_path: Path) -> None:
        write_folder(tmp_path, matrix=True, timestamps=False,
                     camera={"fx": 20, "fy": 21, "cx": 8, "cy": 6, "width": 16, "height": 12,
                             "rate_hz": 10})
        seq = FolderSequence(tmp_path)
        assert seq.timestamps_nominal and seq.up is None and seq.scene_mesh_path is None
        np.testing.assert_allclose(seq.pose_table().timestamps, [0.0, 0.2])
        np.testing.assert_allclose(seq.pose_table().poses[1], FOLDER_POSES[2], atol=1e-12)
        assert "determinant" in seq.skipped[0].reason
        assert seq.describe()["nominal_rate_hz"] == 10

    @pytest.mark.parametrize("text", ["20 21 8 6\n", "20 0 8\n0 21 6\n0 0 1\n"])
    def test_intrinsics_txt(self, tmp_path: Path, text: str) -> None:
        write_folder(tmp_path, camera={})
        write_text(tmp_path / "intrinsics.txt", text)
        seq = FolderSequence(tmp_path)
        assert seq.intrinsics.to_dict() == {"fx": 20, "fy": 21, "cx": 8, "cy": 6,
                                            "width": 16, "height": 12}
        assert seq.timestamps_nominal is False and seq.frame(0).depth_scale == 0.001

    def test_non_numeric_cell(self, tmp_path: Path) -> None:
        write_folder(tmp_path)
        lines = (tmp_path / "poses.csv").read_text().splitlines()
        lines[2] = lines[2].replace("depth/0001.png,", "depth/0001.png,abc", 1)
        write_text(tmp_path / "poses.csv", "\n".join(lines) + "\n")
        with pytest.raises(DatasetError, match=r"non-numeric value 'abc.*' \(line 3\)") as info:
            FolderSequence(tmp_path)
        assert info.value.path == str(tmp_path / "poses.csv")

    @pytest.mark.parametrize(("header", "match"), [
        ("name,tx,ty,tz,qx,qy,qz,qw", "no 'image' column"),
        ("image,tx,ty,tz", "needs the pose columns"),
    ])
    def test_bad_header(self, tmp_path: Path, header: str, match: str) -> None:
        write_folder(tmp_path)
        write_text(tmp_path / "poses.csv", header + "\n")
        with pytest.raises(DatasetError, match=match):
            FolderSequence(tmp_path)

    def test_no_intrinsics(self, tmp_path: Path) -> None:
        write_folder(tmp_path, camera={"rate_hz": 5})
        with pytest.raises(DatasetError, match="no intrinsics"):
            FolderSequence(tmp_path)


# --------------------------------------------------------------------------- detection


class TestDetect:
    def test_formats(self) -> None:
        assert set(FORMATS) == {"7scenes", "scannet", "kitti", "tum", "nerf", "folder", "rosbag"}

    def test_unknown_layout(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match=r"looked for transforms\.json") as info:
            detect_format(tmp_path)
        assert "frame-XXXXXX.pose.txt (7scenes)" in str(info.value)

    def test_missing_path(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match="does not exist"):
            open_sequence(tmp_path / "nope")

    def test_unknown_format(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match="known: auto, 7scenes, scannet"):
            open_sequence(tmp_path, format="colmap")

    def test_open_with_options(self, kitti: tuple[Path, NDArray[np.float64]]) -> None:
        seq = open_sequence(kitti[0], camera=0)
        assert isinstance(seq, KittiSequence) and seq.camera == 0
        with pytest.raises(DatasetError, match="bad option for format 'kitti'"):
            open_sequence(kitti[0], colour=True)

    def test_select_frames(self) -> None:
        idx = np.array([0, 1, 2, 4, 5, 7])
        table = PoseTable(np.tile(np.eye(4), (6, 1, 1)), idx / 10.0, idx)
        assert table.select(slice(1, 5)).indices.tolist() == [1, 2, 4]
        assert table.select(slice(None, None, 2)).indices.tolist() == [0, 2, 4]
        assert table.select(slice(-3, None)).indices.tolist() == [5, 7]
        np.testing.assert_allclose(table.select(slice(4, None)).timestamps, [0.4, 0.5, 0.7])


# --------------------------------------------------------------------------- real data


def optical_axes_focus(poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least-squares point closest to all optical axes (centre + s * z)."""
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    P = np.eye(3) - np.einsum("ni,nj->nij", axes, axes)
    return np.linalg.solve(P.sum(axis=0), np.einsum("nij,nj->i", P, centres))


@pytest.mark.realdata
class TestRealData:
    def test_redkitchen(self, redkitchen: Path) -> None:
        seq = open_sequence(redkitchen)
        assert isinstance(seq, SevenScenesSequence)
        table = seq.pose_table()
        assert seq.num_frames == 1000 and len(table.indices) == 1000 and not seq.skipped
        assert all(p is None for p in pose_problems(table.poses))
        np.testing.assert_allclose(np.diff(table.timestamps), 1 / 30)
        up = seq.up
        assert up is not None
        # An upright handheld camera: image down (camera y) points along -up in every frame.
        assert (table.poses[:, :3, 1] @ up).max() < -0.7
        assert (table.poses[:, :3, 1] @ up).mean() < -0.85
        frame = seq.frame(0)
        assert frame.frame_id == "frame-000000.color.jpg" and frame.image().shape == (480, 640, 3)
        depth = frame.depth()
        assert depth is not None and 0.5 < float(np.nanmedian(depth)) < 4.0

    def test_nerf_fox(self, nerf_fox: Path) -> None:
        seq = open_sequence(nerf_fox)
        assert isinstance(seq, NerfSequence)
        poses = seq.pose_table().poses
        assert seq.num_frames == 67 and len(poses) == 67
        focus = optical_axes_focus(poses)
        depth = np.einsum("ni,ni->n", focus - poses[:, :3, 3], poses[:, :3, 2])
        offset = np.linalg.norm(focus - poses[:, :3, 3], axis=1)
        assert (depth > 0).all() and (depth / offset > 0.95).mean() > 0.9
        up = seq.up
        assert up is not None and (poses[:, :3, 1] @ up).max() < -0.8
        assert seq.frame(0).intrinsics.height == 1920
