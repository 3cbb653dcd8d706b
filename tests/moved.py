"""A dataset session recorded in another frame: a generated walk's frames with its poses moved
by a rigid transform (what a robot with its own odometry origin records), for fleet merges."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


def yaw_move(yaw_rad: float, x: float, y: float) -> np.ndarray:
    """A 4x4 rotation about the world's up (z) axis and a translation in the floor plane."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_rad).as_matrix()
    T[:2, 3] = (x, y)
    return T


def moved_session(walk: Path, out: Path, T: np.ndarray, frames: slice = slice(None)) -> Path:
    """A folder dataset at `out` with `walk`'s frames `frames` (images and depth linked, not
    copied) and their poses moved by `T`; no mesh (it would sit in the old frame)."""
    out.mkdir(parents=True)
    camera = json.loads((walk / "camera.json").read_text())
    camera.pop("mesh", None)
    (out / "camera.json").write_text(json.dumps(camera))
    for folder in ("images", "depth"):
        if (walk / folder).is_dir():
            os.symlink((walk / folder).resolve(), out / folder)
    with open(walk / "poses.csv", newline="") as f:
        rows = list(csv.DictReader(f))[frames]
    with open(out / "poses.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_quat([float(row[k]) for k in ("qx", "qy", "qz", "qw")]).as_matrix()
            pose[:3, 3] = [float(row[k]) for k in ("tx", "ty", "tz")]
            moved = T @ pose
            q = Rotation.from_matrix(moved[:3, :3]).as_quat()
            writer.writerow(row | dict(zip(("tx", "ty", "tz"), (f"{v:.6f}" for v in moved[:3, 3])))
                            | dict(zip(("qx", "qy", "qz", "qw"), (f"{v:.9f}" for v in q))))
    return out
