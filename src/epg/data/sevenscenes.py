"""Microsoft 7-Scenes sequences (`seq-XX/` folders of `frame-XXXXXX.*` files)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from epg.data.common import ListedSequence, intrinsics_from_matrix, read_matrix
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import normalize_vector

DEFAULT_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
_POSE_NAME = re.compile(r"^frame-(\d+)\.pose\.txt$")


class SevenScenesSequence(ListedSequence):
    """A 7-Scenes sequence folder.

    Files: `frame-XXXXXX.color.png|jpg`, `frame-XXXXXX.depth.png` (uint16 millimetres; 0 and
    65535 are invalid), `frame-XXXXXX.pose.txt` (4x4 camera-to-world, OpenCV axes, metres),
    optional `camera-intrinsics.txt` (3x3; default fx = fy = 585, cx = 320, cy = 240, 640x480)
    and optional `gravity-direction.txt`. Depth and colour are not perfectly registered in
    7-Scenes; the depth is served with the colour intrinsics.

    Timestamps are nominal: frame number / 30 Hz. Unusable poses (non-finite, not a rotation,
    bad last row) are skipped and recorded in `skipped` with source `frame-XXXXXX.pose.txt`.

    Gravity: `gravity-direction.txt` holds the direction gravity pulls, i.e. world DOWN, so
    `up` is its negation. Checked on RedKitchen (1000 upright handheld frames looking down at a
    table): the file gives g = (-0.009, 0.904, 0.427); the camera y axis (image down) has
    dot(y, g) between 0.80 and 0.96 (mean 0.90) in every frame, and the viewing direction has
    mean dot(z, g) = +0.42, the camera pitched down towards the table. Without the file `up`
    is None.
    """

    format_name: ClassVar[str] = "7scenes"
    nominal_rate_hz: ClassVar[float | None] = 30.0

    def __init__(self, root: str | Path) -> None:
        super().__init__(root)
        try:
            names = set(os.listdir(self.root))
        except FileNotFoundError:
            raise DatasetError("folder is missing", self.root) from None
        numbered = sorted((int(m.group(1)), name) for name in names
                          if (m := _POSE_NAME.match(name)))
        if not numbered:
            raise DatasetError("no frame-XXXXXX.pose.txt files", self.root)
        images, depths, sources = [], [], []
        poses = np.empty((len(numbered), 4, 4))
        for i, (_, name) in enumerate(numbered):
            stem = name[: -len(".pose.txt")]
            color = next((f"{stem}.color.{ext}" for ext in ("png", "jpg")
                          if f"{stem}.color.{ext}" in names), None)
            if color is None:
                raise DatasetError(f"no colour image {stem}.color.png or .jpg", self.root)
            images.append(color)
            depths.append(f"{stem}.depth.png" if f"{stem}.depth.png" in names else None)
            sources.append(name)
            poses[i] = read_matrix(self.root / name, (4, 4))
        intrinsics_file = self.root / "camera-intrinsics.txt"
        intrinsics = (intrinsics_from_matrix(read_matrix(intrinsics_file, (3, 3)),
                                             (DEFAULT_INTRINSICS.width, DEFAULT_INTRINSICS.height),
                                             intrinsics_file)
                      if intrinsics_file.exists() else DEFAULT_INTRINSICS)
        gravity_file = self.root / "gravity-direction.txt"
        self._up: NDArray[np.float64] | None = None
        if gravity_file.exists():
            try:
                self._up = -normalize_vector(read_matrix(gravity_file, (3, 1)), "gravity")
            except ValueError as e:
                raise DatasetError(str(e), gravity_file) from None
        self._set_frames(images, poses, sources, self._nominal_times([n for n, _ in numbered]),
                         intrinsics, depths=depths, depth_scale=0.001, depth_invalid=(0, 65535))

    @property
    def up(self) -> NDArray[np.float64] | None:
        """World up: minus the gravity direction of `gravity-direction.txt` (see class doc)."""
        return None if self._up is None else self._up.copy()
