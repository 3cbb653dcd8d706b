"""Pieces shared by the dataset readers: text/JSON parsing and a sequence held as per-frame lists.

Every parser raises DatasetError naming the file and, where there is one, the line, so a user
sees one clear line such as `poses.txt: expected 12 numbers, found 11 (line 7)`.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.data.frame import Frame, PosedSequence, PoseTable, SkippedPose
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import normalize_vector, orthonormalize, pose_problems
from epg.io.images import read_image_bytes, read_image_file


def read_lines(path: Path, comment: str = "#") -> list[tuple[int, str]]:
    """(1-based line number, stripped text) of the non-blank, non-comment lines of a text file."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig", errors="surrogateescape")
    except FileNotFoundError:
        raise DatasetError("file is missing", path) from None
    except OSError as e:
        raise DatasetError(f"cannot read file ({e.strerror})", path) from None
    lines = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not (comment and line.startswith(comment)):
            lines.append((number, line))
    return lines


def parse_floats(tokens: Iterable[str], path: Path, line: int | None = None,
                 what: str = "value") -> list[float]:
    """`tokens` as floats (`inf`, `-inf`, `nan` allowed); non-numeric text raises DatasetError."""
    values = []
    for token in tokens:
        try:
            values.append(float(token))
        except ValueError:
            where = f" (line {line})" if line is not None else ""
            raise DatasetError(f"non-numeric {what} '{token}'{where}", path) from None
    return values


def read_rows(path: Path, counts: int | Sequence[int], comment: str = "#",
              ) -> tuple[NDArray[np.float64], list[int]]:
    """A numeric table ([rows, n]) and the line number of each row; each row has n of `counts`.

    Commas count as separators, so `1,2,3` and `1 2 3` both parse.
    """
    allowed = (counts,) if isinstance(counts, int) else tuple(counts)
    rows: list[list[float]] = []
    numbers: list[int] = []
    for number, line in read_lines(path, comment):
        values = parse_floats(line.replace(",", " ").split(), path, number)
        if (rows and len(values) != len(rows[0])) or len(values) not in allowed:
            want = " or ".join(str(c) for c in allowed)
            raise DatasetError(f"expected {want} numbers, found {len(values)} (line {number})",
                               path)
        rows.append(values)
        numbers.append(number)
    n = len(rows[0]) if rows else allowed[0]
    return np.asarray(rows, dtype=np.float64).reshape(-1, n), numbers


def read_numbers(path: Path) -> NDArray[np.float64]:
    """All numbers of a text file, in order, whatever the line breaks or commas."""
    values: list[float] = []
    for number, line in read_lines(path):
        values += parse_floats(line.replace(",", " ").split(), path, number)
    return np.asarray(values, dtype=np.float64)


def read_matrix(path: Path, shape: tuple[int, int]) -> NDArray[np.float64]:
    """A whole file holding exactly one matrix of `shape` (any line breaks)."""
    values = read_numbers(path)
    want = shape[0] * shape[1]
    if values.size != want:
        raise DatasetError(f"expected {want} numbers (a {shape[0]}x{shape[1]} matrix), "
                           f"found {values.size}", path)
    return values.reshape(shape)


def read_json(path: Path) -> Any:
    """A parsed JSON file; a missing or malformed one raises DatasetError with the line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetError("file is missing", path) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"invalid JSON: {e.msg} (line {e.lineno})", path) from None


def json_number(d: dict[str, Any], key: str, path: Path, default: float | None = None) -> float:
    """`d[key]` as a finite float (or `default` when absent); anything else raises DatasetError."""
    if key not in d:
        if default is None:
            raise DatasetError(f"'{key}' is missing", path)
        return default
    value = d[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise DatasetError(f"'{key}' must be a finite number, got {value!r}", path)
    return float(value)


def json_up(d: dict[str, Any], path: Path) -> NDArray[np.float64] | None:
    """The optional `up` entry of a JSON config as a unit 3-vector."""
    if d.get("up") is None:
        return None
    try:
        return normalize_vector(np.asarray(d["up"], dtype=np.float64), "up")
    except (ValueError, TypeError):
        raise DatasetError(f"'up' must be a non-zero 3-vector, got {d['up']!r}", path) from None


def intrinsics_from_matrix(K: NDArray[np.float64], size: tuple[int, int], path: Path) -> Intrinsics:
    """Intrinsics from a 3x3 (or larger, top-left used) camera matrix and (width, height)."""
    if not np.isfinite(K[:3, :3]).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError("camera matrix must be finite with positive focal lengths", path)
    return checked_intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                              size[0], size[1], path)


def checked_intrinsics(fx: float, fy: float, cx: float, cy: float, width: float, height: float,
                       path: Path) -> Intrinsics:
    """Intrinsics whose values make sense (see `Intrinsics`); else DatasetError naming `path`."""
    try:
        return Intrinsics(fx, fy, cx, cy, width, height)  # type: ignore[arg-type]
    except ValueError as exc:
        raise DatasetError(f"camera: {exc}", path) from None


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image: read from the header for PNG, else by decoding it once.

    JPEGs are decoded because their EXIF orientation can swap the sides that `read_rgb` returns.
    """
    head = read_image_bytes(path, DatasetError, "image", 24)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) == 24:
        width, height = struct.unpack(">II", head[16:24])
        return int(width), int(height)
    image = read_image_file(path, cv2.IMREAD_COLOR, DatasetError, "image")
    return image.shape[1], image.shape[0]


class ListedSequence(PosedSequence):
    """A sequence whose frames are all known after reading the text files (every reader here).

    A subclass parses its layout in `__init__` and calls `_set_frames` once; this class then
    validates the poses, records the unusable ones in `skipped`, and serves `frame`,
    `pose_table` and `intrinsics`.
    """

    def __init__(self, root: str | Path) -> None:
        super().__init__(root)
        self._images: list[str] = []
        self._depths: list[str | None] = []
        self._poses = np.zeros((0, 4, 4))
        self._times = np.zeros(0)
        self._usable = np.zeros(0, dtype=bool)
        self._frame_intrinsics: list[Intrinsics] = []
        self._depth_intrinsics: Intrinsics | None = None
        self._depth_scale = 0.001
        self._depth_invalid: tuple[int, ...] = (0,)
        self._skip_reason: dict[int, SkippedPose] = {}
        self._table: PoseTable | None = None
        self._ids: dict[str, int] | None = None

    def _nominal_times(self, numbers: Sequence[int] | NDArray[np.int64]) -> NDArray[np.float64]:
        """Timestamps from frame numbers at the nominal rate; marks them as nominal."""
        assert self.nominal_rate_hz is not None
        self.timestamps_nominal = True
        return np.asarray(numbers, dtype=np.float64) / float(self.nominal_rate_hz)

    def _skip(self, index: int, source: str, reason: str) -> None:
        """Record that frame `index` has no usable pose (before or during `_set_frames`)."""
        skipped = SkippedPose(index, source, reason)
        self.skipped.append(skipped)
        self._skip_reason[index] = skipped

    def _set_frames(self, images: Sequence[str], poses: NDArray[np.float64],
                    sources: Sequence[str], timestamps: NDArray[np.float64],
                    intrinsics: Intrinsics | Sequence[Intrinsics],
                    depths: Sequence[str | None] | None = None,
                    depth_scale: float = 0.001, depth_invalid: tuple[int, ...] = (0,),
                    depth_intrinsics: Intrinsics | None = None,
                    where: str | Path | None = None) -> None:
        """Store the frames; skip poses that fail `pose_problems` and snap the others.

        `images` and `depths` are paths relative to `root`; `sources` says where each pose came
        from (`file:line`); frames already passed to `_skip` keep their reason. `where` is the
        file named in errors about the frame list (no frames, a non-finite timestamp).
        """
        n = len(images)
        if n == 0:
            raise DatasetError("no frames found", where or self.root)
        poses = np.asarray(poses, dtype=np.float64).reshape(n, 4, 4)
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(n)
        bad_time = np.flatnonzero(~np.isfinite(timestamps))
        if bad_time.size:
            raise DatasetError(f"timestamp of frame {bad_time[0]} is not finite",
                               where or self.root)
        usable = np.ones(n, dtype=bool)
        for i, problem in enumerate(pose_problems(poses)):
            if i in self._skip_reason:
                usable[i] = False
            elif problem is not None:
                usable[i] = False
                self._skip(i, sources[i], problem)
        self.skipped.sort(key=lambda s: s.index)
        poses = poses.copy()
        poses[usable] = orthonormalize(poses[usable])
        self._images = list(images)
        self._depths = list(depths) if depths is not None else [None] * n
        self._poses, self._times, self._usable = poses, timestamps, usable
        self._frame_intrinsics = ([intrinsics] * n if isinstance(intrinsics, Intrinsics)
                                  else list(intrinsics))
        self._depth_scale, self._depth_invalid = float(depth_scale), tuple(depth_invalid)
        self._depth_intrinsics = depth_intrinsics
        self._table, self._ids = None, None

    @property
    def num_frames(self) -> int:
        return len(self._images)

    @property
    def intrinsics(self) -> Intrinsics:
        return self._frame_intrinsics[0]

    @property
    def has_depth(self) -> bool:
        return any(d is not None for d in self._depths)

    def frame(self, index: int) -> Frame:
        if not 0 <= index < self.num_frames:
            raise IndexError(f"frame {index} out of range (sequence has {self.num_frames})")
        if index in self._skip_reason:
            skipped = self._skip_reason[index]
            raise DatasetError(f"frame {index} has no usable pose: {skipped.reason}",
                               skipped.source)
        depth = self._depths[index]
        return Frame(index=index, frame_id=self._images[index],
                     timestamp=float(self._times[index]), pose=self._poses[index].copy(),
                     intrinsics=self._frame_intrinsics[index],
                     image_path=self.root / self._images[index],
                     depth_path=None if depth is None else self.root / depth,
                     depth_scale=self._depth_scale, depth_invalid=self._depth_invalid,
                     depth_intrinsics=self._depth_intrinsics)

    def index_of(self, frame_id: str) -> int | None:
        """The index of the frame whose `frame_id` is `frame_id` (None when there is none)."""
        if self._ids is None or len(self._ids) != len(self._images):
            self._ids = {name: i for i, name in enumerate(self._images)}
        return self._ids.get(frame_id)

    def pose_table(self) -> PoseTable:
        if self._table is None:
            indices = np.flatnonzero(self._usable)
            order = indices[np.argsort(self._times[indices], kind="stable")]
            self._table = PoseTable(poses=self._poses[order].copy(),
                                    timestamps=self._times[order].copy(),
                                    indices=order.astype(np.int64))
        return self._table
