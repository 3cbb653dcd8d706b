"""KITTI odometry sequences (`dataset/sequences/NN` with poses in `dataset/poses/NN.txt`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from epg.data.common import (
    ListedSequence,
    image_size,
    intrinsics_from_matrix,
    parse_floats,
    read_lines,
    read_rows,
)
from epg.errors import DatasetError
from epg.geometry.poses import kitti_row_to_matrix, translation


def read_calib(path: Path) -> dict[str, NDArray[np.float64]]:
    """`calib.txt` as {name: values}, e.g. `P2` -> [3, 4] projection, `Tr` -> [3, 4]."""
    calib = {}
    for number, line in read_lines(path):
        name, sep, rest = line.partition(":")
        if not sep:
            raise DatasetError(f"expected 'NAME: numbers' (line {number})", path)
        values = parse_floats(rest.split(), path, number)
        if len(values) != 12:
            raise DatasetError(f"{name.strip()} needs 12 numbers, found {len(values)} "
                               f"(line {number})", path)
        calib[name.strip()] = np.asarray(values).reshape(3, 4)
    return calib


class KittiSequence(ListedSequence):
    """A KITTI odometry sequence folder `.../sequences/NN`.

    Images: `image_2/` (left colour) when present, else `image_0/` (left grey, served as RGB);
    `camera=0|1|2|3` picks one. Poses: `.../poses/NN.txt` two levels up, else `poses.txt` in
    the folder, else the `poses` argument; 12 values per line, the 3x4 camera-to-world pose of
    camera 0 in the world of camera 0's first frame (x right, y down, z forward).

    For camera k != 0 the pose is moved to camera k's optical centre: in the rectified frame
    `P_k = K [I | t_k]` with `t_k = inv(K) P_k[:, 3]`, camera k's centre sits at `-t_k` in
    camera-0 coordinates (about 6 cm to the left for camera 2), so
    `T_world_camk = T_world_cam0 @ translation(-t_k)`. Intrinsics come from `P_k`; the image
    size from its first image.

    Images are matched to pose lines by frame number: `000123.png` is line 124 of the poses
    file (and of `times.txt`), so a download of part of a sequence works with the full poses
    file; an image whose frame number has no pose line is refused.

    Timestamps: `times.txt`, else nominal 10 Hz. Unusable poses are skipped and recorded in
    `skipped` with source `NN.txt:line`. Up is -y of camera 0's first frame. No depth.
    """

    format_name: ClassVar[str] = "kitti"
    environment = "outdoor"
    nominal_rate_hz: ClassVar[float | None] = 10.0

    def __init__(self, root: str | Path, camera: int | None = None,
                 poses: str | Path | None = None) -> None:
        super().__init__(root)
        if not self.root.is_dir():
            raise DatasetError("folder is missing", self.root)
        if camera is None:
            camera = 2 if (self.root / "image_2").is_dir() else 0
        if camera not in (0, 1, 2, 3):
            raise DatasetError(f"camera must be 0, 1, 2 or 3, got {camera!r}", self.root)
        self.camera = camera
        image_dir = self.root / f"image_{camera}"
        try:
            names = sorted(n for n in os.listdir(image_dir) if n.endswith(".png"))
        except FileNotFoundError:
            raise DatasetError("image folder is missing", image_dir) from None
        if not names:
            raise DatasetError("no .png images", image_dir)
        pose_file = self._pose_file(poses)
        rows, lines = read_rows(pose_file, 12)
        numbers = self._frame_numbers(names, image_dir)
        beyond = numbers >= len(rows)
        if beyond.any():
            first = names[int(np.flatnonzero(beyond)[0])]
            raise DatasetError(f"{int(beyond.sum())} images have no pose line (the file has "
                               f"{len(rows)} lines; image_{camera}/{first} needs line "
                               f"{int(numbers[beyond][0]) + 1})", pose_file)
        self.frame_numbers = numbers
        """KITTI frame number of each served image: its pose is line `number + 1`."""
        calib_file = self.root / "calib.txt"
        P = read_calib(calib_file).get(f"P{camera}")
        if P is None:
            raise DatasetError(f"no P{camera} line", calib_file)
        K = P[:, :3]
        intrinsics = intrinsics_from_matrix(K, image_size(image_dir / names[0]), calib_file)
        self.T_cam0_cam = translation(-np.linalg.solve(K, P[:, 3]))
        """Pose of the served camera in camera 0's frame (identity for camera 0)."""
        world_poses = kitti_row_to_matrix(rows[numbers]) @ self.T_cam0_cam
        times_file = self.root / "times.txt"
        if times_file.exists():
            times = read_rows(times_file, 1)[0][:, 0]
            if len(times) != len(rows):
                raise DatasetError(f"{len(times)} timestamps but {len(rows)} poses", times_file)
            times = times[numbers]
        else:
            times = self._nominal_times(numbers)
        sources = [f"{pose_file.name}:{lines[n]}" for n in numbers.tolist()]
        self._set_frames([f"image_{camera}/{n}" for n in names], world_poses, sources, times,
                         intrinsics, where=pose_file)

    @staticmethod
    def _frame_numbers(names: list[str], image_dir: Path) -> NDArray[np.int64]:
        """Frame number of each image name (`000123.png` is frame 123, pose line 124)."""
        try:
            return np.array([int(Path(n).stem) for n in names], dtype=np.int64)
        except ValueError:
            bad = next(n for n in names if not Path(n).stem.isdigit())
            raise DatasetError(f"image name '{bad}' is not a frame number (expected e.g. "
                               "000123.png)", image_dir) from None

    def _pose_file(self, poses: str | Path | None) -> Path:
        candidates = ([Path(poses)] if poses is not None else
                      [self.root.resolve().parent.parent / "poses" / f"{self.root.name}.txt",
                       self.root / "poses.txt"])
        for path in candidates:
            if path.is_file():
                return path
        raise DatasetError("no ground-truth poses; looked for "
                           + " and ".join(str(p) for p in candidates), self.root)

    @property
    def up(self) -> NDArray[np.float64]:
        return np.array([0.0, -1.0, 0.0])

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "camera": self.camera}
