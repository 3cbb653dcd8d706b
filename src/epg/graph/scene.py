"""A scene cloud stored with a map, in its extras (for ICP and visible-point overlaps)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from epg.geometry.points import SceneCloud
from epg.graph.epg import EmbeddingPoseGraph

SCENE_POINTS_KEY = "scene_points"
"""`EmbeddingPoseGraph.extras` key of a scene cloud stored with a map (float32 [M, 3])."""

SCENE_VOXEL_KEY = "scene_voxel"
"""`extras` key of the voxel size (metres, float32 [1]) the stored cloud was made with."""

def scene_cloud_extras(cloud: SceneCloud) -> dict[str, NDArray[np.float32]]:
    """The `extras` arrays that store `cloud` with a map (points float32 [M, 3], voxel)."""
    extras = {SCENE_POINTS_KEY: np.ascontiguousarray(cloud.points, dtype=np.float32)}
    if cloud.voxel is not None:
        extras[SCENE_VOXEL_KEY] = np.array([cloud.voxel], dtype=np.float32)
    return extras


def attach_scene_cloud(graph: EmbeddingPoseGraph, cloud: SceneCloud) -> None:
    """Store `cloud` with a map (`graph.extras['scene_points']`, float32 [M, 3])."""
    graph.extras.update(scene_cloud_extras(cloud))


def graph_scene_cloud(graph: EmbeddingPoseGraph) -> SceneCloud | None:
    """The scene cloud stored with a map, or None when it has none."""
    points = graph.extras.get(SCENE_POINTS_KEY)
    if points is None:
        return None
    voxel = graph.extras.get(SCENE_VOXEL_KEY)
    return SceneCloud(points=np.asarray(points, dtype=np.float32),
                      voxel=None if voxel is None else float(np.asarray(voxel).reshape(-1)[0]),
                      source="stored with the map")
