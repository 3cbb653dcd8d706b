"""Pick the reader for a dataset folder: format detection, the reader registry, frame ranges."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

from epg.data.folder import FolderSequence
from epg.data.frame import PosedSequence
from epg.data.kitti import KittiSequence
from epg.data.nerf import NerfSequence
from epg.data.options import TUM_OPTIONS, ReaderOptions
from epg.data.rosbag import RosbagSequence, is_bag
from epg.data.scannet import ScanNetSequence
from epg.data.sevenscenes import SevenScenesSequence
from epg.data.tum import TumSequence
from epg.errors import DatasetError

FORMATS: dict[str, type[PosedSequence]] = {
    cls.format_name: cls
    for cls in (SevenScenesSequence, ScanNetSequence, KittiSequence, TumSequence,
                NerfSequence, FolderSequence, RosbagSequence)
}
"""Reader class of each format name (`--format NAME`)."""

_SIGNATURES = (
    ("nerf", "transforms.json"),
    ("folder", "poses.csv"),
    ("scannet", "color/ and pose/"),
    ("tum", "rgb.txt and groundtruth.txt"),
    ("kitti", "calib.txt and image_0/ or image_2/"),
    ("7scenes", "frame-XXXXXX.pose.txt"),
    ("rosbag", "a ROS 2 bag's metadata.yaml"),
)


def _matches(name: str, root: Path) -> bool:
    if name == "rosbag":
        return is_bag(root)
    if name == "nerf":
        return (root / "transforms.json").is_file()
    if name == "folder":
        return (root / "poses.csv").is_file()
    if name == "scannet":
        return (root / "color").is_dir() and (root / "pose").is_dir()
    if name == "tum":
        return (root / "rgb.txt").is_file() and (root / "groundtruth.txt").is_file()
    if name == "kitti":
        return (root / "calib.txt").is_file() and any(
            (root / f"image_{k}").is_dir() for k in (0, 2))
    return next(root.glob("frame-*.pose.txt"), None) is not None


def detect_format(path: str | Path) -> str:
    """The format name of the dataset at `path` (a folder, a NeRF `.json` file, or a ROS bag:
    a `.bag`, `.mcap` or `.db3` file or a ROS 2 bag folder)."""
    root = Path(path)
    if not root.exists():
        raise DatasetError("dataset path does not exist", root)
    if root.is_file():
        if root.suffix == ".json":
            return "nerf"
        if is_bag(root):
            return "rosbag"
        raise DatasetError("expected a dataset folder, a NeRF transforms .json file or a ROS bag "
                           "(.bag, .mcap, .db3)", root)
    for name, _ in _SIGNATURES:
        if _matches(name, root):
            return name
    looked_for = "; ".join(f"{what} ({name})" for name, what in _SIGNATURES)
    raise DatasetError(f"unknown dataset layout; looked for {looked_for}", root)


def open_sequence(path: str | Path, format: str = "auto", reader_options: ReaderOptions | None = None,
                  **options: Any) -> PosedSequence:
    """The reader of `format` (detected when "auto") opened on `path`.

    `reader_options` are the user's settings (CLI flags, a protocol's `options`): readers that
    take them get them, the others refuse any that are set. `options` are keyword arguments of
    the reader class (e.g. `camera=2` for KITTI).
    """
    if not Path(path).exists():
        raise DatasetError("dataset path does not exist", path)
    name = detect_format(path) if format == "auto" else format
    if name not in FORMATS:
        raise DatasetError(f"unknown dataset format '{name}'; known: auto, "
                           + ", ".join(FORMATS), path)
    cls = FORMATS[name]
    if reader_options is not None:
        refused = reader_options.changed_for(cls.option_names)
        if refused:
            flags = ", ".join(f"--{n.replace('_', '-')}" for n in refused)
            verb = "apply" if len(refused) > 1 else "applies"
            where = "TUM datasets" if set(refused) <= TUM_OPTIONS else "ROS bags"
            raise DatasetError(f"{flags} {verb} to {where}, not to a '{name}' dataset", path)
        if cls.takes_options:
            options = {"options": reader_options, **options}
    try:
        inspect.signature(cls).bind(path, **options)
    except TypeError as e:
        raise DatasetError(f"bad option for format '{name}': {e}", path) from None
    return cls(path, **options)
