"""A corrected trajectory from SLAM (after a loop closure) and a sequence re-posed by it.

Read from a TUM trajectory (`stamp tx ty tz qx qy qz qw` per line, camera pose in the world,
`#` comments: the SLAM convention), a KITTI one (12 values per line, the 3x4 pose row-major;
no stamps: a row's stamp is its index) or a folder's `poses.csv` (`epg.data.folder`); written
as TUM or KITTI (`write_trajectory`), so `evo_ape` reads what epg writes. Poses at
other stamps are interpolated: positions linearly, rotations by slerp (scipy's `Slerp`);
stamps outside the trajectory (beyond STAMP_TOLERANCE_S) are not covered.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.data.frame import Frame, PosedSequence, PoseTable
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import kitti_row_to_matrix, pose_problems, quaternions_off_unit, tum_to_matrix
from epg.io.atomic import write_text_atomic

STAMP_TOLERANCE_S = 1e-6
"""A stamp this close to the trajectory's first or last one is covered by it."""
TRAJECTORY_FORMATS = ("tum", "kitti")
DEFAULT_FORMAT = "tum"
"""What a trajectory file is read and written as unless told (`epg trajectory --format`)."""


@dataclass(frozen=True)
class Trajectory:
    """Camera poses `T_world_cam` [N, 4, 4] at increasing stamps [N] (seconds)."""

    stamps: NDArray[np.float64]
    poses: NDArray[np.float64]
    source: str = ""

    def at(self, stamps: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Poses at `stamps` (interpolated) and which stamps the trajectory covers (NaN poses
        where it does not)."""
        from scipy.spatial.transform import Rotation, Slerp

        t = np.asarray(stamps, dtype=np.float64).reshape(-1)
        covered = (t >= self.stamps[0] - STAMP_TOLERANCE_S) & (t <= self.stamps[-1] + STAMP_TOLERANCE_S)
        out = np.full((len(t), 4, 4), np.nan)
        if not covered.any():
            return out, covered
        tc = np.clip(t[covered], self.stamps[0], self.stamps[-1])
        if len(self.stamps) == 1:
            out[covered] = self.poses[0]
            return out, covered
        rotations = Slerp(self.stamps, Rotation.from_matrix(self.poses[:, :3, :3]))(tc).as_matrix()
        exact = np.searchsorted(self.stamps, tc)
        exact = np.clip(exact, 0, len(self.stamps) - 1)
        hit = np.abs(self.stamps[exact] - tc) <= STAMP_TOLERANCE_S
        P = np.tile(np.eye(4), (len(tc), 1, 1))
        P[:, :3, :3] = rotations
        P[:, :3, 3] = np.stack([np.interp(tc, self.stamps, self.poses[:, i, 3]) for i in range(3)], axis=1)
        P[hit] = self.poses[exact[hit]]
        out[covered] = P
        return out, covered


def read_trajectory(path: str | Path, format: str = "auto") -> Trajectory:
    """A TUM or KITTI trajectory file (`format` "auto": KITTI when its rows hold 12 values), or
    a folder's `poses.csv` (the file or its folder)."""
    path = Path(path)
    if path.is_dir() or path.suffix.lower() == ".csv":
        from epg.data.folder import FolderSequence

        table = FolderSequence(path if path.is_dir() else path.parent).pose_table()
        return _checked(table.timestamps, table.poses, path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DatasetError(f"cannot read the trajectory ({exc.strerror or exc})", path) from None
    return parse_trajectory(text, path, format)


def parse_trajectory(text: str, source: str | Path = "trajectory",
                     format: str = DEFAULT_FORMAT) -> Trajectory:
    """A TUM trajectory's text (`stamp tx ty tz qx qy qz qw` lines, `#` comments), or a KITTI
    one's (`format` "kitti", or "auto": KITTI when the first row holds 12 values); `source`
    names it in errors (a file, or a request body)."""
    path = Path(source)
    rows, lines = _number_rows(text, path)
    if format == "auto":
        format = "kitti" if len(rows[0]) == 12 else "tum"
    width = 12 if format == "kitti" else 8
    for number, values in zip(lines, rows):
        if len(values) != width:
            raise DatasetError(f"line {number}: {len(values)} values, a {format.upper()} trajectory has "
                               + ("12 (a 3x4 pose, row-major)" if width == 12 else
                                  "8 (stamp tx ty tz qx qy qz qw)"), path)
    data = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(data).all():
        number = lines[int(np.flatnonzero(~np.isfinite(data).all(1))[0])]
        raise DatasetError(f"line {number}: the pose is unusable (not finite)", path)
    if format == "kitti":
        return _checked_poses(np.arange(len(data), dtype=np.float64), kitti_row_to_matrix(data), lines, path)
    off_unit = np.flatnonzero(quaternions_off_unit(data[:, 4:8]))
    if len(off_unit):
        norm = float(np.linalg.norm(data[off_unit[0], 4:8]))
        raise DatasetError(f"line {lines[int(off_unit[0])]}: the quaternion is not unit "
                           f"(norm {norm:.4g})", path)
    return _checked_poses(data[:, 0], tum_to_matrix(data[:, 1:]), lines, path)


def _number_rows(text: str, path: Path) -> tuple[list[list[float]], list[int]]:
    """The numeric rows of a trajectory's text and their line numbers (`#` lines skipped)."""
    rows, lines = [], []
    for number, line in enumerate(text.splitlines(), 1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise DatasetError(f"line {number}: not numbers ({line.strip()[:60]!r})", path) from None
        rows.append(values)
        lines.append(number)
    if not rows:
        raise DatasetError("the trajectory holds no pose", path)
    return rows, lines


def _checked_poses(stamps: NDArray[np.float64], poses: NDArray[np.float64], lines: list[int],
                   path: Path) -> Trajectory:
    bad = [(n, p) for n, p in zip(lines, pose_problems(poses)) if p]
    if bad:
        raise DatasetError(f"line {bad[0][0]}: the pose is unusable ({bad[0][1]})", path)
    return _checked(stamps, poses, path)


def trajectory_text(trajectory: Trajectory, format: str = DEFAULT_FORMAT) -> str:
    """A trajectory as TUM (`stamp tx ty tz qx qy qz qw`) or KITTI (3x4 row-major) lines."""
    from scipy.spatial.transform import Rotation

    P = np.asarray(trajectory.poses, dtype=np.float64)
    if format == "kitti":
        return "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in P[:, :3, :].reshape(-1, 12))
    if format != "tum":
        raise ValueError(f"unknown trajectory format {format!r} (one of {', '.join(TRAJECTORY_FORMATS)})")
    q = Rotation.from_matrix(P[:, :3, :3]).as_quat()
    rows = np.column_stack([trajectory.stamps, P[:, :3, 3], q])
    return "# timestamp tx ty tz qx qy qz qw\n" + "".join(
        f"{r[0]:.6f} " + " ".join(f"{v:.9g}" for v in r[1:]) + "\n" for r in rows)


def write_trajectory(trajectory: Trajectory, path: str | Path, format: str = DEFAULT_FORMAT) -> None:
    """Write a trajectory file atomically (TUM or KITTI: what `evo_ape tum|kitti` reads)."""
    write_text_atomic(path, trajectory_text(trajectory, format))


def _checked(stamps: NDArray[np.float64], poses: NDArray[np.float64], path: Path) -> Trajectory:
    order = np.argsort(stamps, kind="stable")
    stamps, poses = stamps[order], poses[order]
    if len(stamps) > 1 and np.any(np.diff(stamps) <= 0):
        raise DatasetError("the trajectory repeats a stamp", path)
    return Trajectory(stamps, poses, str(path))


class RePosedSequence(PosedSequence):
    """`base` with its poses replaced by a trajectory's at its frames' stamps (its frames whose
    stamps the trajectory does not cover are left out of the pose table)."""

    def __init__(self, base: PosedSequence, trajectory: Trajectory) -> None:
        super().__init__(base.root)
        self.base = base
        self.format_name = base.format_name  # type: ignore[misc]
        self.environment = base.environment
        table = base.pose_table()
        poses, covered = trajectory.at(table.timestamps)
        self._table = PoseTable(poses[covered], table.timestamps[covered], table.indices[covered])
        self._poses = dict(zip(self._table.indices.tolist(), self._table.poses))
        self.uncovered = int((~covered).sum())
        self.skipped, self.timestamps_nominal = base.skipped, base.timestamps_nominal

    @property
    def num_frames(self) -> int:
        return self.base.num_frames

    def frame(self, index: int) -> Frame:
        if index not in self._poses:
            raise DatasetError(f"frame {index}: the corrected trajectory does not cover its stamp", self.root)
        return replace(self.base.frame(index), pose=self._poses[index])

    def pose_table(self) -> PoseTable:
        return self._table

    @property
    def intrinsics(self) -> Intrinsics:
        return self.base.intrinsics

    @property
    def up(self) -> NDArray[np.float64] | None:
        return self.base.up

    @property
    def has_depth(self) -> bool:
        return self.base.has_depth

    @property
    def scene_mesh_path(self) -> Path | None:
        return self.base.scene_mesh_path

    def describe(self) -> dict[str, Any]:
        return self.base.describe()
