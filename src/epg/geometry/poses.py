"""Camera poses as `T_world_cam` (4x4, camera-to-world, metres, OpenCV camera axes).

OpenCV camera axes: x right, y down, z forward; the viewing direction is `R[:, 2]`.
Every reader converts its dataset's convention into this one with the functions here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.errors import ConfigError

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiply an OpenGL/NeRF camera-to-world pose (y up, looking along -z) by this."""

DEFAULT_ROTATION_TOL = 1e-3


QUATERNION_TOLERANCE = 0.05
"""A quaternion whose norm is within this of 1 is normalised (the rounding of printed or
single-precision values); farther off it is refused: it is not a rotation (a wrong column
order, a missing column, a scaled value). The one rule of every pose reader (folder csv, tf)."""


def quaternions_off_unit(quaternions: ArrayLike) -> NDArray[np.bool_]:
    """Rows [N] of `quaternions` [N, 4] that are finite and non-zero but farther than
    QUATERNION_TOLERANCE from unit norm (all-zero or non-finite rows are unusable poses, which
    readers skip, not refuse)."""
    norms = np.linalg.norm(np.asarray(quaternions, dtype=np.float64).reshape(-1, 4), axis=1)
    return np.isfinite(norms) & (norms > 1e-9) & (np.abs(norms - 1.0) > QUATERNION_TOLERANCE)


def opengl_to_opencv(T_world_cam_gl: ArrayLike) -> NDArray[np.float64]:
    """NeRF / OpenGL camera-to-world pose(s) -> OpenCV camera axes (flip camera y and z)."""
    T = np.asarray(T_world_cam_gl, dtype=np.float64)
    return T @ OPENGL_TO_OPENCV


def kitti_row_to_matrix(values: ArrayLike) -> NDArray[np.float64]:
    """KITTI poses file row (12 values, 3x4 row-major, camera-to-world) -> 4x4. Works on [N, 12]."""
    v = np.asarray(values, dtype=np.float64)
    rows = v.reshape(-1, 3, 4)
    T = np.zeros((rows.shape[0], 4, 4))
    T[:, :3, :] = rows
    T[:, 3, 3] = 1.0
    return T[0] if v.ndim == 1 else T


def tum_to_matrix(values: ArrayLike) -> NDArray[np.float64]:
    """TUM `tx ty tz qx qy qz qw` (camera-to-world) -> 4x4. Works on [N, 7]."""
    v = np.asarray(values, dtype=np.float64)
    v2 = v.reshape(-1, 7)
    T = np.tile(np.eye(4), (v2.shape[0], 1, 1))
    quat = v2[:, 3:7]
    norms = np.linalg.norm(quat, axis=1, keepdims=True)
    good = np.isfinite(norms[:, 0]) & (norms[:, 0] > 1e-12)
    T[~good] = np.nan
    if good.any():
        from scipy.spatial.transform import Rotation

        T[good, :3, :3] = Rotation.from_quat(quat[good] / norms[good]).as_matrix()
        T[good, :3, 3] = v2[good, :3]
    return T[0] if v.ndim == 1 else T


def colmap_to_matrix(qvec_wxyz: ArrayLike, tvec: ArrayLike) -> NDArray[np.float64]:
    """COLMAP `cam_from_world` (quaternion w x y z, translation) -> `T_world_cam` 4x4."""
    q = np.asarray(qvec_wxyz, dtype=np.float64)
    from scipy.spatial.transform import Rotation

    R_cam_world = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R_cam_world.T
    T[:3, 3] = -R_cam_world.T @ np.asarray(tvec, dtype=np.float64)
    return T


def pose_problems(T: ArrayLike, tol: float = DEFAULT_ROTATION_TOL) -> list[str | None]:
    """Why each pose of `T` ([N, 4, 4] or [4, 4]) is unusable, or None when it is fine.

    A pose is fine when it is finite, its rotation is orthonormal within `tol`
    (max abs of `R^T R - I`), its determinant is +1 and its last row is 0 0 0 1.
    """
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    problems: list[str | None] = [None] * T.shape[0]
    finite = np.asarray(np.isfinite(T).all(axis=(1, 2)))
    R = np.where(finite[:, None, None], T[:, :3, :3], np.eye(3))
    ortho_err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    last_row_err = np.abs(np.where(finite[:, None], T[:, 3, :], 0) - [0, 0, 0, 1]).max(axis=1)
    for n in np.flatnonzero(~finite | (ortho_err > tol) | (det < 0) | (last_row_err > 1e-6)):
        if not finite[n]:
            problems[n] = "pose is not finite (lost tracking?)"
        elif det[n] < 0:
            problems[n] = "rotation has determinant -1 (a reflection, not a rotation)"
        elif ortho_err[n] > tol:
            problems[n] = f"rotation is not orthonormal (error {ortho_err[n]:.2g} > {tol:g})"
        else:
            problems[n] = "last row is not 0 0 0 1"
    return problems


def orthonormalize(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Snap the rotation of valid poses to the nearest rotation (removes text round-off)."""
    T = np.array(T, dtype=np.float64, copy=True)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    T[..., :3, :3] = U @ Vt
    return T


def normalize_vector(v: ArrayLike, name: str = "vector") -> NDArray[np.float64]:
    """A unit copy of `v`; raises ValueError for a zero or non-finite vector."""
    a = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n < 1e-12:
        raise ConfigError(f"{name} must be a finite non-zero 3-vector, got {a.tolist()}")
    return a / n


def horizontal_basis(up: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two horizontal unit axes (e1, e2) with e1 x e2 = up; yaw is measured from e1 towards e2.

    e1 is the world axis least aligned with `up`, projected on the horizontal plane, so the
    reference is fixed for a dataset (for up = +z: e1 = +x, e2 = +y).
    """
    u = normalize_vector(up, "up")
    axis = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = axis - (axis @ u) * u
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return e1, e2


def viewing_directions(T: ArrayLike) -> NDArray[np.float64]:
    """Viewing direction `R[:, 2]` of each pose ([N, 4, 4] -> [N, 3])."""
    return np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 2]


def yaw_pitch(directions: ArrayLike, up: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Yaw in [0, 2 pi) and pitch in [-pi/2, pi/2] of unit viewing directions [N, 3]."""
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    u = normalize_vector(up, "up")
    e1, e2 = horizontal_basis(u)
    pitch = np.arcsin(np.clip(d @ u, -1.0, 1.0))
    yaw = np.mod(np.arctan2(d @ e2, d @ e1), 2 * np.pi)
    return yaw, pitch


def direction_from_yaw_pitch(yaw: ArrayLike, pitch: ArrayLike, up: ArrayLike) -> NDArray[np.float64]:
    """Unit directions [N, 3] from yaw and pitch (inverse of `yaw_pitch`)."""
    u = normalize_vector(up, "up")
    e1, e2 = horizontal_basis(u)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1, 1)
    pitch = np.asarray(pitch, dtype=np.float64).reshape(-1, 1)
    return np.cos(pitch) * (np.cos(yaw) * e1 + np.sin(yaw) * e2) + np.sin(pitch) * u


def pose_yaw_pitch(T: ArrayLike, up: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Yaw and pitch (radians) of the viewing direction of pose(s) `T`."""
    return yaw_pitch(viewing_directions(T), up)


def look_at(position: ArrayLike, target: ArrayLike, up: ArrayLike) -> NDArray[np.float64]:
    """`T_world_cam` of a camera at `position` looking at `target`, image top towards `up`."""
    p = np.asarray(position, dtype=np.float64)
    z = normalize_vector(np.asarray(target, dtype=np.float64) - p, "view direction")
    u = normalize_vector(up, "up")
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9:
        x = horizontal_basis(u)[1]
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, p
    return T


def relative_pose(T_a: ArrayLike, T_b: ArrayLike) -> NDArray[np.float64]:
    """`inv(T_a) @ T_b`: pose of b in a's camera frame (works on stacks)."""
    return np.linalg.inv(np.asarray(T_a, dtype=np.float64)) @ np.asarray(T_b, dtype=np.float64)


def rotation_angle(R: ArrayLike) -> NDArray[np.float64]:
    """Rotation angle (radians) of rotation matrices [..., 3, 3]."""
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def pose_errors(T_est: ArrayLike, T_gt: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Translation error (metres) and rotation error (degrees) between pose stacks."""
    a = np.asarray(T_est, dtype=np.float64).reshape(-1, 4, 4)
    b = np.asarray(T_gt, dtype=np.float64).reshape(-1, 4, 4)
    dxyz = np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)
    dR = np.einsum("nji,njk->nik", a[:, :3, :3], b[:, :3, :3])
    return dxyz, np.degrees(rotation_angle(dR))


def translation(offset: ArrayLike) -> NDArray[np.float64]:
    """4x4 transform that translates by `offset` (3 values)."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(offset, dtype=np.float64).reshape(3)
    return T


def similarity_scale(T: ArrayLike) -> float:
    """The scale of a similarity transform `[s R, t]` (1 for a rigid one)."""
    return float(np.cbrt(np.linalg.det(np.asarray(T, dtype=np.float64)[:3, :3])))


def transform_poses(T: ArrayLike, poses: ArrayLike) -> NDArray[np.float64]:
    """Camera poses [..., 4, 4] moved by a similarity `T` = `[s R, t]` (positions scaled by s,
    orientations turned by R only, so the results stay rigid)."""
    M = np.asarray(T, dtype=np.float64)
    P = np.asarray(poses, dtype=np.float64)
    R = M[:3, :3] / similarity_scale(M)
    out = P.copy()
    out[..., :3, :3] = R @ P[..., :3, :3]
    out[..., :3, 3] = P[..., :3, 3] @ M[:3, :3].T + M[:3, 3]
    return out


def fit_similarity(source: ArrayLike, target: ArrayLike, weights: ArrayLike | None = None,
                   directions: tuple[ArrayLike, ArrayLike] | None = None, with_scale: bool = False,
                   ) -> NDArray[np.float64]:
    """The transform `[s R, t]` (4x4) that best maps points `source` [N, 3] onto `target`
    (Umeyama: least squares, `s` = 1 unless `with_scale`). `directions`: unit vectors
    [N, 3] seen at the source and target points (viewing directions), fitted with the same
    rotation, so two matched camera poses fix it. Rotation: scipy's Kabsch
    (`Rotation.align_vectors`)."""
    from scipy.spatial.transform import Rotation

    p = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    pc, qc = p - w @ p, q - w @ q
    a, b, wv = qc, pc, w
    if directions is not None:
        seen, seen_target = (np.asarray(d, dtype=np.float64).reshape(-1, 3) for d in directions)
        a, b, wv = np.vstack([qc, seen_target]), np.vstack([pc, seen]), np.concatenate([w, w])
    rotation, _ = Rotation.align_vectors(a, b, weights=wv) if len(a) > 1 else (Rotation.identity(), 0)
    R = rotation.as_matrix()
    spread = float(w @ np.sum(pc ** 2, axis=1))
    s = float(w @ np.sum(qc * (pc @ R.T), axis=1)) / spread if with_scale and spread > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = w @ q - s * R @ (w @ p)
    return T
