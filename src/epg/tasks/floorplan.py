"""The map's scene cloud seen from above: a floor plan raster for the web app's top-down map.

Every cloud point is projected on the map's horizontal plane (`horizontal_basis`, the same
plan coordinates as the nodes'). A cell holding any point is seen floor; a cell with points
between OBSTACLE_BAND metres above the floor (the cloud's 2nd height percentile) is an
obstacle, shaded darker the taller it is (counters, tables, walls); the ceiling is above the
band and does not cover the plan. Cells with no point stay transparent (unknown).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from epg.geometry.poses import horizontal_basis, normalize_vector
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import graph_scene_cloud

MIN_CELL = 0.05
"""Smallest plan cell, metres (finer than most stored clouds' voxels is empty cells)."""
MAX_SIDE = 1024
"""Largest raster side, cells: a building-sized cloud gets larger cells, not a huge image."""
OBSTACLE_BAND = (0.15, 2.0)
"""Heights above the floor, metres, whose points are obstacles."""
FLOOR_RGBA = (236, 234, 226, 255)


@dataclass(frozen=True)
class FloorPlan:
    """A PNG raster (RGBA, `shape` (height, width) cells of `cell` metres) whose lower-left
    corner lies at plan `origin` (x, y); row 0 is the largest plan y (north up, as the map
    draws); `points`: the cloud points drawn."""

    png: bytes
    origin: tuple[float, float]
    cell: float
    shape: tuple[int, int]
    points: int


def floor_plan(graph: EmbeddingPoseGraph, max_side: int = MAX_SIDE) -> FloorPlan | None:
    """The floor plan of the map's stored scene cloud, None when it has none."""
    cloud = graph_scene_cloud(graph)
    if cloud is None or not len(cloud.points):
        return None
    up = normalize_vector(np.asarray(graph.grid.up, np.float64), "up")
    e1, e2 = horizontal_basis(up)
    points = cloud.points.astype(np.float64)
    x, y, h = points @ e1, points @ e2, points @ up
    x0, y0 = float(x.min()), float(y.min())
    extent = max(float(x.max()) - x0, float(y.max()) - y0, MIN_CELL)
    cell = max(MIN_CELL, cloud.voxel or 0.0, extent / (max_side - 1))
    cols = np.minimum((x - x0) / cell, max_side - 1).astype(np.int64)
    rows = np.minimum((y - y0) / cell, max_side - 1).astype(np.int64)
    width, height = int(cols.max()) + 1, int(rows.max()) + 1
    above = h - float(np.percentile(h, 2))
    seen = np.zeros((height, width), bool)
    seen[rows, cols] = True
    tallest = np.full((height, width), -1.0)
    band = (above >= OBSTACLE_BAND[0]) & (above <= OBSTACLE_BAND[1])
    np.maximum.at(tallest, (rows[band], cols[band]), above[band])
    rgba = np.zeros((height, width, 4), np.uint8)
    rgba[seen] = FLOOR_RGBA
    obstacle = tallest >= 0
    shade = (190 - 140 * np.clip(tallest[obstacle] / OBSTACLE_BAND[1], 0, 1)).astype(np.uint8)
    rgba[obstacle] = np.stack([shade, shade, shade + 10, np.full_like(shade, 255)], axis=1)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(rgba[::-1], cv2.COLOR_RGBA2BGRA))
    if not ok:
        raise ValueError("PNG encoding failed")
    return FloorPlan(bytes(encoded.tobytes()), (x0, y0), float(cell), (height, width), len(points))
