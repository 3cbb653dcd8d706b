"""The pinhole camera model: intrinsics, projection of points and back-projection of depth.

Camera axes are OpenCV's (x right, y down, z forward); poses are T_world_cam. Readers, clouds,
visibility and the viewer all take the camera from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg import checks
from epg.errors import ConfigError

MAX_IMAGE_SIDE = 65_535
"""Largest image width or height a camera may have (pixels)."""
INTRINSICS_FIELDS = ("fx", "fy", "cx", "cy", "width", "height")


FOCAL_RANGE = (0.05, 100.0)
"""Plausible focal lengths in multiples of the image's larger side: a pinhole field of view of
about 0.6 to 170 degrees. Outside, the calibration is broken (a NaN or huge distortion
coefficient gives fx 4.7e-37 or 1.1e12 after OpenCV's undistortion)."""


def focal_problem(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> str | None:
    """Why these pinhole values cannot be a real camera's for a `width` x `height` image (focal
    lengths not positive, finite and within FOCAL_RANGE, a non-finite principal point); None
    when plausible."""
    side = max(width, height)
    low, high = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    for name, f in (("fx", fx), ("fy", fy)):
        if not np.isfinite(f) or f <= 0:
            return f"{name} {f:.4g} is not a positive number"
        if not low <= f <= high:
            return (f"{name} {f:.4g} px is implausible for a {width}x{height} image (expected "
                    f"{low:.4g} to {high:.4g} px, a field of view of about 0.6 to 170 degrees)")
    for name, c in (("cx", cx), ("cy", cy)):
        if not np.isfinite(c):
            return f"{name} {c} is not finite"
    return None


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of `width` x `height` (no distortion)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            checks.positive(name, getattr(self, name))
        for name in ("cx", "cy"):
            checks.finite(name, getattr(self, name))
        for name in ("width", "height"):
            object.__setattr__(self, name, checks.count(name, getattr(self, name), 1, MAX_IMAGE_SIDE))

    @property
    def K(self) -> NDArray[np.float64]:  # noqa: N802
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera for an image resized to `width` x `height`."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    def to_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Intrinsics:
        """From `to_dict`'s fields; a ConfigError naming what is missing or not a number (a
        width of NaN or infinity is not an integer)."""
        if not isinstance(d, dict):
            raise ConfigError(f"intrinsics must be an object with {', '.join(INTRINSICS_FIELDS)}")
        missing = [k for k in INTRINSICS_FIELDS if k not in d]
        if missing:
            raise ConfigError(f"intrinsics need {', '.join(INTRINSICS_FIELDS)}: {', '.join(missing)} missing")
        try:
            fx, fy, cx, cy, width, height = (float(d[k]) for k in INTRINSICS_FIELDS)
        except (TypeError, ValueError):
            raise ConfigError(f"intrinsics {', '.join(INTRINSICS_FIELDS)} must be numbers") from None
        return cls(fx, fy, cx, cy, checks.count("width", width, 1, MAX_IMAGE_SIDE),
                   checks.count("height", height, 1, MAX_IMAGE_SIDE))


def backproject(depth: ArrayLike, intrinsics: Intrinsics, pose: ArrayLike | None = None,
                stride: int = 1, max_depth: float | None = None) -> NDArray[np.float64]:
    """3-D points [M, 3] of the valid pixels of a metric depth image (NaN and <= 0 dropped).

    Camera frame (OpenCV axes) without `pose`, world frame with `pose` (T_world_cam). `stride`
    keeps every stride-th pixel in both directions; `max_depth` drops farther pixels.
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {d.shape}")
    v, u = np.mgrid[0:d.shape[0]:stride, 0:d.shape[1]:stride]
    z = d[::stride, ::stride]
    keep = np.isfinite(z) & (z > 0)
    if max_depth is not None:
        keep &= z <= max_depth
    z = z[keep].astype(np.float64)
    pts = np.empty((z.size, 3))
    pts[:, 0] = (u[keep] - intrinsics.cx) * z / intrinsics.fx
    pts[:, 1] = (v[keep] - intrinsics.cy) * z / intrinsics.fy
    pts[:, 2] = z
    return pts if pose is None else transform_points(pts, pose)

def transform_points(points: ArrayLike, T: ArrayLike) -> NDArray[np.float64]:
    """`T` (4x4) applied to points [M, 3].

    Written as three column sums, not `points @ R.T`: a BLAS product with an inner dimension
    of 3 gains nothing from BLAS, and its threads made it 5-10x slower on a loaded 2-core box.
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty_like(p)
    for i in range(3):
        out[:, i] = p[:, 0] * T[i, 0] + p[:, 1] * T[i, 1] + p[:, 2] * T[i, 2] + T[i, 3]
    return out

def project(points: ArrayLike, intrinsics: Intrinsics, pose: ArrayLike | None = None,
            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixel coordinates [M, 2] (u, v) and camera depths [M] of points (world if `pose`)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if pose is not None:
        p = transform_points(p, np.linalg.inv(np.asarray(pose, dtype=np.float64)))
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intrinsics.fx * p[:, 0] / z + intrinsics.cx,
                       intrinsics.fy * p[:, 1] / z + intrinsics.cy], axis=1)
    return uv, z
