"""ScanNet scenes exported by the official SensReader (`color/ depth/ pose/ intrinsic/`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from epg.data.common import ListedSequence, image_size, intrinsics_from_matrix, read_matrix
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics

MESH_SUFFIX = "_vh_clean_2.ply"


def _numbered(folder: Path, suffix: str) -> dict[int, str]:
    """Files `N<suffix>` of a folder by their integer N."""
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        raise DatasetError("folder is missing", folder) from None
    return {int(name[: -len(suffix)]): name for name in names
            if name.endswith(suffix) and name[: -len(suffix)].isdigit()}


class ScanNetSequence(ListedSequence):
    """An exported ScanNet scene folder.

    Files: `color/N.jpg`, `depth/N.png` (uint16 millimetres, 0 invalid), `pose/N.txt` (4x4
    camera-to-world, OpenCV axes, metres), `intrinsic/intrinsic_color.txt` and
    `intrinsic/intrinsic_depth.txt` (4x4 each). Frames are sorted by N numerically. The depth
    images have their own intrinsics (`Frame.depth_intrinsics`); image sizes are read from the
    first colour and depth image.

    Timestamps are nominal: N / 30 Hz. Lost-tracking poses (`-inf` entries) and other unusable
    poses are skipped and recorded in `skipped` with source `pose/N.txt`. Up is +z. The scene
    mesh `<scene>_vh_clean_2.ply` is looked for in the folder and its parent.
    """

    format_name: ClassVar[str] = "scannet"
    nominal_rate_hz: ClassVar[float | None] = 30.0

    def __init__(self, root: str | Path) -> None:
        super().__init__(root)
        if not self.root.is_dir():
            raise DatasetError("folder is missing", self.root)
        pose_files = _numbered(self.root / "pose", ".txt")
        if not pose_files:
            raise DatasetError("no N.txt pose files", self.root / "pose")
        colors = _numbered(self.root / "color", ".jpg") or _numbered(self.root / "color", ".png")
        depth_dir = self.root / "depth"
        depth_files = _numbered(depth_dir, ".png") if depth_dir.is_dir() else {}
        numbers = sorted(pose_files)
        missing = [n for n in numbers if n not in colors]
        if missing:
            raise DatasetError(f"no colour image for frame {missing[0]} "
                               f"({len(missing)} missing)", self.root / "color")
        images = [f"color/{colors[n]}" for n in numbers]
        depths = [f"depth/{depth_files[n]}" if n in depth_files else None for n in numbers]
        sources = [f"pose/{pose_files[n]}" for n in numbers]
        poses = np.stack([read_matrix(self.root / s, (4, 4)) for s in sources])
        intrinsics = self._read_intrinsics("intrinsic_color.txt", images[0])
        first_depth = next((d for d in depths if d is not None), None)
        depth_intrinsics = (self._read_intrinsics("intrinsic_depth.txt", first_depth)
                            if first_depth is not None
                            and (self.root / "intrinsic" / "intrinsic_depth.txt").exists()
                            else None)
        self._mesh = self._find_mesh()
        self._set_frames(images, poses, sources, self._nominal_times(numbers), intrinsics,
                         depths=depths, depth_scale=0.001, depth_invalid=(0,),
                         depth_intrinsics=depth_intrinsics)

    def _read_intrinsics(self, name: str, image: str) -> Intrinsics:
        path = self.root / "intrinsic" / name
        size = image_size(self.root / image)
        return intrinsics_from_matrix(read_matrix(path, (4, 4)), size, path)

    def _find_mesh(self) -> Path | None:
        """`<scene>_vh_clean_2.ply` named after the folder or its parent, else the only one here."""
        names = {self.root.name, self.root.resolve().parent.name}
        for folder in (self.root, self.root.resolve().parent):
            for name in names:
                if (folder / f"{name}{MESH_SUFFIX}").is_file():
                    return folder / f"{name}{MESH_SUFFIX}"
        here = sorted(self.root.glob(f"*{MESH_SUFFIX}"))
        return here[0] if len(here) == 1 else None

    @property
    def up(self) -> NDArray[np.float64]:
        return np.array([0.0, 0.0, 1.0])

    @property
    def scene_mesh_path(self) -> Path | None:
        return self._mesh
