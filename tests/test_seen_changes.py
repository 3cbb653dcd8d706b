"""Changes seen from other viewpoints (`epg.mapping.seen_changes`, docs/design.md section 31): a
session on another route judges each map node's place by its depth, or says it cannot.

The scenes are ray-cast here: a box room, optionally with a cube standing in it, seen by
cameras on two routes (64 x 48 pixels, depth in millimetres), written as folder datasets."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epg.cli.main import main
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import rotation_angle
from epg.graph.storage import load_map
from epg.mapping import build
from epg.mapping.revisit import update_map
from epg.mapping.seen_changes import (
    CHANGED_SHARE,
    ChangeFloor,
    _DepthView,
    _judged,
    change_floor,
    seen_changes,
    settled,
)

CAMERA = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
ROOM = (np.array([0.0, 0.0, 0.0]), np.array([6.0, 4.0, 3.0]))
CUBE = (np.array([2.7, 3.0, 0.6]), np.array([3.3, 3.6, 1.8]))
"""A cabinet that stands before the far wall in the changed sessions."""


def pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    """A camera at (x, y, 1.5 m) looking level along `yaw_deg` (OpenCV axes: y down)."""
    yaw = np.radians(yaw_deg)
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(down, forward), down, forward])
    T[:3, 3] = [x, y, 1.5]
    return T


def ray_cast(T: np.ndarray, cube: bool) -> np.ndarray:
    """Metric z-depth [48, 64] of the room (and the cube) seen from camera pose `T`."""
    v, u = np.mgrid[0:CAMERA.height, 0:CAMERA.width]
    rays = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones(u.shape)], -1)
    d = rays.reshape(-1, 3) @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        exits = np.where(d > 0, (ROOM[1] - o) / d, (ROOM[0] - o) / d)
        t = np.nanmin(np.where(np.isfinite(exits) & (exits > 0), exits, np.inf), axis=1)
        if cube:
            a, b = (CUBE[0] - o) / d, (CUBE[1] - o) / d
            near, far = np.nanmax(np.minimum(a, b), axis=1), np.nanmin(np.maximum(a, b), axis=1)
            t = np.where((near <= far) & (near > 0), np.minimum(t, near), t)
    return t.reshape(CAMERA.height, CAMERA.width)


def sees_the_cube(T: np.ndarray) -> bool:
    """Whether the cabinet covers more than 2 % of the view from `T` (the truth)."""
    return float(np.mean(np.abs(ray_cast(T, True) - ray_cast(T, False)) > 0.05)) > 0.02


def write_walk(root: Path, poses: list[np.ndarray], cube: bool, seed: int) -> Path:
    """A folder dataset of the ray-cast views (random colour images: the encoders do not matter)."""
    rng = np.random.default_rng(seed)
    for sub in ("images", "depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "camera.json").write_text(json.dumps(CAMERA.to_dict() | {"depth_scale": 0.001, "up": [0, 0, 1]}))
    with open(root / "poses.csv", "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["image", "timestamp", "depth", "tx", "ty", "tz", "qx", "qy", "qz", "qw"])
        for i, T in enumerate(poses):
            name = f"{i:05d}"
            cv2.imwrite(str(root / "images" / f"{name}.png"), rng.integers(0, 255, (48, 64, 3), np.uint8))
            depth_mm = np.round(ray_cast(T, cube) * 1000).astype(np.uint16)
            cv2.imwrite(str(root / "depth" / f"{name}.png"), depth_mm)
            out.writerow([f"images/{name}.png", f"{i / 5:.3f}", f"depth/{name}.png", *T[:3, 3],
                          *Rotation.from_matrix(T[:3, :3]).as_quat()])
    return root


MAP_ROUTE = [pose(x, 1.0, 90.0) for x in np.linspace(1.0, 5.0, 24)]
"""Along the room at y = 1 m, facing the far wall."""
OTHER_ROUTE = [pose(x, 2.0, 90.0 + 25.0 * np.sin(x * 2)) for x in np.linspace(1.5, 4.5, 24)]
"""Another route a metre nearer the wall, turning from side to side."""
AWAY = [pose(x, 3.0, -90.0) for x in np.linspace(1.0, 5.0, 12)]
"""Looking the other way (at the near wall)."""


@pytest.fixture(scope="module")
def maps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("seen")
    walks = {"map": (MAP_ROUTE, False), "same": (OTHER_ROUTE, False), "changed": (OTHER_ROUTE, True),
             "away": (AWAY, True)}
    for i, (name, (poses, cube)) in enumerate(walks.items()):
        folder = write_walk(out / name, poses, cube, i)
        build.main([folder], out / f"{name}.epg", semantic="none", localization="color-histogram",
                   progress=False, dl=0.25)
    return {name: out / f"{name}.epg" for name in walks}


def view(T: np.ndarray, cube: bool) -> _DepthView:
    return _DepthView.of(ray_cast(T, cube).astype(np.float32), CAMERA, T)


class TestJudged:
    def test_the_same_place_from_elsewhere_is_unchanged(self) -> None:
        mine = view(pose(3.0, 1.0, 90.0), False)
        judged = _judged(0, mine, [view(T, False) for T in OTHER_ROUTE[8:16]])
        assert judged.state == "unchanged" and judged.changed == 0.0 and judged.seen > 0.5, judged

    def test_an_object_that_appeared_is_a_change(self) -> None:
        judged = _judged(0, view(pose(3.0, 1.0, 90.0), False), [view(T, True) for T in OTHER_ROUTE[8:16]])
        assert judged.state == "changed" and judged.changed > CHANGED_SHARE, judged

    def test_an_object_that_left_is_a_change(self) -> None:
        judged = _judged(0, view(pose(3.0, 1.0, 90.0), True), [view(T, False) for T in OTHER_ROUTE[8:16]])
        assert judged.state == "changed", judged

    def test_a_place_nobody_looks_at_is_undetermined(self) -> None:
        judged = _judged(0, view(pose(3.0, 1.0, 90.0), False), [view(T, False) for T in AWAY])
        assert judged.state == "undetermined" and judged.views == 0
        assert judged.reason == "no session camera looks at it"
        assert _judged(0, None, []).reason == "the map node has no depth"

    def test_one_view_of_a_stray_point_is_not_a_change(self) -> None:
        """A depth sensor's stray pixels appear in one view at a time."""
        mine = view(pose(3.0, 1.0, 90.0), False)
        noisy = view(OTHER_ROUTE[12], True)
        judged = _judged(0, mine, [noisy] + [view(T, False) for T in OTHER_ROUTE[8:12]])
        assert judged.state == "unchanged", judged


class TestSeenChanges:
    def test_another_route_finds_the_cabinet(self, maps: dict[str, Path]) -> None:
        graph = load_map(maps["map"])
        found = {c.node: c for c in seen_changes(graph, load_map(maps["changed"]))}
        truth = {i for i in range(len(graph)) if sees_the_cube(graph.poses[i])}
        assert truth and {i for i, c in found.items() if c.state == "changed"} == truth, found
        unchanged = seen_changes(graph, load_map(maps["same"]))
        assert not [c for c in unchanged if c.state == "changed"]
        assert sum(c.state == "unchanged" for c in unchanged) >= len(graph) // 2

    def test_a_session_looking_away_judges_nothing(self, maps: dict[str, Path]) -> None:
        found = seen_changes(load_map(maps["map"]), load_map(maps["away"]))
        assert all(c.state == "undetermined" and c.reason for c in found)

    def test_the_floor_is_the_maps_own(self, maps: dict[str, Path]) -> None:
        floor = change_floor(load_map(maps["map"]))
        assert floor.share == CHANGED_SHARE and "measured on" in floor.source
        graph = load_map(maps["map"])
        strict = seen_changes(graph, load_map(maps["changed"]), floor=ChangeFloor(0.99, "given"))
        assert not [c for c in strict if c.state == "changed"]


class TestUpdateFromAnotherRoute:
    def test_update_marks_what_another_route_saw_changed(self, maps: dict[str, Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
        graph = load_map(maps["map"])
        updated, report = update_map(graph, load_map(maps["changed"]), 10.0)
        assert report.seen_changed and report.revisited == 0
        assert all(sees_the_cube(updated.poses[i]) for i in report.seen_changed)
        judged = sum(report.undetermined.values()) + report.seen_unchanged + len(report.seen_changed)
        assert judged == len(graph)
        _, before = update_map(graph, load_map(maps["changed"]), 10.0, depth=False)
        assert not before.seen_changed and not before.changed
        out = tmp_path / "updated.epg"
        assert main(["update", str(maps["map"]), str(maps["changed"]), "-o", str(out), "--stamp", "10"]) == 0
        assert "seen changed from elsewhere" in capsys.readouterr().err
        assert main(["changes", str(out), "--since", "10", "--json"]) == 0
        listed = json.loads(capsys.readouterr().out)
        assert {c["node"] for c in listed["changes"] if c["change"] == "changed"} >= set(report.seen_changed)


class TestSettled:
    OFF = Rotation.from_euler("xyz", [0.2, -0.3, 0.5], degrees=True)

    def off_by(self) -> np.ndarray:
        """An alignment error: 6 cm and 0.6 deg."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.OFF.as_matrix(), [0.05, -0.03, 0.01]
        return T

    def test_a_session_a_few_centimetres_off_is_settled_back(self) -> None:
        ours = [view(T, False) for T in MAP_ROUTE]
        error = self.off_by()
        theirs = [view(T, False).moved(error) for T in OTHER_ROUTE]
        back = settled(ours, theirs) @ error
        assert np.linalg.norm(back[:3, 3]) < 0.5 * np.linalg.norm(error[:3, 3])
        assert np.degrees(rotation_angle(back[:3, :3])) < 0.5 * self.OFF.magnitude() * 180 / np.pi

    def test_an_unchanged_place_stays_unchanged_under_that_error(self) -> None:
        error = self.off_by()
        mine = view(pose(3.0, 1.0, 90.0), False)
        theirs = [view(T, False).moved(error) for T in OTHER_ROUTE[8:16]]
        snap = settled([view(T, False) for T in MAP_ROUTE], theirs)
        judged = _judged(0, mine, [v.moved(snap) for v in theirs])
        assert judged.state == "unchanged" and judged.changed < CHANGED_SHARE, judged

    def test_depth_that_corresponds_nowhere_is_left_alone(self) -> None:
        far = np.eye(4)
        far[:3, 3] = [0.0, 0.0, 10.0]
        ours = [view(T, False) for T in MAP_ROUTE]
        assert np.array_equal(settled(ours, [view(T, False).moved(far) for T in OTHER_ROUTE]), np.eye(4))
