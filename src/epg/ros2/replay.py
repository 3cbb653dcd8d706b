"""Replay a dataset onto a ROS 2 bus as a robot's driver would publish it: what the tests and
`benchmarks/bench_ros2.py` run in a process of their own (`epg ros2 replay`).

Per frame, at its recorded time / rate: `/tf` odom -> base_link at the frame's stamp, the depth
image (16UC1 millimetres, registered to colour), the colour image (rgb8, or JPEG
CompressedImage with `compressed`) and its CameraInfo; once at start, `/tf_static`
base_link -> camera_link -> camera_color_optical_frame (the mount `epg.data.bagwrite`
records; transient local, as robot_state_publisher sends it).
`T_odom_base = T_odom_cam @ inv(T_base_cam)`, so the camera's pose through the tf chain is the
dataset's. `bad=True` also sends one message of each kind the participant must drop (wrong
step, unknown encoding, NaN transform, stamp backwards) every `bad_every` frames.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.data.bagwrite import CAMERA_LINK_OPTICAL, MOUNT_BASE_CAMERA_LINK
from epg.data.detect import detect_format, open_sequence
from epg.data.frame import Frame
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import tum_to_matrix
from epg.io.images import encode_image
from epg.ros2 import messages as m
from epg.ros2.bus import Bus
from epg.ros2.qos import sensor_qos, static_qos
from epg.ros2.settings import ReplayOptions

COLOUR_TOPIC = "/camera/color/image_raw"
COMPRESSED_TOPIC = "/camera/color/image_raw/compressed"
INFO_TOPIC = "/camera/color/camera_info"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
CAMERA_FRAME = "camera_color_optical_frame"
T_BASE_LINK = tum_to_matrix(MOUNT_BASE_CAMERA_LINK)
T_LINK_CAM = tum_to_matrix(CAMERA_LINK_OPTICAL)
T_BASE_CAM = T_BASE_LINK @ T_LINK_CAM
"""The robot `epg.data.bagwrite` records: base_link -> camera_link -> the optical frame."""


def transform(parent: str, child: str, T: NDArray[np.float64], stamp: m.Time) -> m.TransformStamped:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    t = T[:3, 3]
    return m.TransformStamped(
        m.Header(stamp, parent),
        child,
        m.Transform(
            m.Vector3(float(t[0]), float(t[1]), float(t[2])),
            m.Quaternion(float(x), float(y), float(z), float(w)),
        ),
    )


def camera_info(intr: Intrinsics, stamp: m.Time) -> m.CameraInfo:
    K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return m.CameraInfo(
        m.Header(stamp, CAMERA_FRAME),
        intr.height,
        intr.width,
        "plumb_bob",
        m.seq([0.0] * 5),
        m.seq(K),
        m.seq([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]),
        m.seq(P),
    )


def colour_message(rgb: NDArray[np.uint8], stamp: m.Time, compressed: bool) -> Any:
    header = m.Header(stamp, CAMERA_FRAME)
    if compressed:
        data = encode_image(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90])
        return m.CompressedImage(header, "rgb8; jpeg compressed bgr8", data)
    h, w = rgb.shape[:2]
    return m.Image(header, h, w, "rgb8", 0, w * 3, np.ascontiguousarray(rgb).tobytes())


def depth_message(depth_m: NDArray[np.float32], stamp: m.Time) -> m.Image:
    mm = np.where(np.isfinite(depth_m) & (depth_m > 0), np.clip(depth_m * 1000.0 + 0.5, 0, 65535), 0)
    h, w = mm.shape
    return m.Image(m.Header(stamp, CAMERA_FRAME), h, w, "16UC1", 0, w * 2, mm.astype("<u2").tobytes())


class Replayer:
    """The writers of one replay, on `bus`."""

    def __init__(self, bus: Bus, options: ReplayOptions) -> None:
        self.options = options
        colour_type = m.CompressedImage if options.compressed else m.Image
        self.colour = bus.writer(
            COMPRESSED_TOPIC if options.compressed else COLOUR_TOPIC, colour_type, sensor_qos()
        )
        self.info = bus.writer(INFO_TOPIC, m.CameraInfo, sensor_qos())
        self.depth = bus.writer(DEPTH_TOPIC, m.Image, sensor_qos()) if options.depth else None
        self.tf = bus.writer("/tf", m.TFMessage, sensor_qos(100))
        self.tf_static = bus.writer("/tf_static", m.TFMessage, static_qos(1))
        self.sent = 0
        self.bad_sent = 0

    def wait_for_reader(self, first: Frame, stamp_s: float) -> bool:
        """Wait until every topic has a subscriber. Meanwhile, once the colour topic has one,
        send a greeting every half second: `first`'s images one second before its stamp,
        with no tf, so that a node choosing topics by their first message (`epg ros2`) sees
        the encodings; it drops the greeting (no tf at its stamp)."""
        deadline = time.monotonic() + self.options.wait_s
        writers = [w for w in (self.colour, self.info, self.depth, self.tf) if w is not None]
        greeted = 0.0
        while time.monotonic() < deadline:
            if all(w.get_publication_matched_status().current_count > 0 for w in writers):
                return True
            if (
                self.colour.get_publication_matched_status().current_count
                and time.monotonic() > greeted + 0.5
            ):
                self._images(first, m.Time.of_ns(round((stamp_s - 1.0) * 1e9)))
                greeted = time.monotonic()
            time.sleep(0.05)
        return False

    def _images(self, frame: Frame, stamp: m.Time) -> None:
        if self.depth is not None:
            depth = frame.depth()
            if depth is not None:
                self.depth.write(depth_message(depth, stamp))
        self.colour.write(colour_message(frame.image(), stamp, self.options.compressed))
        self.info.write(camera_info(frame.intrinsics, stamp))

    def start(self) -> None:
        links = [transform("base_link", "camera_link", T_BASE_LINK, m.Time()),
                 transform("camera_link", CAMERA_FRAME, T_LINK_CAM, m.Time())]
        self.tf_static.write(m.TFMessage(m.seq(links)))

    def send(self, frame: Frame, stamp_s: float) -> None:
        stamp = m.Time.of_ns(round(stamp_s * 1e9))
        T_odom_base = np.asarray(frame.pose, np.float64) @ np.linalg.inv(T_BASE_CAM)
        self.tf.write(m.TFMessage(m.seq([transform("odom", "base_link", T_odom_base, stamp)])))
        self._images(frame, stamp)
        self.sent += 1
        if self.options.bad and self.sent % self.options.bad_every == 0:
            self.send_bad(frame, stamp_s)

    def send_bad(self, frame: Frame, stamp_s: float) -> None:
        """One of each fault: wrong step, unknown encoding, NaN transform, stamp backwards."""
        stamp = m.Time.of_ns(round(stamp_s * 1e9) + 1_000_000)
        rgb = frame.image()
        h, w = rgb.shape[:2]
        header = m.Header(stamp, CAMERA_FRAME)
        if not self.options.compressed:
            self.colour.write(m.Image(header, h, w, "rgb8", 0, w * 3 + 7, rgb.tobytes()))
            self.colour.write(m.Image(header, h, w, "yuv422_yuy2", 0, w * 2, bytes(h * w * 2)))
            self.bad_sent += 2
        nan = np.eye(4)
        nan[0, 3] = np.nan
        self.tf.write(m.TFMessage(m.seq([transform("odom", "base_link", nan, stamp)])))
        back = m.Time.of_ns(max(round(stamp_s * 1e9) - 5_000_000_000, 0))
        self.colour.write(colour_message(rgb, back, self.options.compressed))
        self.bad_sent += 2


def replay(
    dataset: str | Path,
    domain: int | None = None,
    options: ReplayOptions | None = None,
    frames: slice | None = None,
    log: Any = None,
) -> int:
    """Publish `dataset`'s posed frames (`frames` of its pose table) on the bus; the count sent."""
    options = options or ReplayOptions()
    say = log or (lambda _m: None)
    sequence = open_sequence(Path(dataset), detect_format(Path(dataset)))
    table = sequence.pose_table().select(frames)
    bus = Bus(domain)
    try:
        player = Replayer(bus, options)
        stamps = _stamps(table.timestamps, options)
        first = sequence.frame(int(table.indices[0]))
        if not player.wait_for_reader(first, stamps[0] + options.stamp_offset_s):
            say(f"not every topic has a subscriber after {options.wait_s:g} s; sending anyway")
        player.start()
        frames_out = [sequence.frame(int(i)) for i in table.indices]
        if options.preload:
            frames_out = [_in_memory(f) for f in frames_out]
        start = time.monotonic()
        period = float(stamps[-1] - stamps[0]) + (
            float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1.0
        )
        for loop in range(max(options.loops, 1)):
            for k, frame in enumerate(frames_out):
                at = stamps[k] - stamps[0] + loop * period
                if options.rate > 0:
                    wait = start + at / options.rate - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                player.send(frame, stamps[0] + at + options.stamp_offset_s)
        time.sleep(0.5)
        say(f"sent {player.sent} frames and {player.bad_sent} bad messages")
        return player.sent
    finally:
        bus.close()


def _in_memory(frame: Frame) -> Frame:
    from dataclasses import replace

    image, depth = frame.image(), frame.depth()
    return replace(
        frame, image_loader=lambda: image, depth_loader=(lambda: depth) if depth is not None else None
    )


def _stamps(recorded: Sequence[float] | NDArray[np.float64], options: ReplayOptions) -> NDArray[np.float64]:
    t = np.asarray(recorded, np.float64)
    if options.hz:
        return np.arange(len(t), dtype=np.float64) / options.hz
    return t
