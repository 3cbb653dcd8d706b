"""ROS bags in: bags written with rosbags' own writers from a generated world build the same map
as the world's folder; the tf tree is composed and interpolated; bad bags are one line, exit 2."""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("rosbags")

from epg.cli.main import main
from epg.data.bagwrite import BagRecipe, write_bag
from epg.data.detect import detect_format, open_sequence
from epg.data.folder import FolderSequence
from epg.data.options import ReaderOptions
from epg.data.rosbag import OPTICAL_IN_BODY, Bag, RosbagSequence, bag_summary, parse_tf, parse_tf_batch
from epg.data.tftree import SampledPoses, TfError, TfTree
from epg.errors import DatasetError
from epg.geometry.poses import pose_errors
from epg.mapping.builder import BuildConfig, SequenceInput, build_map

BAGS = {"ros1-raw": ("w.bag", BagRecipe(storage="rosbag1")),
        "ros2-sqlite3-jpeg": ("w_sqlite3", BagRecipe(storage="sqlite3", compressed=True)),
        "ros2-mcap-bgr8": ("w_mcap", BagRecipe(storage="mcap", encoding="bgr8"))}
SHORT = slice(0, 40)


@pytest.fixture(scope="session")
def walk(small_world: Path) -> FolderSequence:
    return FolderSequence(small_world / "walk1")


@pytest.fixture(scope="session")
def bags(walk: FolderSequence, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("bags")
    return {key: write_bag(walk, out / name, recipe) for key, (name, recipe) in BAGS.items()}


@pytest.fixture(scope="session")
def bad_bags(walk: FolderSequence, bags: dict[str, Path],
             tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short bag per user mistake, and truncated copies of each storage."""
    out = tmp_path_factory.mktemp("bad")
    recipes = {"unsupported-encoding": BagRecipe(encoding="yuv422", frames=SHORT),
               "no-camera-info": BagRecipe(camera_info=False, frames=SHORT),
               "never-connects": BagRecipe(mount=False, frames=SHORT),
               "depth-unmatched": BagRecipe(depth_offset_s=5.0, frames=SHORT),
               "two-colour-topics": BagRecipe(extra_image_topic=True, frames=SHORT)}
    made = {k: write_bag(walk, out / f"{k}.bag", r) for k, r in recipes.items()}
    made["no-image-topic"] = _without_images(walk, out / "no-image.bag")
    data = bags["ros1-raw"].read_bytes()
    (out / "truncated.bag").write_bytes(data[: len(data) // 2])
    made["truncated-ros1"] = out / "truncated.bag"
    for key, folder in (("truncated-mcap", bags["ros2-mcap-bgr8"]),
                        ("truncated-sqlite3", bags["ros2-sqlite3-jpeg"])):
        copy = out / key
        copy.mkdir()
        for f in folder.iterdir():
            blob = f.read_bytes()
            (copy / f.name).write_bytes(blob if f.suffix == ".yaml" else blob[: len(blob) // 3])
        made[key] = copy
    return made


def _without_images(walk: FolderSequence, path: Path) -> Path:
    """A bag with tf and camera_info only."""
    from rosbags.rosbag1 import Writer

    from epg.data.rosbag import bag_typestore

    store = bag_typestore(True)
    T = store.types
    stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
    tf = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="odom"), child_frame_id="base_link",
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))])
    with Writer(path) as w:
        c = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        w.write(c, 1_000_000_000, store.serialize_ros1(tf, "tf2_msgs/msg/TFMessage"))
    return path


def _node_poses(sequence: object) -> np.ndarray:
    graph, _ = build_map([SequenceInput(sequence)], {}, BuildConfig(), progress=False)  # type: ignore[arg-type]
    return graph.poses


def _one_line_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


class TestTfTree:
    def test_interpolation_reproduces_a_smooth_motion_at_another_rate_and_phase(self) -> None:
        def truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return np.stack([0.5 * t, np.sin(t), 0 * t], 1), Rotation.from_rotvec(
                np.stack([0 * t, 0 * t, 0.8 * t], 1)).as_quat()

        tf_t = np.arange(0.0, 10.0, 0.01) + 0.003
        p, q = truth(tf_t)
        link = SampledPoses.from_samples(tf_t, p, q)
        cam_t = np.arange(0.1, 9.9, 1 / 30)
        T, ok = link.at(cam_t)
        assert ok.all()
        p_true, q_true = truth(cam_t)
        assert np.abs(T[:, :3, 3] - p_true).max() < 1e-4
        angle = (Rotation.from_matrix(T[:, :3, :3]) * Rotation.from_quat(q_true).inv()).magnitude()
        assert angle.max() < 1e-9
        _, outside = link.at(np.array([-1.0, 20.0]))
        assert not outside.any()

    def test_chain_through_static_and_dynamic_links(self) -> None:
        q0 = [0.0, 0.0, 0.0, 1.0]
        tree = TfTree.from_transforms(
            static=[("base", "cam", [0.0, 0.0, 1.0, *q0]), ("map", "odom", [10.0, 0.0, 0.0, *q0])],
            dynamic=[(0.0, "odom", "base", [0.0, 0.0, 0.0, *q0]),
                     (1.0, "odom", "base", [2.0, 0.0, 0.0, *q0])])
        T, ok, why = tree.lookup("map", "cam", np.array([0.5, 2.0]))
        assert ok.tolist() == [True, False]
        np.testing.assert_allclose(T[0, :3, 3], [11.0, 0.0, 1.0])
        assert "odom -> base" in why[1]
        T_back, _, _ = tree.lookup("cam", "map", np.array([0.5]))
        np.testing.assert_allclose(T_back[0] @ T[0], np.eye(4), atol=1e-12)

    def test_frames_that_never_connect_are_named(self) -> None:
        q0 = [0.0, 0.0, 0.0, 1.0]
        tree = TfTree.from_transforms([("a", "b", [0, 0, 0, *q0]), ("c", "d", [0, 0, 0, *q0])], [])
        with pytest.raises(TfError, match="'a' and 'd' never connect"):
            tree.lookup("a", "d", np.zeros(1))
        with pytest.raises(TfError, match="two parents"):
            TfTree.from_transforms([("a", "b", [0, 0, 0, *q0]), ("c", "b", [0, 0, 0, *q0])], [])


Q0 = (0.0, 0.0, 0.0, 1.0)


class TestTfRefusals:
    """A tf tree that is not one (a cycle, a frame its own parent) or a rotation that is not
    one (a quaternion far from unit norm) is refused, naming what is wrong."""

    @pytest.mark.parametrize("links, cycle", [
        ([("a", "b"), ("b", "c"), ("c", "a")], "cycle: a -> b -> c -> a"),
        ([("c", "a"), ("a", "b"), ("b", "c")], "cycle: a -> b -> c -> a"),
        ([("odom", "odom")], "cycle: odom -> odom"),
        ([("odom", "base"), ("base", "odom")], "cycle: base -> odom -> base"),
        ([("map", "odom"), ("odom", "base"), ("base", "odom")], "two parents"),
    ])
    def test_a_cycle_is_named(self, links: list[tuple[str, str]], cycle: str) -> None:
        static = [(parent, child, [0.0, 0.0, 0.0, *Q0]) for parent, child in links[1:]]
        dynamic = [(0.0, *links[0], [0.0, 0.0, 0.0, *Q0]), (1.0, *links[0], [0.0, 0.0, 0.0, *Q0])]
        with pytest.raises(TfError, match=cycle):
            TfTree.from_transforms(static, dynamic)

    @pytest.mark.parametrize("scale", [2.0, 0.5, 1.06])
    def test_a_scaled_quaternion_is_refused(self, scale: float) -> None:
        q = [v * scale for v in Q0]
        with pytest.raises(TfError, match=r"base -> cam \(static\) has a quaternion of norm"):
            TfTree.from_transforms([("base", "cam", [0.0, 0.0, 0.0, *q])], [])
        with pytest.raises(TfError, match=r"odom -> base at 1\.000 s has a quaternion of norm"):
            TfTree.from_transforms([], [(0.0, "odom", "base", [0.0, 0.0, 0.0, *Q0]),
                                        (1.0, "odom", "base", [0.0, 0.0, 0.0, *q])])

    def test_a_nearly_unit_quaternion_is_normalised(self) -> None:
        tree = TfTree.from_transforms([("base", "cam", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.03])], [])
        np.testing.assert_allclose(tree.static["cam"][:3, :3], np.eye(3), atol=1e-12)

    def test_the_folder_reader_and_tf_share_one_rule(self) -> None:
        from epg.data import folder, tftree
        from epg.geometry import poses

        assert folder.quaternions_off_unit is poses.quaternions_off_unit is tftree.quaternions_off_unit

    def test_a_deep_chain_is_walked_without_recursion(self) -> None:
        from epg.data.rosbag import tf_tree_lines

        chain = [(f"f{i}", f"f{i + 1}", [0.0, 0.0, 0.1, *Q0]) for i in range(3000)]
        tree = TfTree.from_transforms(chain, [])
        lines = tf_tree_lines(tree)
        assert len(lines) == 3001 and lines[0] == "f0"
        assert lines[-1].endswith("└─ f3000  (static)")
        T, ok, _ = tree.lookup("f0", "f3000", np.zeros(1))
        assert ok.all() and T[0, 2, 3] == pytest.approx(300.0)


def _camera_info(K: list[float], D: list[float], size: tuple[int, int] = (64, 48)) -> object:
    from types import SimpleNamespace

    P = [*K[:3], 0.0, *K[3:6], 0.0, *K[6:], 0.0]
    return SimpleNamespace(k=K, p=P, d=D, width=size[0], height=size[1], distortion_model="plumb_bob")


class TestCameraInfoRefusals:
    K: ClassVar[list[float]] = [40.0, 0.0, 32.0, 0.0, 40.0, 24.0, 0.0, 0.0, 1.0]

    def camera(self, K: list[float], D: list[float]) -> object:
        from epg.data.rosbag import CameraModel

        return CameraModel.from_camera_info(_camera_info(K, D), "/camera/color/camera_info",
                                          "/camera/color/image_raw", (64, 48), Path("x.bag"))

    def test_a_plausible_camera_is_kept(self) -> None:
        camera = self.camera(self.K, [0.05, -0.01, 0.0, 0.0, 0.0])
        assert 20 < camera.intrinsics.fx < 80  # type: ignore[attr-defined]

    @pytest.mark.parametrize("value", [float("nan"), float("inf")])
    def test_non_finite_distortion_is_refused(self, value: float) -> None:
        with pytest.raises(DatasetError, match="non-finite distortion coefficients"):
            self.camera(self.K, [value, 0.0, 0.0, 0.0, 0.0])

    def test_a_distortion_that_breaks_the_undistorted_camera_is_refused(self) -> None:
        with pytest.raises(DatasetError, match=r"undistorting with D .* gives an unusable camera"):
            self.camera(self.K, [1e10, 0.0, 0.0, 0.0, 0.0])

    @pytest.mark.parametrize("fx", [1e300, 1e-3, 0.5, 1e5])
    def test_an_implausible_focal_length_is_refused(self, fx: float) -> None:
        K = [fx, *self.K[1:]]
        with pytest.raises(DatasetError, match=r"unusable K: fx .* implausible for a 64x48 image"):
            self.camera(K, [0.0] * 5)


class TestBagReader:
    @pytest.mark.parametrize("key", list(BAGS))
    def test_same_nodes_as_the_folder(self, key: str, bags: dict[str, Path], walk: FolderSequence) -> None:
        seq = open_sequence(bags[key])
        assert seq.format_name == "rosbag" and seq.num_frames == walk.num_frames
        assert not seq.skipped and seq.has_depth
        want, got = _node_poses(walk), _node_poses(seq)
        assert len(got) == len(want)
        dxyz, dang = pose_errors(got, want)
        assert dxyz.max() < 0.01 and dang.max() < 0.5

    @pytest.mark.parametrize("key", list(BAGS))
    def test_pixels_and_depth_decoded_on_demand(self, key: str, bags: dict[str, Path],
                                                walk: FolderSequence) -> None:
        seq = open_sequence(bags[key])
        for i in (0, 123, 399):
            got, want = seq.frame(i), walk.frame(i)
            err = np.abs(got.image().astype(int) - want.image().astype(int)).mean()
            assert err < (3.0 if "jpeg" in key else 1e-9)
            depth, truth = got.depth(), want.depth()
            assert depth is not None and truth is not None
            np.testing.assert_allclose(depth, truth, atol=1e-6)
            assert got.frame_id.startswith("/camera/color/image_raw")
            assert abs(got.timestamp - 1_700_000_000.0 - want.timestamp) < 1e-5

    def test_pose_pass_decodes_no_pixels(self, bags: dict[str, Path],
                                         monkeypatch: pytest.MonkeyPatch) -> None:
        import epg.data.rosbag as rosbag

        def refuse(*args: object) -> None:
            raise AssertionError("pixels decoded during the pose pass")

        for name in ("decode_colour", "decode_depth"):
            monkeypatch.setattr(rosbag, name, refuse)
        for path in bags.values():
            assert len(RosbagSequence(path).pose_table()) == 400

    @pytest.mark.parametrize("key", list(BAGS))
    def test_tf_wire_parser_equals_rosbags(self, key: str, bags: dict[str, Path]) -> None:
        with Bag(bags[key]) as bag:
            raws = [raw for _, _, raw in bag.messages(["/tf"])]
            static_raws = [raw for _, _, raw in bag.messages(["/tf_static"])]
            blocks, rest = parse_tf_batch(raws + static_raws, not bag.ros1)
            assert len(blocks) == 1 and len(rest) == 1  # /tf in one block, the static message alone
            parent, child, stamps, values = blocks[0]
            assert (parent, child) == ("odom", "base_link") and len(stamps) == len(raws)
            for k in (0, 1, len(stamps) - 1):
                t = bag.decode("/tf", raws[k]).transforms[0]
                want = [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z,
                        t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
                        t.transform.rotation.w]
                np.testing.assert_array_equal(values[k], want)
                assert abs(stamps[k] - (t.header.stamp.sec + t.header.stamp.nanosec * 1e-9)) < 1e-6
            static = parse_tf(rest[0], not bag.ros1)
            assert [(p, c) for _, p, c, _ in static] == [("camera_link", "camera_color_optical_frame"),
                                                         ("base_link", "camera_link")]

    def test_detected_and_picklable(self, bags: dict[str, Path]) -> None:
        assert detect_format(bags["ros1-raw"]) == "rosbag"
        assert detect_format(bags["ros2-sqlite3-jpeg"]) == "rosbag"
        mcap = next(bags["ros2-mcap-bgr8"].glob("*.mcap"))
        assert detect_format(mcap) == "rosbag"
        seq = open_sequence(mcap)
        clone = pickle.loads(pickle.dumps(seq))
        np.testing.assert_array_equal(clone.frame(7).image(), seq.frame(7).image())

    def test_pose_topic_and_body_frame(self, walk: FolderSequence, tmp_path: Path) -> None:
        odom = write_bag(walk, tmp_path / "odom.bag", BagRecipe(odometry=True, frames=SHORT))
        seq = open_sequence(odom)
        assert seq.pose_topic == "/odom"
        truth = walk.pose_table().select(SHORT)
        dxyz, dang = pose_errors(seq.pose_table().poses, truth.poses)
        assert dxyz.max() < 0.01 and dang.max() < 0.5
        with pytest.raises(DatasetError, match="is an optical frame"):
            open_sequence(odom, reader_options=ReaderOptions(camera_frame_is_body=True))
        body = write_bag(walk, tmp_path / "body.bag", BagRecipe(optical_frame="camera_color_frame",
                                                                frames=SHORT))
        as_is = open_sequence(body)
        assert any("not an *_optical_frame" in n for n in as_is.notes)
        rotated = open_sequence(body, reader_options=ReaderOptions(camera_frame_is_body=True))
        np.testing.assert_allclose(rotated.pose_table().poses,
                                   as_is.pose_table().poses @ OPTICAL_IN_BODY, atol=1e-12)

    def test_distortion_is_undistorted_with_opencv(self, walk: FolderSequence, tmp_path: Path) -> None:
        import cv2

        D = (0.12, -0.05, 0.001, -0.002, 0.0)
        bag = write_bag(walk, tmp_path / "distorted.bag", BagRecipe(distortion=D, frames=SHORT))
        seq = open_sequence(bag)
        assert seq.camera_distortion.startswith("plumb_bob distortion")
        assert seq.camera_origin == "camera_info /camera/color/camera_info"
        i, k = seq.intrinsics, walk.intrinsics
        K = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1.0]])
        new_K = np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])
        assert not np.allclose(new_K, K)
        want = cv2.undistort(walk.frame(3).image(), K, np.array(D), None, new_K)
        got = seq.frame(3).image()
        assert got.shape == want.shape and np.abs(got.astype(int) - want.astype(int)).mean() < 2.0

    def test_options_refused_for_other_formats(self, walk: FolderSequence) -> None:
        with pytest.raises(DatasetError, match="--image-topic applies to ROS bags"):
            open_sequence(walk.root, reader_options=ReaderOptions(image_topic="/x"))
        with pytest.raises(DatasetError, match="unknown reader option"):
            ReaderOptions.from_dict({"image_topc": "/x"})


class TestBagCli:
    def test_build_info_nodes_and_bag_info(self, bags: dict[str, Path], walk: FolderSequence,
                                           tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "bag.epg"
        assert main(["build", str(bags["ros1-raw"]), "-o", str(out)]) == 0
        err = capsys.readouterr().err
        assert "image /camera/color/image_raw (the only colour topic)" in err
        assert "fixed frame 'odom'" in err
        assert main(["info", str(out), "--nodes", "--json"]) == 0
        nodes = json.loads(capsys.readouterr().out)["node_list"]
        assert len(nodes) == len(_node_poses(walk))
        assert set(nodes[0]) == {"node", "position", "yaw_deg", "pitch_deg", "timestamp", "sequence",
                                 "frame"}
        assert nodes[0]["frame"].startswith("/camera/color/image_raw@17")
        assert main(["bag", "info", str(bags["ros2-mcap-bgr8"]), "--json"]) == 0
        summary = json.loads(capsys.readouterr().out)
        rates = {t["topic"]: t["rate_hz"] for t in summary["topics"]}
        assert abs(rates["/tf"] - 100.0) < 1 and abs(rates["/camera/color/image_raw"] - 30.0) < 1
        assert summary["build"]["camera_info_topic"] == "/camera/color/camera_info"
        assert summary["tf"]["tree"][0] == "odom"
        assert main(["bag", "info", str(bags["ros1-raw"])]) == 0
        assert "└─ base_link" in capsys.readouterr().out

    def test_bags_wherever_a_dataset_works(self, bags: dict[str, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
        bag = str(bags["ros2-sqlite3-jpeg"])
        out = tmp_path / "m.epg"
        assert main(["build", bag, "-o", str(out), "--quiet"]) == 0
        assert main(["cloud", bag, "-o", str(tmp_path / "c.npz"), "--every", "20"]) == 0
        assert main(["locate", str(out), "--sequence", bag, "--frames", "100:130", "--stride", "10",
                     "--truth", "--json"]) == 0
        assert "error_m" in json.loads(capsys.readouterr().out)
        assert main(["fit-vocab", bag, "-o", str(tmp_path / "v.safetensors"), "--localization",
                     "rootsift-vlad", "--images", "12"]) == 0
        from epg.eval.protocol import _open

        seq = _open({"path": Path(bag).name, "format": "rosbag",
                     "options": {"depth_topic": "none"}}, Path(bag).parent)
        assert not seq.has_depth

    @pytest.mark.parametrize(("key", "message"), [
        ("truncated-ros1", "cannot read bag"),
        ("truncated-mcap", "cannot read bag"),
        ("truncated-sqlite3", "cannot read bag"),
        ("no-image-topic", "no colour image topic"),
        ("unsupported-encoding", "encoding 'yuv422'"),
        ("no-camera-info", "no camera_info topic"),
        ("never-connects", "'odom' and 'camera_color_optical_frame' never connect"),
        ("depth-unmatched", "depth without matching stamps"),
        ("two-colour-topics", "pass --image-topic"),
    ])
    def test_bad_bags_are_one_line(self, key: str, message: str, bad_bags: dict[str, Path],
                                   tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "x.epg"
        err = _one_line_error(["build", str(bad_bags[key]), "-o", str(out), "--quiet"], capsys)
        assert message in err and str(bad_bags[key]) in err
        assert not out.exists()

    @pytest.mark.parametrize("links, flags, message", [
        ([("camera_color_optical_frame", "odom", (0.0, 0.0, 0.0, *Q0))], [],
         "cycle: base_link -> camera_link -> camera_color_optical_frame -> odom -> base_link"),
        ([("camera_color_optical_frame", "odom", (0.0, 0.0, 0.0, *Q0))], ["--fixed-frame", "base_link"],
         "cycle: base_link -> camera_link"),
        ([("odom", "odom", (0.0, 0.0, 0.0, *Q0))], [], "cycle: odom -> odom"),
        ([("base_link", "lidar", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0))], [],
         "base_link -> lidar (static) has a quaternion of norm 2"),
    ])
    def test_bad_tf_is_refused(self, walk: FolderSequence, tmp_path: Path, links: list, flags: list[str],
                               message: str, capsys: pytest.CaptureFixture[str]) -> None:
        bag = write_bag(walk, tmp_path / "tf.bag", BagRecipe(frames=SHORT, depth=False,
                                                             extra_static_tf=tuple(links)))
        out = tmp_path / "x.epg"
        err = _one_line_error(["build", str(bag), "-o", str(out), "--quiet", *flags], capsys)
        assert message in err, err
        assert not out.exists()
        _one_line_error(["bag", "info", str(bag)], capsys)

    def test_bag_info_on_a_tf_chain_1200_frames_deep(self, walk: FolderSequence, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
        chain = tuple((("base_link" if i == 0 else f"link{i - 1}"), f"link{i}", (0.0, 0.0, 0.01, *Q0))
                      for i in range(1200))
        bag = write_bag(walk, tmp_path / "deep.bag", BagRecipe(frames=SHORT, depth=False,
                                                               extra_static_tf=chain))
        assert main(["bag", "info", str(bag)]) == 0
        out = capsys.readouterr().out
        assert "link1199" in out and "internal error" not in out

    def test_flags_resolve_a_choice(self, bad_bags: dict[str, Path], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
        bag = str(bad_bags["two-colour-topics"])
        err = _one_line_error(["build", bag, "-o", str(tmp_path / "a.epg")], capsys)
        assert "/camera/infra1/image_rect_raw (mono8)" in err
        assert main(["build", bag, "-o", str(tmp_path / "a.epg"), "--quiet",
                     "--image-topic", "/camera/color/image_raw"]) == 0
        assert main(["build", str(bad_bags["depth-unmatched"]), "-o", str(tmp_path / "b.epg"),
                     "--quiet", "--depth-tolerance", "6"]) == 0
        summary = bag_summary(bad_bags["never-connects"])
        assert "never connect" in summary["build_error"]
