"""The generic folder layout (`camera.json` + `poses.csv`), also written by the synthetic worlds."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from epg.data.common import (
    ListedSequence,
    checked_intrinsics,
    image_size,
    intrinsics_from_matrix,
    json_number,
    json_up,
    parse_floats,
    read_json,
    read_numbers,
)
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import QUATERNION_TOLERANCE, kitti_row_to_matrix, quaternions_off_unit, tum_to_matrix
from epg.presets import ENVIRONMENTS

QUATERNION_COLUMNS = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")
MATRIX_COLUMNS = ("r00", "r01", "r02", "t0", "r10", "r11", "r12", "t1", "r20", "r21", "r22", "t2")
DEFAULT_RATE_HZ = 30.0
DEFAULT_DEPTH_SCALE = 0.001


class FolderSequence(ListedSequence):
    """A folder with `camera.json` (or `intrinsics.txt`) and `poses.csv`.

    `camera.json`: `fx fy cx cy width height`, optional `depth_scale` (stored value * scale =
    metres, default 0.001), `up` ([x, y, z] world up), `rate_hz` (used when there are no
    timestamps, default 30), `mesh` (scene mesh path relative to the folder) and
    `environment` (`indoor`, the default, or `outdoor`: the map's grid and vote defaults). Instead of the
    intrinsics in `camera.json`, `intrinsics.txt` may hold a 3x3 matrix or one line
    `fx fy cx cy`; the image size then comes from `camera.json` or else the first image.

    `poses.csv` has a header row. Columns: `image` (required, relative path), `timestamp`
    (optional, seconds), `depth` (optional, relative path of a uint16 PNG, 0 invalid; may be
    empty per row) and the T_world_cam pose (OpenCV axes) as either the 12 columns
    `r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2` (3x4 row-major; preferred when both are
    present) or `tx ty tz qx qy qz qw`. Other columns are ignored. Unusable poses are skipped
    and recorded in `skipped` with source `poses.csv:line`.
    """

    format_name: ClassVar[str] = "folder"
    nominal_rate_hz: ClassVar[float | None] = DEFAULT_RATE_HZ

    def __init__(self, root: str | Path) -> None:
        super().__init__(root)
        if not self.root.is_dir():
            raise DatasetError("folder is missing", self.root)
        camera_file = self.root / "camera.json"
        camera: dict[str, Any] = {}
        if camera_file.exists():
            camera = read_json(camera_file)
            if not isinstance(camera, dict):
                raise DatasetError("expected a JSON object", camera_file)
        self.rate_hz = json_number(camera, "rate_hz", camera_file, DEFAULT_RATE_HZ)
        if self.rate_hz <= 0:
            raise DatasetError(f"'rate_hz' must be positive, got {self.rate_hz}", camera_file)
        self._up = json_up(camera, camera_file)
        self.environment = str(camera.get("environment", "indoor"))
        if self.environment not in ENVIRONMENTS:
            raise DatasetError(f"'environment' must be {' or '.join(ENVIRONMENTS)}, got "
                               f"{camera['environment']!r}", camera_file)
        self._mesh: Path | None = None
        if camera.get("mesh"):
            self._mesh = self.root / str(camera["mesh"])
            if not self._mesh.is_file():
                raise DatasetError(f"mesh '{camera['mesh']}' named in camera.json is missing",
                                   camera_file)
        poses_file = self.root / "poses.csv"
        images, depths, times, poses, lines = self._read_poses(poses_file, self.notes)
        intrinsics = self._read_intrinsics(camera, camera_file, images[0])
        if times is None:
            self.timestamps_nominal = True
            times = np.arange(len(images)) / self.rate_hz
        self._set_frames(images, poses, [f"poses.csv:{n}" for n in lines], times, intrinsics,
                         depths=depths,
                         depth_scale=self._depth_scale_of(camera, camera_file),
                         depth_invalid=(0,), where=poses_file)

    @staticmethod
    def _read_poses(path: Path, notes: list[str]) -> tuple[
            list[str], list[str | None], NDArray[np.float64] | None, NDArray[np.float64], list[int]]:
        """Images, depths, timestamps (None without the column), poses and line numbers."""
        try:
            with open(path, newline="", encoding="utf-8-sig", errors="surrogateescape") as f:
                rows = list(csv.reader(f))
        except FileNotFoundError:
            raise DatasetError("file is missing", path) from None
        except csv.Error as e:
            raise DatasetError(f"malformed CSV: {e}", path) from None
        except UnicodeDecodeError:
            raise DatasetError("not UTF-8 text", path) from None
        except OSError as e:
            raise DatasetError(f"cannot read file ({e.strerror or e})", path) from None
        if not rows:
            raise DatasetError("file is empty (expected a header row)", path)
        header = [h.strip() for h in rows[0]]
        column = {name: i for i, name in enumerate(header)}
        if "image" not in column:
            raise DatasetError("header has no 'image' column", path)
        pose_columns: tuple[str, ...]
        if all(c in column for c in MATRIX_COLUMNS):
            pose_columns, to_matrix = MATRIX_COLUMNS, kitti_row_to_matrix
        elif all(c in column for c in QUATERNION_COLUMNS):
            pose_columns, to_matrix = QUATERNION_COLUMNS, tum_to_matrix
        else:
            raise DatasetError("header needs the pose columns " + ",".join(QUATERNION_COLUMNS)
                               + " or " + ",".join(MATRIX_COLUMNS), path)
        numeric = [*pose_columns, *(["timestamp"] if "timestamp" in column else [])]
        images, depths, values, lines = [], [], [], []
        for number, row in enumerate(rows[1:], start=2):
            if not any(cell.strip() for cell in row):
                continue
            if len(row) < len(header):
                raise DatasetError(f"expected {len(header)} columns, found {len(row)} "
                                   f"(line {number})", path)
            image = row[column["image"]].strip()
            if not image:
                raise DatasetError(f"empty 'image' (line {number})", path)
            images.append(image)
            depth = row[column["depth"]].strip() if "depth" in column else ""
            depths.append(depth or None)
            cells = [row[column[c]].strip() for c in numeric]
            for name, cell in zip(numeric, cells, strict=True):
                if not cell:
                    raise DatasetError(f"empty '{name}' (line {number})", path)
            values.append(parse_floats(cells, path, number))
            lines.append(number)
        if not images:
            raise DatasetError("no frames (only a header row)", path)
        table = np.asarray(values, dtype=np.float64).reshape(len(values), len(numeric))
        if pose_columns == QUATERNION_COLUMNS:
            _check_quaternions(table[:, 3:7], lines, path, notes)
        poses = to_matrix(table[:, : len(pose_columns)]).reshape(-1, 4, 4)
        times = table[:, len(pose_columns)] if "timestamp" in column else None
        return images, depths, times, poses, lines

    def _read_intrinsics(self, camera: dict[str, Any], camera_file: Path,
                    first_image: str) -> Intrinsics:
        """From `camera.json`, else `intrinsics.txt` with the size from camera.json or an image."""
        def size() -> tuple[int, int]:
            if "width" in camera and "height" in camera:
                return (json_number(camera, "width", camera_file),  # type: ignore[return-value]
                        json_number(camera, "height", camera_file))
            return image_size(self.root / first_image)

        if "fx" in camera:
            fx, fy, cx, cy = (json_number(camera, k, camera_file) for k in ("fx", "fy", "cx", "cy"))
            w, h = size()
            return checked_intrinsics(fx, fy, cx, cy, w, h, camera_file)
        path = self.root / "intrinsics.txt"
        if not path.exists():
            raise DatasetError("no intrinsics: expected camera.json with fx fy cx cy width "
                               "height, or intrinsics.txt", self.root)
        values = read_numbers(path)
        if values.size == 4:
            fx, fy, cx, cy = values
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        elif values.size == 9:
            K = values.reshape(3, 3)
        else:
            raise DatasetError(f"expected a 3x3 matrix (9 numbers) or 'fx fy cx cy', "
                               f"found {values.size} numbers", path)
        return intrinsics_from_matrix(K, size(), path)

    @staticmethod
    def _depth_scale_of(camera: dict[str, Any], camera_file: Path) -> float:
        scale = json_number(camera, "depth_scale", camera_file, DEFAULT_DEPTH_SCALE)
        if not scale > 0:
            raise DatasetError(f"'depth_scale' must be positive (metres per stored unit), got {scale}",
                               camera_file)
        return scale

    @property
    def up(self) -> NDArray[np.float64] | None:
        return None if self._up is None else self._up.copy()

    @property
    def scene_mesh_path(self) -> Path | None:
        return self._mesh

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "nominal_rate_hz": self.rate_hz}


def _check_quaternions(quaternions: NDArray[np.float64], lines: list[int], path: Path,
                       notes: list[str]) -> None:
    """Refuse rows whose `qx qy qz qw` is far from unit length; note the ones normalised. An
    all-zero (or non-finite) quaternion stays an unusable pose, skipped and counted."""
    norms = np.linalg.norm(quaternions, axis=1)
    off = np.abs(norms - 1.0)
    bad = np.flatnonzero(quaternions_off_unit(quaternions))
    if bad.size:
        i = int(bad[0])
        raise DatasetError(f"quaternion qx,qy,qz,qw on line {lines[i]} has norm {norms[i]:.4g}, not 1 "
                           f"(tolerance {QUATERNION_TOLERANCE}; {bad.size} such rows): is the order "
                           "x y z w and are all four columns there?", path)
    fixed = np.flatnonzero(np.isfinite(norms) & (norms > 1e-9) & (off > 1e-3))
    if fixed.size:
        notes.append(f"warning: {path.name}: normalised {fixed.size} quaternions whose norm was up "
                     f"to {float(off[fixed].max()):.3g} from 1 (first on line {lines[int(fixed[0])]})")
