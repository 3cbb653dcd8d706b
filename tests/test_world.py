"""Synthetic worlds: dataset layout, geometric consistency of depth, labels, walks, determinism."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("moderngl")
pytest.importorskip("skimage")

from epg.cli.main import main as cli_main
from epg.data.folder import FolderSequence
from epg.errors import EpgError
from epg.geometry.poses import pose_problems, pose_yaw_pitch
from epg.world import render
from epg.world.generate import generate_world
from epg.world.scene import BODY_RADIUS, LABELS, build_scene, free_space, read_mesh_ply
from epg.world.trajectory import plan_walk

TINY = {"seed": 3, "rooms": 2, "frames": 90, "width": 160, "height": 120}


def _generate(out: Path, **overrides: object) -> Path:
    try:
        generate_world(out, **{**TINY, **overrides})
    except EpgError as exc:
        if "EGL" in str(exc):
            pytest.skip(f"no EGL here: {exc}")
        raise
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generate(tmp_path_factory.mktemp("world") / "tiny")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _ray_cast(origin: np.ndarray, dirs: np.ndarray, tris: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit distance (in units of |dir|) and triangle of each ray (Moller-Trumbore)."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(dirs[:, None], e2[None])
    det = np.einsum("tk,rtk->rt", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - v0
    u = np.einsum("tk,rtk->rt", s, p) * inv
    q = np.cross(s, e1)
    v = (dirs @ q.T) * inv
    t = np.einsum("tk,tk->t", e2, q)[None] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    t = np.where(hit, t, np.inf)
    face = np.argmin(t, axis=1)
    return t[np.arange(len(dirs)), face], face


def test_layout(world: Path) -> None:
    for name in ("mesh.ply", "labels.json", "world.json"):
        assert (world / name).is_file()
    assert not list(world.parent.glob("*.partial-*"))
    info = json.loads((world / "world.json").read_text())
    assert info["seed"] == 3 and info["rooms"] == 2 and info["frames"] == 90
    assert {"generator_version", "timings", "walks", "room_layout", "doors"} <= info.keys()
    for walk in ("walk1", "walk2"):
        folder = world / walk
        camera = json.loads((folder / "camera.json").read_text())
        assert {k: camera[k] for k in ("width", "height", "depth_scale", "up", "rate_hz",
                                       "mesh")} == {"width": 160, "height": 120,
                                                    "depth_scale": 0.001, "up": [0, 0, 1],
                                                    "rate_hz": 30.0, "mesh": "../mesh.ply"}
        with open(folder / "poses.csv", newline="") as f:
            rows = list(csv.reader(f))
        assert rows[0] == ["image", "timestamp", "depth", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
        assert len(rows) == 91
        assert rows[1][0] == "images/000000.jpg" and rows[1][2] == "depth/000000.png"
        for sub, ext, count in (("images", "jpg", 90), ("depth", "png", 90),
                                ("labels", "png", 90)):
            assert len(list((folder / sub).glob(f"*.{ext}"))) == count
        depth = cv2.imread(str(folder / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
        labels = cv2.imread(str(folder / "labels" / "000000.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (120, 160)
        assert labels.dtype == np.uint8 and labels.max() < len(LABELS)


def test_folder_reader_reads_the_walks(world: Path) -> None:
    seq = FolderSequence(world / "walk1")
    assert seq.num_frames == 90 and seq.has_depth
    assert seq.intrinsics.width == 160
    assert seq.up.tolist() == [0, 0, 1]
    assert seq.scene_mesh_path.resolve() == (world / "mesh.ply").resolve()
    depth = seq.frame(10).depth()
    assert depth is not None and depth.shape == (120, 160)
    assert np.isfinite(depth).mean() > 0.99


def test_poses_are_valid_rotations(world: Path) -> None:
    for walk in ("walk1", "walk2"):
        table = FolderSequence(world / walk).pose_table()
        assert len(table.poses) == 90
        assert all(p is None for p in pose_problems(table.poses, tol=1e-6))
        np.testing.assert_allclose(np.diff(table.timestamps), 1 / 30, atol=1e-5)


@pytest.mark.parametrize("walk", ["walk1", "walk2"])
def test_depth_back_projects_onto_the_mesh(world: Path, walk: str) -> None:
    """Pixel (u, v) at depth z, back-projected with K and T_world_cam, lies on the mesh."""
    vertices, faces, face_labels, _ = read_mesh_ply(world / "mesh.ply")
    tris = vertices.astype(np.float64)[faces]
    seq = FolderSequence(world / walk)
    K_inv = np.linalg.inv(seq.intrinsics.K)
    rng = np.random.default_rng(0)
    errors, label_match = [], []
    for index in (0, 30, 60, 89):
        frame = seq.frame(index)
        depth = frame.depth()
        labels = cv2.imread(str(world / walk / "labels" / f"{index:06d}.png"),
                            cv2.IMREAD_UNCHANGED)
        v, u = np.nonzero(np.isfinite(depth))
        pick = rng.choice(len(u), 300, replace=False)
        u, v = u[pick], v[pick]
        rays_cam = (K_inv @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)).T
        R, origin = frame.pose[:3, :3], frame.pose[:3, 3]
        t, face = _ray_cast(origin, rays_cam @ R.T, tris)
        errors.append(np.abs(t - depth[v, u]))
        label_match.append(face_labels[face] == labels[v, u])
    errors_m = np.concatenate(errors)
    assert np.median(errors_m) < 0.0006
    assert np.mean(errors_m < 0.003) > 0.99
    assert np.mean(np.concatenate(label_match)) > 0.97


def test_duplicated_picture_hangs_in_two_rooms(world: Path) -> None:
    labels = json.loads((world / "labels.json").read_text())
    assert labels["labels"] == {str(i): name for i, name in enumerate(LABELS)}
    objects = labels["objects"]
    cats = [o for o in objects if o["label"] == "picture:cat"]
    assert sorted(o["room"] for o in cats) == [0, 1]
    assert all(o["label_id"] == LABELS.index("picture:cat") for o in cats)
    assert np.linalg.norm(np.subtract(cats[0]["centre"], cats[1]["centre"])) > 2.0
    pictures = {r: {o["label"] for o in objects if o["room"] == r
                    and o["label"].startswith("picture:")} for r in (0, 1)}
    assert pictures[0] - pictures[1] and pictures[1] - pictures[0]
    layout = json.loads((world / "world.json").read_text())["room_layout"]
    assert layout[0]["floor"] != layout[1]["floor"] and layout[0]["walls"] != layout[1]["walls"]


def _inside(xy: np.ndarray, lo: list[float], hi: list[float], margin: float) -> np.ndarray:
    return ((xy >= np.array(lo[:2]) + margin) & (xy <= np.array(hi[:2]) - margin)).all(axis=1)


def test_walks_stay_inside_and_are_smooth(world: Path) -> None:
    info = json.loads((world / "world.json").read_text())
    objects = json.loads((world / "labels.json").read_text())["objects"]
    furniture = [o for o in objects if o["label"] in ("table", "chair", "sofa", "shelf",
                                                      "cabinet", "bed", "plant")]
    for walk in ("walk1", "walk2"):
        poses = FolderSequence(world / walk).pose_table().poses
        p = poses[:, :3, 3]
        inside = np.zeros(len(p), dtype=bool)
        for room in info["room_layout"]:
            inside |= _inside(p[:, :2], room["min"], room["max"], 0.25)
        assert inside.all()
        for o in furniture:
            assert not _inside(p[:, :2], o["bbox_min"], o["bbox_max"], -0.25).any(), o["name"]
        assert (np.abs(p[:, 2] - 1.5) < 0.1).all()
        speed = np.linalg.norm(np.diff(p, axis=0), axis=1) * 30
        assert speed.max() < 1.6
        yaw, pitch = pose_yaw_pitch(poses, [0, 0, 1])
        assert np.degrees(np.abs(np.diff(np.unwrap(yaw)))).max() * 30 < 200
        assert np.degrees(np.abs(pitch)).max() < 25


def test_long_walk_tours_rooms_and_revisits_places() -> None:
    scene = build_scene(3, 2)
    space = free_space(scene)
    walk = plan_walk(scene, 1800, [3, 1], space=space)
    p = walk.poses[:, :3, 3]
    assert len(walk.timestamps) == 1800
    assert set(walk.stop_rooms) == {0, 1}
    assert space.clearance_at(p[:, :2]).min() > BODY_RADIUS - 0.1
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) * 30
    assert 0.85 < speed.max() < 1.6 and speed.mean() > 0.3
    assert np.abs(np.diff(speed)).max() * 30 < 4.0
    sub = p[::15, :2]
    near = np.linalg.norm(sub[:, None] - sub[None], axis=2) < 0.5
    later = (np.arange(len(sub))[None] - np.arange(len(sub))[:, None]) * 15 / 30 > 10
    assert (near & later).any()


def test_walk2_differs_from_walk1(world: Path) -> None:
    a = FolderSequence(world / "walk1").pose_table().poses[:, :3, 3]
    b = FolderSequence(world / "walk2").pose_table().poses[:, :3, 3]
    assert np.linalg.norm(a - b, axis=1).mean() > 1.0
    stops = json.loads((world / "world.json").read_text())["walks"]
    assert stops["walk1"]["stop_rooms"][0] != stops["walk2"]["stop_rooms"][0]


def test_same_seed_same_bytes(world: Path, tmp_path: Path) -> None:
    again = _generate(tmp_path / "again")
    files = ["mesh.ply", "labels.json"]
    for walk in ("walk1", "walk2"):
        files += [f"{walk}/poses.csv", f"{walk}/camera.json"]
        files += [f"{walk}/{sub}/{i:06d}.{ext}" for i in (0, 45, 89)
                  for sub, ext in (("images", "jpg"), ("depth", "png"), ("labels", "png"))]
    for name in files:
        assert _sha(world / name) == _sha(again / name), name
    other = _generate(tmp_path / "other", seed=4, frames=5)
    assert _sha(other / "mesh.ply") != _sha(world / "mesh.ply")


def test_missing_egl_is_a_one_line_user_error(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import moderngl

    def no_egl(**kwargs: object) -> None:
        raise RuntimeError("libEGL.so.1: cannot open shared object file\n(more)")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    out = tmp_path / "world"
    with pytest.raises(EpgError) as err:
        generate_world(out, **{**TINY, "frames": 3}, isolate=False)
    assert render.EGL_PACKAGES in str(err.value) and "\n" not in str(err.value)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_failure_leaves_no_half_written_output(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    from epg.world import generate

    class FlakyRenderer:
        """Stands in for the EGL renderer (none in this process): 5 frames, then Ctrl-C."""

        def __init__(self, scene: object, intrinsics: object) -> None:
            self.calls = 0
            self.shape = (TINY["height"], TINY["width"])

        def __enter__(self) -> FlakyRenderer:
            return self

        def __exit__(self, *exc: object) -> None:
            return None

        def render(self, T: np.ndarray) -> render.RenderedFrame:
            self.calls += 1
            if self.calls > 5:
                raise KeyboardInterrupt
            h, w = self.shape
            return render.RenderedFrame(np.zeros((h, w, 3), np.uint8), np.ones((h, w), np.float32),
                                        np.zeros((h, w), np.uint16))

    monkeypatch.setattr(generate, "Renderer", FlakyRenderer)
    out = tmp_path / "world"
    with pytest.raises(KeyboardInterrupt):
        generate_world(out, **{**TINY, "frames": 10}, isolate=False)
    assert not list(tmp_path.iterdir())


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "w"
    args = ["world", "generate", "-o", str(out), "--rooms", "1", "--frames", "4",
            "--width", "64", "--height", "48", "-q"]
    try:
        status = cli_main(args)
    except SystemExit as exc:
        status = int(exc.code or 0)
    if status == 2 and "EGL" in capsys.readouterr().err:
        pytest.skip("no EGL here")
    assert status == 0
    assert json.loads(capsys.readouterr().out)["walks"]["walk1"] == str(out / "walk1")
    assert cli_main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert cli_main([*args, "--overwrite"]) == 0
    with pytest.raises(SystemExit) as exc:
        cli_main(["world", "generate", "-o", str(out), "--rooms", "0"])
    assert exc.value.code == 2


class TestMovedObjects:
    def test_walk2_sees_the_furniture_elsewhere(self, tmp_path: Path) -> None:
        moved = _generate(tmp_path / "moved", frames=12, moved_objects=2)
        record = json.loads((moved / "world.json").read_text())["moved_objects"]
        assert len(record) == 2
        assert all(np.linalg.norm(np.subtract(m["to"], m["from"])) > 0.1 for m in record)
        assert json.loads((moved / "walk2" / "camera.json").read_text())["mesh"] == "mesh.ply"
        before, after = read_mesh_ply(moved / "mesh.ply"), read_mesh_ply(moved / "walk2" / "mesh.ply")
        assert before[0].shape == after[0].shape and not np.array_equal(before[0], after[0])
