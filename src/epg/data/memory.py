"""A sequence held in memory: poses and timestamps as arrays, images from a callable.

For robots that already have their frames in memory (a ROS node, a SLAM system), for
synthetic trajectories and for tests; no file layout involved.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.data.frame import Frame, PosedSequence, PoseTable, SkippedPose
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import normalize_vector, pose_problems


class InMemorySequence(PosedSequence):
    """Frames `0..N-1` with poses [N, 4, 4], timestamps [N] and `image(i) -> RGB uint8`."""

    format_name = "memory"

    def __init__(self, poses: ArrayLike, timestamps: ArrayLike,
                 image: Callable[[int], NDArray[np.uint8]], intrinsics: Intrinsics,
                 up: ArrayLike | None = None, name: str = "memory",
                 depth: Callable[[int], NDArray[np.float32]] | None = None) -> None:
        super().__init__(Path(name))
        self._poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        self._times = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if self._times.shape[0] != self._poses.shape[0]:
            raise DatasetError(f"{self._poses.shape[0]} poses but {self._times.shape[0]} timestamps")
        if np.any(np.diff(self._times) < 0):
            raise DatasetError("timestamps must be non-decreasing")
        self._image = image
        self._depth = depth
        self._intrinsics = intrinsics
        self._up = None if up is None else normalize_vector(up, "up")
        problems = pose_problems(self._poses)
        self.skipped = [SkippedPose(i, f"pose {i}", p) for i, p in enumerate(problems) if p]
        self._valid = np.array([p is None for p in problems], dtype=bool)

    @property
    def num_frames(self) -> int:
        return int(self._poses.shape[0])

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    @property
    def up(self) -> NDArray[np.float64] | None:
        return self._up

    @property
    def has_depth(self) -> bool:
        return self._depth is not None

    def pose_table(self) -> PoseTable:
        idx = np.flatnonzero(self._valid)
        return PoseTable(self._poses[idx], self._times[idx], idx.astype(np.int64))

    def frame(self, index: int) -> Frame:
        if not 0 <= index < self.num_frames or not self._valid[index]:
            raise DatasetError(f"frame {index} does not exist or has no usable pose", self.root)
        image = self._image
        depth = self._depth
        return Frame(index=index, frame_id=f"{index:06d}", timestamp=float(self._times[index]),
                     pose=self._poses[index], intrinsics=self._intrinsics,
                     image_path=self.root / f"{index:06d}",
                     image_loader=lambda: np.asarray(image(index), dtype=np.uint8),
                     depth_loader=None if depth is None else
                     (lambda: np.asarray(depth(index), dtype=np.float32)))
