"""Write a posed sequence as a robot's ROS bag (ROS 1 `.bag`, ROS 2 sqlite3 or MCAP) with rosbags.

What a robot would record: colour images (raw or JPEG), registered depth (`16UC1` mm), a
camera_info, and a tf tree `odom -> base_link` (dynamic, at its own rate and phase) ->
`camera_link` -> `camera_color_optical_frame` (static mount), such that the composed tf at each
image stamp is the sequence's pose. The tests and the bag benchmark use it to check that a map
built from the bag equals the map built from the sequence; users can use it to try `epg build`
on a bag.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from epg.data.frame import PosedSequence
from epg.data.rosbag import bag_typestore
from epg.data.tftree import SampledPoses
from epg.errors import DatasetError
from epg.geometry.poses import tum_to_matrix

STORAGES = ("rosbag1", "sqlite3", "mcap")
MOUNT_BASE_CAMERA_LINK = (0.20, 0.0, 0.35, 0.0, 0.0871557, 0.0, 0.9961947)
"""base_link -> camera_link: 20 cm ahead, 35 cm up, pitched down 10 degrees (x y z qx qy qz qw)."""
CAMERA_LINK_OPTICAL = (0.0, 0.015, 0.0, -0.5, 0.5, -0.5, 0.5)
"""camera_link -> camera_color_optical_frame: the REP-103 body-to-optical rotation, 1.5 cm left."""


@dataclass(frozen=True)
class BagRecipe:
    """What the bag holds and how the robot publishes it."""

    storage: str = "rosbag1"
    compressed: bool = False
    """JPEG (`CompressedImage` on IMAGE_TOPIC/compressed) instead of raw `rgb8`."""
    encoding: str = "rgb8"
    """Raw image encoding written (rgb8, bgr8, mono8, rgba8, bgra8; others as given, for tests)."""
    depth: bool = True
    depth_offset_s: float = 0.0
    """Shift of the depth header stamps from the colour ones."""
    camera_info: bool = True
    distortion: tuple[float, ...] = ()
    """plumb_bob D written in camera_info (images are written as given)."""
    tf_rate_hz: float = 100.0
    tf_phase_s: float = 0.003
    """First odom -> base_link sample, after the first image stamp minus 0.05 s."""
    mount: bool = True
    """Publish base_link -> camera_link; without it the chain never connects."""
    odometry: bool = False
    """Publish odom -> base_link as nav_msgs/Odometry on /odom instead of on /tf."""
    extra_image_topic: bool = False
    """A second colour topic (an infrared camera), so that the image topic must be named."""
    start_s: float = 1_700_000_000.0
    latency_s: float = 0.004
    """Bag (receive) time after the header stamp."""
    image_topic: str = "/camera/color/image_raw"
    depth_topic: str = "/camera/aligned_depth_to_color/image_raw"
    camera_info_topic: str = "/camera/color/camera_info"
    optical_frame: str = "camera_color_optical_frame"
    frames: slice | None = None
    mount_base_camera: tuple[float, ...] = field(default=MOUNT_BASE_CAMERA_LINK)
    extra_static_tf: tuple[tuple[str, str, tuple[float, ...]], ...] = ()
    """More /tf_static links (parent, child, x y z qx qy qz qw), written as given (the tests'
    cycles, deep chains and scaled quaternions)."""


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


class _Messages:
    """Message constructors of one typestore (ROS 1 headers have a `seq`)."""

    def __init__(self, ros1: bool) -> None:
        self.store = bag_typestore(ros1)
        self.ros1 = ros1
        self.T = self.store.types
        self.seq = 0

    def header(self, stamp_ns: int, frame: str) -> Any:
        time = self.T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000,
                                                    nanosec=stamp_ns % 1_000_000_000)
        self.seq += 1
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=self.seq, stamp=time, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=time, frame_id=frame)

    def image(self, stamp_ns: int, frame: str, pixels: NDArray[Any], encoding: str) -> Any:
        h, w = pixels.shape[:2]
        data = np.ascontiguousarray(pixels).reshape(-1).view(np.uint8)
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, frame), height=h, width=w, encoding=encoding,
            is_bigendian=0, step=data.size // h, data=data)

    def compressed(self, stamp_ns: int, frame: str, rgb: NDArray[np.uint8]) -> Any:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, frame), format="rgb8; jpeg compressed bgr8",
            data=np.asarray(buf, np.uint8).reshape(-1))

    def camera_info(self, stamp_ns: int, frame: str, K: NDArray[np.float64], size: tuple[int, int],
                    distortion: tuple[float, ...]) -> Any:
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                         do_rectify=False)
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        d = np.asarray(distortion or (0.0,) * 5, np.float64)
        values = dict(zip(names, (d, K.reshape(-1), np.eye(3).reshape(-1), P.reshape(-1))))
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp_ns, frame), height=size[1], width=size[0],
            distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **values)

    def tf(self, links: list[tuple[int, str, str, NDArray[np.float64]]],
           raw: Sequence[tuple[int, str, str, tuple[float, ...]]] = ()) -> Any:
        """A TFMessage of `links` (4x4 transforms) and `raw` links (x y z qx qy qz qw as given)."""
        values = [(stamp_ns, parent, child, (*T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()))
                  for stamp_ns, parent, child, T in links] + list(raw)
        transforms = []
        for stamp_ns, parent, child, (x, y, z, qx, qy, qz, qw) in values:
            transforms.append(self.T["geometry_msgs/msg/TransformStamped"](
                header=self.header(stamp_ns, parent), child_frame_id=child,
                transform=self.T["geometry_msgs/msg/Transform"](
                    translation=self.T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                    rotation=self.T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))))
        return self.T["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def odometry(self, stamp_ns: int, parent: str, child: str, T: NDArray[np.float64]) -> Any:
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        pose = self.T["geometry_msgs/msg/Pose"](
            position=self.T["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            orientation=self.T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        zero = self.T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return self.T["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            pose=self.T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=self.T["geometry_msgs/msg/TwistWithCovariance"](
                twist=self.T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                covariance=np.zeros(36)))

    def serialize(self, msg: Any, msgtype: str) -> Any:
        return (self.store.serialize_ros1(msg, msgtype) if self.ros1
                else self.store.serialize_cdr(msg, msgtype))


def _open_writer(path: Path, storage: str) -> Any:
    if storage == "rosbag1":
        from rosbags.rosbag1 import Writer

        return Writer(path)
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    return Writer2(path, version=9, storage_plugin=plugin)


def base_trajectory(times: NDArray[np.float64], poses: NDArray[np.float64],
                    query: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses interpolated at `query` (clamped to the span), as the reader interpolates tf."""
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    return SampledPoses.from_samples(times, poses[:, :3, 3], quats).at(np.clip(query, times[0], times[-1]))[0]


def write_bag(sequence: PosedSequence, path: str | Path, recipe: BagRecipe = BagRecipe(),
              image: Callable[[int], NDArray[np.uint8]] | None = None) -> Path:
    """Write the usable frames of `sequence` (its `recipe.frames`) as a bag at `path`.

    `image(i)` replaces the sequence's pixels of frame `i` (e.g. small images for benchmarks);
    depth then is left out.
    """
    if recipe.storage not in STORAGES:
        raise DatasetError(f"unknown bag storage '{recipe.storage}' (known: {', '.join(STORAGES)})")
    path = Path(path)
    table = sequence.pose_table().select(recipe.frames)
    if len(table) < 2:
        raise DatasetError("a bag needs at least 2 frames with poses", sequence.root)
    m = _Messages(recipe.storage == "rosbag1")
    stamps = recipe.start_s + table.timestamps - table.timestamps[0]
    events = _tf_events(m, recipe, stamps, table.poses)
    events += _frame_events(m, sequence, recipe, stamps, table.indices.tolist(), image)
    events.sort(key=lambda e: e[0])
    _write_events(path, recipe.storage, m, events)
    return path


Event = tuple[int, str, Any, str]
"""(receive time ns, topic, message, message type)."""


def _tf_events(m: _Messages, recipe: BagRecipe, stamps: NDArray[np.float64],
               poses: NDArray[np.float64]) -> list[Event]:
    """The static camera mount and the odometry (tf or /odom) at the recipe's rate."""
    T_base_link = tum_to_matrix(recipe.mount_base_camera)
    T_link_opt = tum_to_matrix(CAMERA_LINK_OPTICAL)
    T_base_opt = T_base_link @ T_link_opt
    tf_times = np.arange(stamps[0] - 0.05 + recipe.tf_phase_s, stamps[-1] + 0.05, 1.0 / recipe.tf_rate_hz)
    T_odom_base = base_trajectory(stamps, poses, tf_times) @ np.linalg.inv(T_base_opt)
    events: list[Event] = []
    statics = [(_ns(stamps[0]), "camera_link", recipe.optical_frame, T_link_opt)]
    if recipe.mount:
        statics.append((_ns(stamps[0]), "base_link", "camera_link", T_base_link))
    extra = [(_ns(stamps[0]), parent, child, tuple(map(float, values)))
             for parent, child, values in recipe.extra_static_tf]
    events.append((_ns(stamps[0]) - 100_000_000, "/tf_static", m.tf(statics, extra),
                   "tf2_msgs/msg/TFMessage"))
    for t, T in zip(tf_times, T_odom_base):
        if recipe.odometry:
            events.append((_ns(t) + 1_000_000, "/odom", m.odometry(_ns(t), "odom", "base_link", T),
                           "nav_msgs/msg/Odometry"))
        else:
            events.append((_ns(t) + 1_000_000, "/tf", m.tf([(_ns(t), "odom", "base_link", T)]),
                           "tf2_msgs/msg/TFMessage"))
    return events


def _frame_events(m: _Messages, sequence: PosedSequence, recipe: BagRecipe, stamps: NDArray[np.float64],
                  indices: list[int], image: Callable[[int], NDArray[np.uint8]] | None) -> list[Event]:
    """Each frame's colour image (raw or compressed), camera info and registered depth."""
    intr = sequence.intrinsics
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1.0]])
    with_depth = recipe.depth and image is None and sequence.has_depth
    events: list[Event] = []
    for row, index in enumerate(indices):
        stamp = _ns(stamps[row])
        when = stamp + _ns(recipe.latency_s)
        frame = sequence.frame(int(index))
        rgb = image(int(index)) if image is not None else frame.image()
        if recipe.compressed:
            events.append((when, recipe.image_topic + "/compressed",
                           m.compressed(stamp, recipe.optical_frame, rgb), "sensor_msgs/msg/CompressedImage"))
        else:
            pixels = _encode(rgb, recipe.encoding)
            events.append((when, recipe.image_topic, m.image(stamp, recipe.optical_frame, pixels,
                                                             recipe.encoding), "sensor_msgs/msg/Image"))
        if recipe.extra_image_topic:
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            events.append((when, "/camera/infra1/image_rect_raw",
                           m.image(stamp, "camera_infra1_optical_frame", gray, "mono8"),
                           "sensor_msgs/msg/Image"))
        if recipe.camera_info:
            events.append((when, recipe.camera_info_topic,
                           m.camera_info(stamp, recipe.optical_frame, K, (intr.width, intr.height),
                                         recipe.distortion), "sensor_msgs/msg/CameraInfo"))
        if with_depth:
            depth = frame.depth()
            assert depth is not None
            mm = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).astype(np.uint16)
            d_stamp = stamp + _ns(recipe.depth_offset_s)
            events.append((when + 1000, recipe.depth_topic,
                           m.image(d_stamp, recipe.optical_frame, mm, "16UC1"), "sensor_msgs/msg/Image"))
    return events


def _write_events(path: Path, storage: str, m: _Messages, events: list[Event]) -> None:
    with _open_writer(path, storage) as writer:
        connections: dict[str, Any] = {}
        for when, topic, msg, msgtype in events:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=m.store)
            writer.write(connections[topic], when, m.serialize(msg, msgtype))


def _encode(rgb: NDArray[np.uint8], encoding: str) -> NDArray[np.uint8]:
    if encoding == "bgr8":
        return np.ascontiguousarray(rgb[:, :, ::-1])
    if encoding == "mono8":
        return np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), np.uint8)
    if encoding in ("rgba8", "bgra8"):
        colour = rgb if encoding == "rgba8" else rgb[:, :, ::-1]
        return np.concatenate([colour, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return rgb
