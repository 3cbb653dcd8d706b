"""Scene clouds of datasets: the shipped mesh when there is one, else fused depth frames.

Every `every`-th frame is back-projected with its pose and all points are averaged per voxel
(centroid), keeping only voxels seen in at least `min_frames` frames, which drops most flying
pixels and moving things.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg import checks
from epg.data.cloudfile import load_scene_cloud, read_mesh_faces
from epg.data.frame import Frame, PosedSequence
from epg.data.options import ReaderOptions
from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics, backproject
from epg.geometry.points import (
    VOXEL_RANGE,
    SceneCloud,
    VoxelAccumulator,
    sample_mesh_surface,
    voxel_downsample,
)

T = TypeVar("T")

def depth_intrinsics(frame: Frame, depth_shape: tuple[int, ...]) -> Intrinsics:
    """Intrinsics of a frame's depth image (its own when the dataset has them), at its size."""
    intr = frame.depth_intrinsics or frame.intrinsics
    height, width = depth_shape[:2]
    return intr if (intr.width, intr.height) == (width, height) else intr.scaled(width, height)

MIN_DEPTH_SCALE = 0.25
"""Smallest depth-to-colour size ratio used (ScanNet's depth is 0.49 of its colour)."""


def depth_size_problem(depth_shape: tuple[int, ...], image_shape: tuple[int, ...],
                       aspect_tol: float = 0.02) -> str | None:
    """Why a depth image of `depth_shape` cannot go with a colour image of `image_shape`
    (None when it can): it must have the colour image's size, or its aspect ratio (within
    `aspect_tol`) at MIN_DEPTH_SCALE of its size or more, since its intrinsics are the colour
    camera's scaled (`depth_intrinsics`)."""
    (dh, dw), (ih, iw) = depth_shape[:2], image_shape[:2]
    if (dh, dw) == (ih, iw):
        return None
    if abs((dw / dh) / (iw / ih) - 1) > aspect_tol:
        return f"{dw}x{dh} pixels has another aspect ratio than the colour image ({iw}x{ih})"
    if dw < MIN_DEPTH_SCALE * iw:
        return f"{dw}x{dh} pixels is less than {MIN_DEPTH_SCALE:g} of the colour image's {iw}x{ih}"
    return None


def auto_stride(intrinsics: Intrinsics, voxel: float, max_depth: float) -> int:
    """Largest pixel stride whose sample spacing at `max_depth` is still below one voxel."""
    return max(1, int(voxel * min(intrinsics.fx, intrinsics.fy) / max_depth))

def _frame_indices(sequence: PosedSequence, frames: slice | Sequence[int] | None,
                   every: int) -> list[int]:
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    table = sequence.pose_table()
    if frames is None or isinstance(frames, slice):
        indices = table.select(frames).indices
    else:
        usable = set(table.indices.tolist())
        indices = np.array([i for i in frames if int(i) in usable], dtype=np.int64)
    return [int(i) for i in indices[::every]]

def _prefetch(load: Callable[[int], T], items: Sequence[int], workers: int) -> Iterator[T]:
    """`load(item)` for each item in order, at most 2 * workers loads ahead (bounded memory)."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        window: deque[Future[T]] = deque()
        for item in items:
            window.append(pool.submit(load, item))
            if len(window) > 2 * max(1, workers):
                yield window.popleft().result()
        while window:
            yield window.popleft().result()

def fuse_scene_cloud(sequence: PosedSequence, frames: slice | Sequence[int] | None = None,
                     every: int = 5, voxel: float = 0.02, max_depth: float = 4.0,
                     stride: int | None = None, min_frames: int = 2,
                     offset: ArrayLike = (0.0, 0.0, 0.0), workers: int = 2) -> SceneCloud:
    """Fuse every `every`-th depth frame of `sequence` (within `frames`) into a voxel cloud.

    `stride` defaults to `auto_stride` (pixel spacing at `max_depth` below one voxel). Voxels
    seen in fewer than `min_frames` fused frames (at most all of them) are dropped (1 keeps
    everything): flying pixels and passing people rarely repeat. `offset` is
    added to the world coordinates (the sequence's offset in a multi-sequence map).
    """
    checks.in_range("voxel", voxel, *VOXEL_RANGE)
    checks.count("every", every)
    checks.positive("max_depth", max_depth)
    checks.count("min_frames", min_frames)
    if stride is not None:
        checks.count("stride", stride)
    checks.finite_vector("offset", np.ravel(offset).tolist(), 3)
    if not sequence.has_depth:
        raise DatasetError("the dataset has no depth images to fuse a scene cloud from; "
                           "give a mesh or a cloud file instead", sequence.root)
    indices = _frame_indices(sequence, frames, every)

    def load(index: int) -> tuple[Frame, NDArray[np.float32] | None]:
        frame = sequence.frame(index)
        return frame, frame.depth()

    cloud = fuse_depth_frames(_prefetch(load, indices, workers), voxel, max_depth, stride, min_frames,
                              offset, f"depth frames of {sequence.root}")
    if cloud is None:
        raise DatasetError("no depth frame in the selected range", sequence.root)
    cloud.info["every"] = every
    return cloud


def fuse_depth_frames(frames: Iterable[tuple[Frame, NDArray[np.float32] | None]], voxel: float = 0.02,
                      max_depth: float = 4.0, stride: int | None = None, min_frames: int = 2,
                      offset: ArrayLike = (0.0, 0.0, 0.0), what: str = "depth frames"
                      ) -> SceneCloud | None:
    """One voxel cloud of (frame, depth in metres or None) pairs, as `fuse_scene_cloud` fuses
    a sequence's (a live map fuses its nodes' frames with it); None when no frame had depth."""
    start = time.perf_counter()
    shift = np.asarray(offset, dtype=np.float64).reshape(3)
    acc = VoxelAccumulator(voxel)
    used = 0
    for frame, depth in frames:
        if depth is None:
            continue
        intr = depth_intrinsics(frame, depth.shape)
        step = stride or auto_stride(intr, voxel, max_depth)
        acc.add(backproject(depth, intr, frame.pose, step, max_depth) + shift)
        used += 1
    if used == 0:
        return None
    points = acc.centroids(max(1, min(min_frames, used))).astype(np.float32)
    return SceneCloud(
        points=points, voxel=voxel, source=f"fused {used} {what}",
        build_seconds=time.perf_counter() - start,
        info={"frames": used, "max_depth": max_depth, "min_frames": min_frames,
              "raw_points": acc.points_in, "voxels": int(acc.keys.size),
              "accumulator_bytes": acc.nbytes})

def scene_cloud_for(sequence: PosedSequence, voxel: float = 0.02,
                    offset: ArrayLike = (0.0, 0.0, 0.0), **fuse: Any) -> SceneCloud:
    """The dataset's mesh when it ships one (its vertices plus points sampled on its faces),
    else a cloud fused from its depth.

    Mesh points are averaged on `voxel` too (even density); the `fuse` options
    (`fuse_scene_cloud`'s frames, every, max_depth...) only apply to fusion.
    """
    checks.in_range("voxel", voxel, *VOXEL_RANGE)
    mesh = sequence.scene_mesh_path
    if mesh is not None and Path(mesh).is_file():
        start = time.perf_counter()
        cloud = load_scene_cloud(mesh)
        surface = cloud.points.astype(np.float64)
        faces = read_mesh_faces(Path(mesh)) if Path(mesh).suffix.lower() == ".ply" else None
        if faces is not None:
            surface = np.concatenate([surface, sample_mesh_surface(surface, faces, voxel / 2)])
        points = voxel_downsample(surface + np.asarray(offset), voxel)
        return SceneCloud(points=points.astype(np.float32), voxel=voxel, source=f"mesh {mesh}",
                          build_seconds=time.perf_counter() - start,
                          info={"mesh_vertices": len(cloud)})
    return fuse_scene_cloud(sequence, voxel=voxel, offset=offset, **fuse)


def main(dataset: str | Path, output: str | Path, voxel: float = 0.02, frames: slice | None = None,
         every: int = 5, max_depth: float = 4.0, min_frames: int = 2, fuse: bool = False,
         format: str = "auto", reader_options: ReaderOptions | None = None) -> SceneCloud:
    """`epg cloud` as one call: the dataset's scene cloud (its mesh, or fused depth; `fuse`
    fuses even when a mesh ships) written to `output` (.ply or .npz); `reader_options` say
    what to take from a ROS bag."""
    from epg.data.cloudfile import CLOUD_SUFFIXES, save_scene_cloud
    from epg.data.detect import detect_format, open_sequence
    from epg.io.atomic import check_output

    check_output(output, [dataset], CLOUD_SUFFIXES, "cloud")
    options: dict[str, Any] = {"frames": frames, "every": every, "max_depth": max_depth,
                               "min_frames": min_frames}
    with open_sequence(dataset, detect_format(dataset) if format == "auto" else format,
                       reader_options) as sequence:
        cloud = (fuse_scene_cloud(sequence, voxel=voxel, **options) if fuse
                 else scene_cloud_for(sequence, voxel=voxel, **options))
    save_scene_cloud(cloud, output)
    return cloud
