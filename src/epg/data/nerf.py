"""NeRF / instant-ngp scenes (`transforms.json`, camera-to-world in OpenGL camera axes)."""

from __future__ import annotations

import math
import posixpath
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from epg.data.common import ListedSequence, checked_intrinsics, image_size, json_number, read_json
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import normalize_vector, opengl_to_opencv

DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y")


class NerfSequence(ListedSequence):
    """A NeRF scene: a folder with `transforms.json`, or the path of such a JSON file.

    Each entry of `frames` is one frame, in file order: `file_path` (relative to the JSON's
    folder; `.png` is appended when it has no extension, as in the Blender scenes) and
    `transform_matrix` (4x4 or 3x4 camera-to-world, OpenGL axes: y up, looking along -z),
    converted with `opengl_to_opencv`. Intrinsics: `fl_x fl_y cx cy w h`, or `camera_angle_x`
    (and `camera_angle_y`), at the top level, each overridable per frame; missing `w h` are
    read from the first image, missing `cx cy` are the image centre. Distortion coefficients
    (`k1 k2 k3 k4 p1 p2`) are not applied; `describe()` records them.

    NeRF photos carry no time, so timestamps are nominal: frame order at 1 Hz. Poses are in the
    scene's own scale (colmap2nerf rescales them), not metres. Unusable poses are skipped and
    recorded in `skipped` with source `transforms.json:frames[i]`. `scale` (metres per unit)
makes them metric; without it the build warns.

    Up is +z by default (`up` argument to change it): colmap2nerf rotates the scene so that the
    mean camera up vector is +z, and the Blender scenes are +z up too. On the instant-ngp fox
    (67 upright portrait photos) the mean OpenGL camera y axis (image up) is (0.000, 0.000,
    0.948) in world coordinates, with a z component of at least 0.84 for every camera.
    """

    format_name: ClassVar[str] = "nerf"
    nominal_rate_hz: ClassVar[float | None] = 1.0

    def __init__(self, root: str | Path, up: Sequence[float] | None = (0.0, 0.0, 1.0),
                 scale: float | None = None) -> None:
        """`scale`: metres per pose unit (NeRF poses are not metric); positions are multiplied
        by it and the sequence then counts as metric."""
        path = Path(root)
        transforms = path if path.suffix == ".json" else path / "transforms.json"
        super().__init__(transforms.parent)
        self.transforms_path = transforms
        d = read_json(transforms)
        frames = d.get("frames") if isinstance(d, dict) else None
        if not isinstance(frames, list) or not frames:
            raise DatasetError("expected a JSON object with a non-empty 'frames' list", transforms)
        images, sources = [], []
        poses = np.empty((len(frames), 4, 4))
        for i, f in enumerate(frames):
            where = f"frames[{i}]"
            if not isinstance(f, dict) or not isinstance(f.get("file_path"), str):
                raise DatasetError(f"{where} has no 'file_path'", transforms)
            name = posixpath.normpath(f["file_path"].replace("\\", "/"))
            images.append(name if posixpath.splitext(name)[1] else name + ".png")
            sources.append(f"{transforms.name}:{where}")
            poses[i] = self._matrix(f.get("transform_matrix"), where)
        shared = self._read_intrinsics(d, images[0])
        intrinsics = [self._read_intrinsics({**d, **f}, images[i])
                      if any(k in f for k in _INTRINSIC_KEYS) else shared
                      for i, f in enumerate(frames)]
        self.distortion = {k: float(d[k]) for k in DISTORTION_KEYS if k in d}
        self.camera_origin = transforms.name
        if any(self.distortion.values()):
            self.camera_distortion = f"{self.distortion} recorded, not undistorted"
        self._up = None if up is None else normalize_vector(up, "up")
        if scale is not None and not (math.isfinite(scale) and scale > 0):
            raise DatasetError(f"scale must be a positive number of metres per unit, got {scale}",
                               transforms)
        self.scale = scale
        if scale is not None:
            poses[:, :3, 3] *= scale
        self._set_frames(images, opengl_to_opencv(poses), sources,
                         self._nominal_times(np.arange(len(frames))), intrinsics,
                         where=transforms)

    def _matrix(self, value: Any, where: str) -> NDArray[np.float64]:
        """A `transform_matrix` entry as 4x4 (a 3x4 one gets the row 0 0 0 1)."""
        try:
            m = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            m = np.zeros(0)
        if m.shape not in ((4, 4), (3, 4)):
            raise DatasetError(f"{where}: 'transform_matrix' must be a 4x4 or 3x4 matrix, "
                               f"got shape {m.shape}", self.transforms_path)
        return m if m.shape == (4, 4) else np.vstack([m, [0.0, 0.0, 0.0, 1.0]])

    def _read_intrinsics(self, d: dict[str, Any], image: str) -> Intrinsics:
        path = self.transforms_path
        if "w" in d and "h" in d:
            w, h = json_number(d, "w", path), json_number(d, "h", path)
        else:
            w, h = image_size(self.root / image)
        if "fl_x" in d:
            fx = json_number(d, "fl_x", path)
        elif "camera_angle_x" in d:
            fx = 0.5 * w / math.tan(0.5 * json_number(d, "camera_angle_x", path))
        else:
            raise DatasetError("no focal length: expected 'fl_x' or 'camera_angle_x'", path)
        if "fl_y" in d:
            fy = json_number(d, "fl_y", path)
        elif "camera_angle_y" in d and "fl_x" not in d:
            fy = 0.5 * h / math.tan(0.5 * json_number(d, "camera_angle_y", path))
        else:
            fy = fx
        cx, cy = json_number(d, "cx", path, w / 2), json_number(d, "cy", path, h / 2)
        return checked_intrinsics(fx, fy, cx, cy, round(w), round(h), path)

    @property
    def up(self) -> NDArray[np.float64] | None:
        return None if self._up is None else self._up.copy()

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "distortion": self.distortion, "metric": self.scale is not None,
                "scale": self.scale}
