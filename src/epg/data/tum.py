"""TUM RGB-D sequences (`rgb.txt`, `depth.txt`, `groundtruth.txt`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from epg.data.common import (
    ListedSequence,
    checked_intrinsics,
    json_number,
    parse_floats,
    read_json,
    read_lines,
    read_rows,
)
from epg.data.frame import Frame, read_depth, read_rgb
from epg.data.options import TUM_OPTIONS, ReaderOptions
from epg.data.undistort import CameraModel
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import tum_to_matrix

DEFAULT_INTRINSICS: dict[str, Intrinsics] = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}
NO_DISTORTION: tuple[float, ...] = ()
DEFAULT_DISTORTION: dict[str, tuple[float, ...]] = {
    "freiburg1": (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    "freiburg2": (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
    "freiburg3": NO_DISTORTION,
}
"""plumb_bob k1 k2 p1 p2 k3 of the published calibrations (freiburg3 images ship undistorted)."""
CAMERA_NAMES = {"fr1": "freiburg1", "fr2": "freiburg2", "fr3": "freiburg3"}
"""`--camera` names of the published calibrations."""
ROS_DEFAULT_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
DEPTH_SCALE = 1.0 / 5000.0


def read_file_list(path: Path) -> tuple[NDArray[np.float64], list[str], list[int]]:
    """`timestamp filename` lines of rgb.txt / depth.txt: times, relative paths, line numbers."""
    times, files, numbers = [], [], []
    for number, line in read_lines(path):
        parts = line.split()
        if len(parts) != 2:
            raise DatasetError(f"expected 'timestamp filename', found {len(parts)} fields "
                               f"(line {number})", path)
        times += parse_floats(parts[:1], path, number, "timestamp")
        files.append(parts[1])
        numbers.append(number)
    return np.asarray(times, dtype=np.float64), files, numbers


def nearest(sorted_times: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.int64]:
    """Index of the nearest entry of `sorted_times` (non-empty) for each time of `t`."""
    right = np.clip(np.searchsorted(sorted_times, t), 1, len(sorted_times) - 1)
    left = right - 1
    if len(sorted_times) == 1:
        return np.zeros(len(t), dtype=np.int64)
    take_right = np.abs(sorted_times[right] - t) < np.abs(t - sorted_times[left])
    return np.where(take_right, right, left).astype(np.int64)


class TumSequence(ListedSequence):
    """A TUM RGB-D sequence folder.

    Each line of `rgb.txt` is a frame, timestamped by the file (seconds). Its depth is the
    nearest `depth.txt` entry within `max_dt` (0.02 s), else none (PNG, value / 5000 = metres,
    0 invalid). Its pose comes from `groundtruth.txt` (`t tx ty tz qx qy qz qw`,
    camera-to-world): interpolated (linear position, slerp rotation) between the two samples
    around the frame when both lie within `max_dt`, else the nearest sample within `max_dt`.
    Frames with no such sample are skipped and recorded in `skipped` with source `rgb.txt:line`
    (reason "no groundtruth within ..."); so are unusable poses. Groundtruth rows with a zero
    quaternion are dropped.

    Camera: `camera.json` (`fx fy cx cy`, optional `width height` default 640x480,
    `depth_scale` and `distortion` [k1, k2, p1, p2, k3]) when present, else the published
    calibration of `options.camera` (`fr1`, `fr2`, `fr3`), else the one the folder name
    contains (freiburg1/2/3), else the ROS default (525, 525, 319.5, 239.5) with a warning in
    `notes`. A distortion is undistorted with OpenCV as a bag's (`CameraModel`), colour and
    depth alike. Up is None: the motion-capture frame of TUM has no defined gravity axis.
    """

    format_name: ClassVar[str] = "tum"
    nominal_rate_hz: ClassVar[float | None] = None
    takes_options: ClassVar[bool] = True
    option_names: ClassVar[frozenset[str]] = TUM_OPTIONS

    def __init__(self, root: str | Path, max_dt: float = 0.02,
                 options: ReaderOptions | None = None) -> None:
        super().__init__(root)
        self.options = options or ReaderOptions()
        if not self.root.is_dir():
            raise DatasetError("folder is missing", self.root)
        self.max_dt = float(max_dt)
        rgb_file = self.root / "rgb.txt"
        times, images, lines = read_file_list(rgb_file)
        depths: list[str | None] = [None] * len(images)
        depth_file = self.root / "depth.txt"
        if depth_file.exists():
            depth_times, depth_names, _ = read_file_list(depth_file)
            if len(depth_times):
                order = np.argsort(depth_times, kind="stable")
                match = order[nearest(depth_times[order], times)]
                close = np.abs(depth_times[match] - times) <= self.max_dt
                depths = [depth_names[m] if ok else None
                          for m, ok in zip(match, close, strict=True)]
        sources = [f"rgb.txt:{n}" for n in lines]
        poses = self._groundtruth_poses(times, sources)
        K, size, distortion, depth_scale = self._camera()
        self.camera = CameraModel.from_calibration(K, np.asarray(distortion, np.float64), "plumb_bob",
                                                   size, f"the camera of {self.camera_origin}",
                                                   self.root)
        self.camera_distortion = self.camera.describe()
        self._set_frames(images, poses, sources, times, self.camera.intrinsics,
                         depths=depths, depth_scale=depth_scale, depth_invalid=(0,),
                         where=rgb_file)

    def _groundtruth_poses(self, times: NDArray[np.float64],
                           sources: list[str]) -> NDArray[np.float64]:
        """Pose at each frame time (NaN, and recorded in `skipped`, where there is none)."""
        gt_file = self.root / "groundtruth.txt"
        rows = read_rows(gt_file, 8)[0]
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        rows = rows[np.isfinite(tum_to_matrix(rows[:, 1:]).reshape(-1, 16)).all(axis=1)]
        poses = np.full((len(times), 4, 4), np.nan)
        if len(rows) == 0:
            for i, source in enumerate(sources):
                self._skip(i, source, "groundtruth.txt has no valid pose")
            return poses
        gt_t = rows[:, 0]
        right = np.searchsorted(gt_t, times, side="left")
        inside = (right > 0) & (right < len(gt_t))
        r = np.clip(right, 1, len(gt_t) - 1)
        left = r - 1
        interp = (inside & (times - gt_t[left] <= self.max_dt)
                  & (gt_t[r] - times <= self.max_dt))
        near = nearest(gt_t, times)
        use_near = ~interp & (np.abs(gt_t[near] - times) <= self.max_dt)
        poses[use_near] = tum_to_matrix(rows[near[use_near], 1:])
        if interp.any():
            a, b = rows[left[interp]], rows[r[interp]]
            span = b[:, 0] - a[:, 0]
            alpha = np.where(span > 0, (times[interp] - a[:, 0]) / np.where(span > 0, span, 1), 0)
            from scipy.spatial.transform import Rotation

            R0, R1 = Rotation.from_quat(a[:, 4:8]), Rotation.from_quat(b[:, 4:8])
            R = R0 * Rotation.from_rotvec(alpha[:, None] * (R0.inv() * R1).as_rotvec())
            T = np.tile(np.eye(4), (len(a), 1, 1))
            T[:, :3, :3] = R.as_matrix()
            T[:, :3, 3] = a[:, 1:4] + alpha[:, None] * (b[:, 1:4] - a[:, 1:4])
            poses[interp] = T
        for i in map(int, np.flatnonzero(~interp & ~use_near)):
            self._skip(i, sources[i], f"no groundtruth pose within {self.max_dt:g} s")
        return poses

    def _camera(self) -> tuple[NDArray[np.float64], tuple[int, int], tuple[float, ...], float]:
        """(K, (width, height), distortion, depth scale) and `camera_origin`: camera.json, else
        `--camera`, else the folder name, else the ROS default (said in `notes`)."""
        camera_file = self.root / "camera.json"
        if camera_file.exists():
            d = read_json(camera_file)
            if not isinstance(d, dict):
                raise DatasetError("expected a JSON object", camera_file)
            fx, fy, cx, cy = (json_number(d, k, camera_file) for k in ("fx", "fy", "cx", "cy"))
            intrinsics = checked_intrinsics(fx, fy, cx, cy, json_number(d, "width", camera_file, 640),
                                            json_number(d, "height", camera_file, 480), camera_file)
            scale = json_number(d, "depth_scale", camera_file, DEPTH_SCALE)
            if not scale > 0:
                raise DatasetError(f"'depth_scale' must be positive, got {scale}", camera_file)
            self.camera_origin = str(camera_file)
            size = (intrinsics.width, intrinsics.height)
            return intrinsics.K, size, _json_distortion(d, camera_file), scale
        if self.options.camera is not None:
            name = CAMERA_NAMES[self.options.camera]
            self.camera_origin = f"the published {name} calibration (--camera {self.options.camera})"
        else:
            folder = self.root.resolve().name
            name = next((key for key in DEFAULT_INTRINSICS if key in folder), "")
            self.camera_origin = (f"the published {name} calibration (folder name)" if name else
                                  "the ROS default")
        if not name:
            self.notes.append("warning: no camera.json, no --camera and the folder name has no "
                              "freiburg1/2/3: the ROS default camera (fx = fy = 525, no distortion) "
                              "is a guess; pass --camera fr1|fr2|fr3 or write camera.json")
            intrinsics, distortion = ROS_DEFAULT_INTRINSICS, NO_DISTORTION
        else:
            intrinsics, distortion = DEFAULT_INTRINSICS[name], DEFAULT_DISTORTION[name]
        return intrinsics.K, (intrinsics.width, intrinsics.height), distortion, DEPTH_SCALE

    def frame(self, index: int) -> Frame:
        frame = super().frame(index)
        if not self.camera.undistort:
            return frame
        depth = frame.depth_path
        return replace(frame, image_loader=lambda: self._rectified(read_rgb(frame.image_path),
                                                                   frame.image_path),
                       depth_loader=None if depth is None else lambda: self._rectified(
                           read_depth(depth, frame.depth_scale, frame.depth_invalid), depth))

    def _rectified(self, image: NDArray[Any], path: Path) -> NDArray[Any]:
        """`image` undistorted; one that is not the calibration's size is refused."""
        intr = self.camera.intrinsics
        if image.shape[:2] != (intr.height, intr.width):
            raise DatasetError(f"image is {image.shape[1]}x{image.shape[0]} but the camera "
                               f"({self.camera_origin}) is for {intr.width}x{intr.height}", path)
        return self.camera.rectify(image, nearest_pixel=image.ndim == 2)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "camera_origin": self.camera_origin,
                "distortion": self.camera.D.tolist(), "undistorted": self.camera.undistort,
                "reader_options": {"camera": self.options.camera} if self.options.camera else {}}


def _json_distortion(d: dict[str, Any], path: Path) -> tuple[float, ...]:
    """camera.json's optional `distortion` [k1, k2, p1, p2, k3] (OpenCV plumb_bob)."""
    value = d.get("distortion", [])
    if (not isinstance(value, list) or len(value) not in (0, 4, 5, 8)
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise DatasetError(f"'distortion' must be a list of 4, 5 or 8 numbers (k1 k2 p1 p2 [k3 ...]), "
                           f"got {value!r}", path)
    return tuple(float(v) for v in value)
