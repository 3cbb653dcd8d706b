"""A corrected trajectory from SLAM (after a loop closure) and a sequence re-posed by it.

Read from a TUM trajectory (`stamp tx ty tz qx qy qz qw` per line, camera pose in the world,
`#` comments: the SLAM convention) or a folder's `poses.csv` (`epg.data.folder`). Poses at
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
from epg.geometry.poses import pose_problems, tum_to_matrix

STAMP_TOLERANCE_S = 1e-6
"""A stamp this close to the trajectory's first or last one is covered by it."""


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


def read_trajectory(path: str | Path) -> Trajectory:
    """A TUM trajectory file, or a folder's `poses.csv` (the file or its folder)."""
    path = Path(path)
    if path.is_dir() or path.suffix.lower() == ".csv":
        from epg.data.folder import FolderSequence

        table = FolderSequence(path if path.is_dir() else path.parent).pose_table()
        return _checked(table.timestamps, table.poses, path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DatasetError(f"cannot read the trajectory ({exc.strerror or exc})", path) from None
    return parse_trajectory(text, path)


def parse_trajectory(text: str, source: str | Path = "trajectory") -> Trajectory:
    """A TUM trajectory's text (`stamp tx ty tz qx qy qz qw` lines, `#` comments); `source`
    names it in errors (a file, or a request body)."""
    path = Path(source)
    rows, lines = [], []
    for number, line in enumerate(text.splitlines(), 1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise DatasetError(f"line {number}: not numbers ({line.strip()[:60]!r})", path) from None
        if len(values) != 8:
            raise DatasetError(f"line {number}: {len(values)} values, a TUM trajectory has 8 "
                               "(stamp tx ty tz qx qy qz qw)", path)
        rows.append(values)
        lines.append(number)
    if not rows:
        raise DatasetError("the trajectory holds no pose", path)
    data = np.asarray(rows, dtype=np.float64)
    poses = tum_to_matrix(data[:, 1:])
    bad = [(n, p) for n, p in zip(lines, pose_problems(poses)) if p]
    if bad or not np.isfinite(data).all():
        number, problem = bad[0] if bad else (lines[int(np.flatnonzero(~np.isfinite(data).all(1))[0])],
                                              "not finite")
        raise DatasetError(f"line {number}: the pose is unusable ({problem})", path)
    return _checked(data[:, 0], poses, path)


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
