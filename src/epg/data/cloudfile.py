"""Cloud files: PLY (mesh vertices or point clouds, via plyfile) and the NPZ epg writes."""

from __future__ import annotations

import contextlib
import time
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.errors import CloudFileError, EpgError
from epg.geometry.points import SceneCloud, voxel_downsample
from epg.io.atomic import atomic_output

CLOUD_SUFFIXES = (".ply", ".npz")

_PLY_VOXEL = "epg voxel "


def _ply_module() -> Any:
    try:
        import plyfile
    except ImportError:
        raise EpgError("reading and writing PLY clouds needs plyfile: "
                       "pip install 'epg[icp]' (or pip install plyfile)") from None
    return plyfile

def _read_ply(path: Path) -> tuple[NDArray[np.float32], NDArray[np.float32] | None, float | None]:
    plyfile = _ply_module()
    try:
        data = plyfile.PlyData.read(str(path))
    except FileNotFoundError:
        raise CloudFileError("file is missing", path) from None
    except Exception as e:
        raise CloudFileError(f"not a readable PLY file ({e})", path) from None
    if "vertex" not in data:
        raise CloudFileError("PLY file has no vertex element", path)
    vertex = data["vertex"].data
    names = vertex.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise CloudFileError("PLY vertices have no x, y, z properties", path)
    points = np.stack([vertex[a] for a in "xyz"], axis=1).astype(np.float32)
    normals = (np.stack([vertex[a] for a in ("nx", "ny", "nz")], axis=1).astype(np.float32)
               if {"nx", "ny", "nz"} <= set(names) else None)
    voxel = None
    for comment in data.comments:
        if comment.startswith(_PLY_VOXEL):
            with contextlib.suppress(ValueError):
                voxel = float(comment[len(_PLY_VOXEL):])
    return points, normals, voxel

def read_mesh_faces(path: Path) -> NDArray[np.int64] | None:
    """Triangles [F, 3] of a PLY mesh (polygons fanned into triangles), None without faces."""
    plyfile = _ply_module()
    data = plyfile.PlyData.read(str(path))
    if "face" not in data:
        return None
    face = data["face"].data
    name = next((n for n in ("vertex_indices", "vertex_index") if n in (face.dtype.names or ())), None)
    if name is None or len(face) == 0:
        return None
    triangles = [[poly[0], poly[i], poly[i + 1]] for poly in face[name] for i in range(1, len(poly) - 1)]
    return np.asarray(triangles, dtype=np.int64).reshape(-1, 3)

def _write_ply(path: Path, points: NDArray[np.float32], normals: NDArray[np.float32] | None,
               comments: Iterable[str]) -> None:
    plyfile = _ply_module()
    fields = [(a, "f4") for a in "xyz"] + ([(a, "f4") for a in ("nx", "ny", "nz")]
                                            if normals is not None else [])
    vertex = np.empty(points.shape[0], dtype=fields)
    for i, a in enumerate("xyz"):
        vertex[a] = points[:, i]
    if normals is not None:
        for i, a in enumerate(("nx", "ny", "nz")):
            vertex[a] = normals[:, i]
    element = plyfile.PlyElement.describe(vertex, "vertex")
    plyfile.PlyData([element], text=False, comments=list(comments)).write(str(path))

def load_scene_cloud(path: str | Path, voxel: float | None = None) -> SceneCloud:
    """A cloud from a `.ply` (vertices of a mesh or point cloud) or a `.npz` saved by epg.

    With `voxel`, the points are averaged per voxel (meshes have uneven vertex density).
    """
    path = Path(path)
    start = time.perf_counter()
    if not path.is_file():
        raise CloudFileError("file is missing", path)
    stored_voxel: float | None = None
    suffix = path.suffix.lower()
    if suffix == ".ply":
        points, normals, stored_voxel = _read_ply(path)
    elif suffix == ".npz":
        if not zipfile.is_zipfile(path):
            raise CloudFileError("not an npz file (expected numpy's zip of arrays)", path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if "points" not in data:
                    raise CloudFileError("npz file has no 'points' array", path)
                points = np.asarray(data["points"], dtype=np.float32)
                normals = np.asarray(data["normals"], np.float32) if "normals" in data else None
                stored_voxel = float(data["voxel"]) if "voxel" in data else None
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise CloudFileError(f"not a readable npz file ({e})", path) from None
    else:
        raise CloudFileError(f"unknown cloud file type '{path.suffix}' (expected .ply or .npz)", path)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CloudFileError(f"points have shape {points.shape}, expected (M, 3)", path)
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        raise CloudFileError("cloud has no finite points", path)
    points = points[finite]
    normals = None if normals is None else normals[finite]
    if voxel is not None:
        points = voxel_downsample(points, voxel).astype(np.float32)
        normals = None
    return SceneCloud(points=points, normals=normals,
                      voxel=voxel if voxel is not None else stored_voxel,
                      source=f"file {path}", build_seconds=time.perf_counter() - start)

def save_scene_cloud(cloud: SceneCloud, path: str | Path) -> Path:
    """Write `cloud` to `.ply` (binary, float32 vertices) or `.npz` (points, normals, voxel)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise CloudFileError(f"unknown cloud file type '{path.suffix}' (expected .ply or .npz)", path)
    with atomic_output(path, suffixes=CLOUD_SUFFIXES) as tmp:
        if suffix == ".ply":
            comments = [f"epg scene cloud: {cloud.source}"]
            if cloud.voxel is not None:
                comments.append(f"{_PLY_VOXEL}{cloud.voxel!r}")
            _write_ply(tmp, cloud.points, cloud.normals, comments)
        else:
            arrays: dict[str, NDArray[Any]] = {"points": np.asarray(cloud.points, np.float32)}
            if cloud.normals is not None:
                arrays["normals"] = np.asarray(cloud.normals, np.float32)
            if cloud.voxel is not None:
                arrays["voxel"] = np.float64(cloud.voxel)
            with open(tmp, "wb") as f:
                np.savez(f, allow_pickle=False, **arrays)
    return path
