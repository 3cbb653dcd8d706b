"""Camera calibrations with distortion: the undistorted intrinsics epg serves and the OpenCV
remap that makes raw frames fit them (ROS camera_info, TUM's published calibrations)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.errors import DatasetError
from epg.geometry.camera import Intrinsics, focal_problem


@dataclass
class CameraModel:
    """A colour camera: the intrinsics of the frames epg serves, and the OpenCV undistortion
    applied to raw images whose distortion is not zero (a bag's CameraInfo, a TUM camera)."""

    intrinsics: Intrinsics
    K: NDArray[np.float64]
    D: NDArray[np.float64]
    model: str
    undistort: bool
    _maps: tuple[NDArray[np.float32], NDArray[np.float32]] | None = field(default=None, repr=False)

    @classmethod
    def from_camera_info(cls, msg: Any, topic: str, image_topic: str, size: tuple[int, int],
                         path: Path) -> CameraModel:
        K = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), dtype=np.float64).reshape(3, 3)
        P = np.asarray(getattr(msg, "p", getattr(msg, "P", None)), dtype=np.float64).reshape(3, 4)
        D = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), dtype=np.float64).reshape(-1)
        width, height = int(msg.width) or size[0], int(msg.height) or size[1]
        if (width, height) != size:
            raise DatasetError(f"camera_info {topic} is for {width}x{height} images, but "
                               f"{image_topic} has {size[0]}x{size[1]}; pass --camera-info-topic", path)
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DatasetError(f"camera_info {topic} has no usable K (focal lengths must be "
                               f"positive): {K.reshape(-1).tolist()}", path)
        model = str(msg.distortion_model or "plumb_bob")
        rectified = any(part.startswith("image_rect") for part in image_topic.split("/"))
        if rectified and P[0, 0] > 0:
            K, D = P[:, :3].copy(), np.zeros(0)
        problem = focal_problem(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *size)
        if problem:
            raise DatasetError(f"camera_info {topic} has an unusable {'P' if rectified else 'K'}: "
                               f"{problem}", path)
        return cls.from_calibration(K, D, model, size, f"camera_info {topic}", path)

    @classmethod
    def from_calibration(cls, K: NDArray[np.float64], D: NDArray[np.float64], model: str,
                         size: tuple[int, int], what: str, path: Path) -> CameraModel:
        """The camera of matrix `K` and distortion `D` (OpenCV `model`: plumb_bob,
        rational_polynomial, equidistant) for (width, height) `size`; `what` names the
        calibration in errors."""
        if not np.isfinite(D).all():
            raise DatasetError(f"{what} has non-finite distortion coefficients D {D.tolist()}", path)
        distorted = bool(D.size and np.any(D != 0))
        if distorted and model not in ("plumb_bob", "rational_polynomial", "equidistant"):
            raise DatasetError(f"{what} has distortion model '{model}', which epg "
                               "cannot undistort (plumb_bob, rational_polynomial, equidistant)", path)
        new_K: Any = K
        if distorted:
            if model == "equidistant":
                new_K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                    K, D[:4], size, np.eye(3), balance=0.0)
            else:
                new_K, _ = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0, size)
            problem = focal_problem(new_K[0, 0], new_K[1, 1], new_K[0, 2], new_K[1, 2], *size)
            if problem:
                raise DatasetError(f"{what}: undistorting with D {D.tolist()} gives "
                                   f"an unusable camera ({problem}); the distortion coefficients "
                                   "are broken", path)
        intrinsics = Intrinsics(float(new_K[0, 0]), float(new_K[1, 1]), float(new_K[0, 2]),
                                float(new_K[1, 2]), size[0], size[1])
        return cls(intrinsics, K, D, model, distorted)

    def maps(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        if self._maps is None:
            maps: Any
            i = self.intrinsics
            size = (i.width, i.height)
            new_K = np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])
            if self.model == "equidistant":
                maps = cv2.fisheye.initUndistortRectifyMap(self.K, self.D[:4], np.eye(3), new_K,
                                                           size, cv2.CV_32FC1)
            else:
                maps = cv2.initUndistortRectifyMap(self.K, self.D, None, new_K, size, cv2.CV_32FC1)
            self._maps = (np.asarray(maps[0], np.float32), np.asarray(maps[1], np.float32))
        return self._maps

    def rectify(self, image: NDArray[Any], nearest_pixel: bool = False) -> NDArray[Any]:
        """The undistorted image (unchanged when the camera has no distortion)."""
        if not self.undistort:
            return image
        mx, my = self.maps()
        mode = cv2.INTER_NEAREST if nearest_pixel else cv2.INTER_LINEAR
        value: Any = np.nan if image.dtype == np.float32 else 0
        return cv2.remap(image, mx, my, mode, borderMode=cv2.BORDER_CONSTANT, borderValue=value)

    def describe(self) -> str:
        if not self.undistort:
            return "no distortion"
        return (f"{self.model} distortion {np.round(self.D, 5).tolist()}: frames are undistorted "
                f"with OpenCV (fx {self.intrinsics.fx:.2f}, fy {self.intrinsics.fy:.2f})")
