"""Dataset layouts written from a generated world, so protocols for datasets we cannot ship
(ScanNet, KITTI) run end to end through their real readers."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from epg.data.folder import FolderSequence


def _link(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(source.resolve(), target)


def _transformed_mesh(mesh: Path, out: Path, transform: NDArray[np.float64]) -> None:
    import plyfile

    data = plyfile.PlyData.read(str(mesh))
    vertex = data["vertex"].data
    xyz = np.stack([vertex[a] for a in "xyz"], axis=1).astype(np.float64)
    moved = xyz @ transform[:3, :3].T + transform[:3, 3]
    for i, a in enumerate("xyz"):
        vertex[a] = moved[:, i].astype(vertex[a].dtype)
    data.write(str(out))


def write_scannet_scene(walk: Path, out: Path, transform: NDArray[np.float64] | None = None) -> Path:
    """A SensReader-style ScanNet scene folder `out` (color/ depth/ pose/ intrinsic/ and
    `<name>_vh_clean_2.ply`) from a world walk, its whole world moved by `transform` (a rescan
    has its own frame)."""
    T = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
    seq = FolderSequence(walk)
    K = np.eye(4)
    K[:3, :3] = seq.intrinsics.K
    (out / "intrinsic").mkdir(parents=True)
    (out / "pose").mkdir()
    for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        np.savetxt(out / "intrinsic" / name, K)
    for i in range(seq.num_frames):
        frame = seq.frame(i)
        _link(frame.image_path, out / "color" / f"{i}.jpg")
        assert frame.depth_path is not None
        _link(frame.depth_path, out / "depth" / f"{i}.png")
        np.savetxt(out / "pose" / f"{i}.txt", T @ frame.pose)
    assert seq.scene_mesh_path is not None
    _transformed_mesh(seq.scene_mesh_path, out / f"{out.name}_vh_clean_2.ply", T)
    return out


def write_kitti_sequence(walks: list[Path], root: Path, number: str) -> NDArray[np.float64]:
    """KITTI odometry sequence `root/sequences/<number>` (image_2 PNGs, calib.txt, times.txt)
    and `root/poses/<number>.txt` from world walks played one after the other, in the world of
    the first camera as KITTI stores it. Returns that first camera's world pose."""
    import cv2

    seqs = [FolderSequence(w) for w in walks]
    frames = [s.frame(i) for s in seqs for i in range(s.num_frames)]
    first = frames[0].pose
    out = root / "sequences" / number
    (out / "image_2").mkdir(parents=True)
    (root / "poses").mkdir(exist_ok=True)
    K = seqs[0].intrinsics.K
    P = np.hstack([K, np.zeros((3, 1))]).ravel()
    (out / "calib.txt").write_text("".join(f"P{k}: " + " ".join(f"{v:.6e}" for v in P) + "\n"
                                           for k in range(4)))
    rows = []
    for i, frame in enumerate(frames):
        cv2.imwrite(str(out / "image_2" / f"{i:06d}.png"), cv2.imread(str(frame.image_path)))
        rows.append(" ".join(f"{v:.9e}" for v in (np.linalg.inv(first) @ frame.pose)[:3].ravel()))
    (root / "poses" / f"{number}.txt").write_text("\n".join(rows) + "\n")
    (out / "times.txt").write_text("".join(f"{i / 10:.6e}\n" for i in range(len(frames))))
    return first


def write_tum_sequence(walk: Path, out: Path, every: int = 1) -> Path:
    """A TUM RGB-D folder `out` (rgb.txt, depth.txt, groundtruth.txt, camera.json; images linked)
    from a world walk, keeping every `every`-th frame at the walk's times and poses (the world's
    frame: walks of one world share it, as TUM's fr1 sequences share the motion-capture frame)."""
    import json

    from scipy.spatial.transform import Rotation

    seq = FolderSequence(walk)
    rgb, depth, truth = [], [], []
    for i in range(0, seq.num_frames, every):
        frame = seq.frame(i)
        stamp = f"{100.0 + i / 30:.6f}"
        _link(frame.image_path, out / "rgb" / f"{i:06d}{frame.image_path.suffix}")
        rgb.append(f"{stamp} rgb/{i:06d}{frame.image_path.suffix}")
        if frame.depth_path is not None:
            _link(frame.depth_path, out / "depth" / f"{i:06d}.png")
            depth.append(f"{stamp} depth/{i:06d}.png")
        q = Rotation.from_matrix(frame.pose[:3, :3]).as_quat()
        truth.append(" ".join([stamp, *(f"{v:.9f}" for v in (*frame.pose[:3, 3], *q))]))
    (out / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb) + "\n")
    if depth:
        (out / "depth.txt").write_text("# timestamp filename\n" + "\n".join(depth) + "\n")
    (out / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(truth) + "\n")
    K, scale = seq.intrinsics, seq.frame(0).depth_scale
    (out / "camera.json").write_text(json.dumps({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                                                 "width": K.width, "height": K.height,
                                                 "depth_scale": scale}))
    return out
