"""Two-view geometry of two posed images: SIFT matches, the essential matrix (OpenCV's USAC
with MAGSAC++: 2x faster than its plain RANSAC here, and more pairs found) and the relative
rotation and direction it gives. It checks and refines a session alignment when the maps have
no scene clouds (`epg.tasks.align_views`, docs/design.md section 27).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.geometry.camera import Intrinsics

SIFT_FEATURES = 1500
SIFT_CONTRAST = 0.01
"""OpenCV's default (0.04) keeps too few keypoints on small or weakly textured frames: on the
160x120 generated walks it gave 11 image pairs with 15 inliers where 0.01 gives 37."""
MAX_SIDE = 640
"""Frames are matched at most this many pixels wide (larger ones are shrunk first)."""
RATIO = 0.8
"""Lowe's ratio test on the two nearest descriptors."""
PIXEL_THRESHOLD = 1.0
"""RANSAC's epipolar distance, pixels at the matched size."""
PLANE_THRESHOLD = 2.0
MIN_INLIERS = 15
"""Fewer inlier matches than this and the pair is not used."""


@dataclass(frozen=True)
class ViewFeatures:
    """Keypoints of one image in normalised camera coordinates, with their SIFT descriptors."""

    points: NDArray[np.float64]
    """[n, 2] `(x - cx) / fx, (y - cy) / fy`."""
    descriptors: NDArray[np.float32]
    focal: float
    """Pixels per normalised unit at the matched size (for the RANSAC threshold)."""


@dataclass(frozen=True)
class RelativeView:
    """Where the second camera is, seen from the first: its rotation into the first camera's
    frame and the unit direction to its centre (the distance is not observable)."""

    rotation: NDArray[np.float64]
    direction: NDArray[np.float64]
    """Zero when the two centres coincide (no baseline)."""
    inliers: int
    matches: int
    plane: float = 1.0
    """`plane_share` of the inliers: 1 when they all lie on one plane (or one centre)."""


def view_features(image: NDArray[np.uint8], intrinsics: Intrinsics) -> ViewFeatures:
    """SIFT keypoints of an RGB (or grey) image taken by `intrinsics` (scaled to the image's own
    size, so a stored thumbnail works too)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    height, width = grey.shape[:2]
    shrink = min(1.0, MAX_SIDE / max(width, height))
    if shrink < 1.0:
        width, height = round(width * shrink), round(height * shrink)
        grey = cv2.resize(grey, (width, height), interpolation=cv2.INTER_AREA)
    camera = intrinsics.scaled(width, height)
    sift = cv2.SIFT.create(nfeatures=SIFT_FEATURES, contrastThreshold=SIFT_CONTRAST)
    keypoints, descriptors = sift.detectAndCompute(grey, None)
    pixels = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(-1, 2)
    points = (pixels - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    found = np.zeros((0, 128), np.float32) if descriptors is None else np.asarray(descriptors, np.float32)
    return ViewFeatures(points, found, float(np.sqrt(camera.fx * camera.fy)))


def nearest_descriptors(query: NDArray[np.float32], base: NDArray[np.float32]
                        ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Rows of `query` whose nearest `base` descriptor passes the ratio test, and that
    descriptor (faiss's exact L2 search: deterministic, where OpenCV's FLANN is not, and
    faster than its brute force)."""
    import faiss

    index = faiss.IndexFlatL2(base.shape[1])
    index.add(np.ascontiguousarray(base, dtype=np.float32))
    squared, ids = index.search(np.ascontiguousarray(query, dtype=np.float32), 2)
    passing = (ids[:, 1] >= 0) & (squared[:, 0] < RATIO ** 2 * squared[:, 1])
    return np.flatnonzero(passing).astype(np.int64), ids[passing, 0].astype(np.int64)


def relative_view(first: ViewFeatures, second: ViewFeatures) -> RelativeView | None:
    """The second view's rotation and direction in the first's camera frame (OpenCV camera
    axes), or None when fewer than MIN_INLIERS matches fit one essential matrix."""
    if len(first.descriptors) < MIN_INLIERS or len(second.descriptors) < MIN_INLIERS:
        return None
    mine, nearest = nearest_descriptors(second.descriptors, first.descriptors)
    if len(mine) < MIN_INLIERS:
        return None
    focal = min(first.focal, second.focal)
    camera = np.array([[focal, 0, 0], [0, focal, 0], [0, 0, 1.0]])
    ours, theirs = focal * second.points[mine], focal * first.points[nearest]
    try:
        E, mask = cv2.findEssentialMat(ours, theirs, camera, method=cv2.USAC_MAGSAC, prob=0.999,
                                       threshold=PIXEL_THRESHOLD)
        if E is None or E.shape[0] < 3:
            return _rotation_only(ours, theirs, focal)
        inliers, R, t, posed = cv2.recoverPose(E[:3], ours, theirs, camera, mask=mask.copy())
    except cv2.error:
        return _rotation_only(ours, theirs, focal)
    if inliers < max(MIN_INLIERS, (mask.ravel() > 0).sum() / 2):
        return _rotation_only(ours, theirs, focal)
    direction = np.asarray(t, dtype=np.float64).reshape(3) / max(float(np.linalg.norm(t)), 1e-12)
    kept = posed.ravel() > 0
    return RelativeView(np.asarray(R, dtype=np.float64), direction, int(inliers), len(mine),
                        plane_share(ours[kept], theirs[kept]))


def plane_share(ours: NDArray[np.float64], theirs: NDArray[np.float64]) -> float:
    """The share of matched points one homography maps onto each other (OpenCV's RANSAC at
    PLANE_THRESHOLD px): near 1 when the matches lie on one plane (a photograph, a wall)."""
    if len(ours) < 4:
        return 1.0
    try:
        _, mask = cv2.findHomography(ours, theirs, cv2.RANSAC, PLANE_THRESHOLD)
    except cv2.error:
        return 1.0
    return 1.0 if mask is None else float(mask.mean())


def _rotation_only(ours: NDArray[np.float64], theirs: NDArray[np.float64], focal: float
                   ) -> RelativeView | None:
    """Views from (nearly) one centre, where the essential matrix degenerates: the homography
    of a pure rotation (OpenCV's RANSAC), kept when its nearest rotation maps 80 % of its
    inliers' rays onto each other. Points are in pixels of a camera of `focal`, principal point
    0. The direction is zero: the second centre is the first's."""
    try:
        H, mask = cv2.findHomography(ours, theirs, cv2.RANSAC, 2 * PIXEL_THRESHOLD)
    except cv2.error:
        return None
    if H is None or mask is None or int(mask.sum()) < MIN_INLIERS:
        return None
    scale = np.diag([1.0, 1.0, focal])
    turn = scale @ H @ np.linalg.inv(scale)
    U, _, Vt = np.linalg.svd(turn if np.linalg.det(turn) > 0 else -turn)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    kept = mask.ravel() > 0
    rays = [np.column_stack([p[kept] / focal, np.ones(int(kept.sum()))]) for p in (ours, theirs)]
    turned = rays[0] @ R.T
    off = np.linalg.norm(turned[:, :2] / turned[:, 2:] - rays[1][:, :2], axis=1) * focal
    fitting = int((off <= 2 * PIXEL_THRESHOLD).sum())
    if fitting < max(MIN_INLIERS, 0.8 * kept.sum()):
        return None
    return RelativeView(R, np.zeros(3), fitting, len(ours))
