"""What every reader yields: frames with a pose, a timestamp and lazily loaded images."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.io.images import read_image_file

DEPTH_DTYPES = (np.uint16, np.float32)
"""Depth images are 16-bit integers (PNG; value * depth_scale = metres) or float32 (TIFF)."""

cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
"""OpenCV logs nothing: its WARN or ERROR line on an unreadable image would precede our one-line
DatasetError (process-wide; every image read goes through this module or after it)."""


def read_rgb(path: Path) -> NDArray[np.uint8]:
    """An RGB uint8 image [H, W, 3]; a missing, empty or undecodable file raises DatasetError.

    The bytes are read by Python and decoded in memory (any file name works)."""
    image = read_image_file(path, cv2.IMREAD_COLOR, DatasetError, "image")
    return cast(NDArray[np.uint8], cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def read_depth(path: Path, scale: float, invalid: Sequence[int] = (0,)) -> NDArray[np.float32]:
    """A depth image in metres [H, W] float32 with NaN at invalid pixels.

    `scale` converts stored values to metres (1/1000 for millimetre PNGs); stored values in
    `invalid` (e.g. 0 and 65535 for 7-Scenes) become NaN.
    """
    raw = read_image_file(path, cv2.IMREAD_UNCHANGED, DatasetError, "depth")
    return depth_in_metres(raw, scale, invalid, path)


def depth_in_metres(raw: NDArray[Any], scale: float, invalid: Sequence[int] = (0,),
                    source: str | Path = "depth") -> NDArray[np.float32]:
    """Stored depth values [H, W] -> metres, NaN at invalid pixels (see `read_depth`)."""
    if raw.ndim != 2:
        raise DatasetError(f"depth image must have one channel, got shape {raw.shape}", source)
    if raw.dtype not in DEPTH_DTYPES:
        bits = raw.dtype.itemsize * 8
        raise DatasetError(f"depth image is {bits}-bit ({raw.dtype}); expected a 16-bit image "
                           f"(uint16 PNG, value x depth_scale = metres) or float32", source)
    if not (scale > 0 and np.isfinite(scale)):
        raise DatasetError(f"depth scale must be positive, got {scale}", source)
    depth = raw.astype(np.float32) * np.float32(scale)
    bad = ~np.isfinite(depth) | (depth <= 0)
    for value in invalid:
        bad |= raw == value
    depth[bad] = np.nan
    return depth


@dataclass(frozen=True)
class Frame:
    """One posed image of a sequence; images are read only when asked for."""

    index: int
    """Position of the frame in its sequence (0-based, over all frames including skipped ones)."""
    frame_id: str
    """Dataset-relative path of the colour image; what a map stores to find the image again."""
    timestamp: float
    """Seconds."""
    pose: NDArray[np.float64]
    """T_world_cam 4x4, OpenCV camera axes, metres."""
    intrinsics: Intrinsics
    image_path: Path
    depth_path: Path | None = None
    depth_scale: float = 0.001
    depth_invalid: tuple[int, ...] = (0,)
    depth_intrinsics: Intrinsics | None = None
    """Intrinsics of the depth image when it differs from the colour image (ScanNet)."""
    image_loader: Callable[[], NDArray[np.uint8]] | None = None
    """Where the pixels come from when not from `image_path` (in-memory sequences)."""
    depth_loader: Callable[[], NDArray[np.float32]] | None = None

    def image(self) -> NDArray[np.uint8]:
        """RGB uint8 [H, W, 3]."""
        if self.image_loader is not None:
            return self.image_loader()
        return read_rgb(self.image_path)

    def depth(self) -> NDArray[np.float32] | None:
        """Depth in metres [H, W] float32, NaN where invalid; None when the dataset has none."""
        if self.depth_loader is not None:
            return self.depth_loader()
        if self.depth_path is None:
            return None
        return read_depth(self.depth_path, self.depth_scale, self.depth_invalid)


@dataclass
class PoseTable:
    """All poses of a sequence, read without decoding any image (what the builder needs first)."""

    poses: NDArray[np.float64]
    """[N, 4, 4] T_world_cam of the usable frames."""
    timestamps: NDArray[np.float64]
    """[N] seconds, non-decreasing."""
    indices: NDArray[np.int64]
    """[N] frame index of each usable pose in the sequence."""

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def select(self, frames: slice | None) -> PoseTable:
        """The rows whose frame index lies in `frames` (`--frames A:B`, B exclusive).

        Negative bounds count from the end of the sequence as seen by the table (its largest
        index + 1); a step keeps every step-th index from the start.
        """
        if frames is None:
            return self
        n = int(self.indices.max()) + 1 if len(self.indices) else 0
        start, stop, step = frames.indices(n)
        if step <= 0:
            raise ValueError(f"frame step must be positive, got {step}")
        idx = self.indices
        keep = (idx >= start) & (idx < stop) & ((idx - start) % step == 0)
        return PoseTable(self.poses[keep], self.timestamps[keep], np.asarray(idx[keep], np.int64))


@dataclass
class SkippedPose:
    """A frame whose pose was refused, with where it came from and why."""

    index: int
    source: str
    reason: str


class PosedSequence(ABC):
    """A posed image sequence on disk. Subclasses parse one dataset layout.

    Construction reads only the small text files (poses, calibration, timestamps) and raises
    DatasetError naming the file and the problem; images are decoded per frame on demand.
    Frames with unusable poses are left out of `pose_table()` and recorded in `skipped`.
    """

    format_name: ClassVar[str] = ""
    nominal_rate_hz: ClassVar[float | None] = None
    """Frame rate assumed when the dataset has no timestamps (then `timestamps_nominal`)."""
    takes_options: ClassVar[bool] = False
    """Whether the constructor takes `options` (an `epg.data.options.ReaderOptions`)."""
    option_names: ClassVar[frozenset[str]] = frozenset()
    """The `ReaderOptions` fields it uses (others set are refused by `open_sequence`)."""
    environment: str = "indoor"
    """`indoor` or `outdoor` (an `epg.presets` name): the grid and vote defaults a map of this
    dataset gets. Readers of outdoor layouts (KITTI) override it; a folder may set it."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.skipped: list[SkippedPose] = []
        self.timestamps_nominal = False
        self.notes: list[str] = []
        """What the reader chose for the user to see (topics, frames, tolerances, warnings)."""
        self.camera_origin = "the dataset's calibration"
        """Where the intrinsics came from (printed by every build)."""
        self.camera_distortion = "none"
        """The distortion the reader undistorts frames with, or `none` (printed by every build)."""

    @property
    @abstractmethod
    def num_frames(self) -> int:
        """Number of frames in the sequence, including those with unusable poses."""

    @abstractmethod
    def frame(self, index: int) -> Frame:
        """Frame `index` (0 <= index < num_frames); raises DatasetError if its pose is unusable."""

    @abstractmethod
    def pose_table(self) -> PoseTable:
        """Poses and timestamps of all usable frames, in time order."""

    @property
    @abstractmethod
    def intrinsics(self) -> Intrinsics:
        """Colour camera intrinsics (of the first frame when they vary)."""

    @property
    def up(self) -> NDArray[np.float64] | None:
        """Gravity up in world coordinates when the dataset defines it, else None."""
        return None

    @property
    def has_depth(self) -> bool:
        return False

    @property
    def scene_mesh_path(self) -> Path | None:
        """A scene mesh or point cloud file that ships with the dataset (ScanNet), if any."""
        return None

    def frames(self, indices: Sequence[int] | None = None) -> Iterator[Frame]:
        """Frames in order (all usable ones when `indices` is None), loaded lazily."""
        for i in self.pose_table().indices if indices is None else indices:
            yield self.frame(int(i))

    def close(self) -> None:
        """Release the files a reader holds open to decode frames (a bag); frames asked for
        later open them again. Readers of plain files hold none."""

    def __enter__(self) -> PosedSequence:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> dict[str, Any]:
        """A JSON-able description saved in maps built from this sequence."""
        up = self.up
        return {"format": self.format_name, "root": str(self.root.resolve()),
                "frames": self.num_frames, "skipped_poses": len(self.skipped),
                "timestamps_nominal": self.timestamps_nominal,
                "nominal_rate_hz": self.nominal_rate_hz,
                "has_depth": self.has_depth,
                "environment": self.environment,
                "up": None if up is None else [float(x) for x in up],
                "intrinsics": self.intrinsics.to_dict()}
