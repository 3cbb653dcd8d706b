"""A bundle's estimate confirmed by the map's node images (`bundle_views`), and the verdict that
asks for it when the frames' consistency falls short (docs/design.md section 30)."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_align import views_map

from epg.data.detect import open_sequence
from epg.data.frame import Frame
from epg.geometry.poses import pose_errors
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.tasks.align_views import (
    MIN_VIEW_NODES,
    PREDICT_DEG,
    PREDICT_M,
    ViewAlignment,
    beside_nodes,
    bundle_views,
)
from epg.tasks.locate import locate_bundle
from epg.tasks.query import MapSearch
from epg.tasks.verdict import (
    CONSISTENCY_SHARE,
    Thresholds,
    judge,
    store_thresholds,
    stored_thresholds,
    verdict_rule,
)

BUNDLE = 15


def bundle(folder: Path, start: int, stride: int = 8) -> list[Frame]:
    """BUNDLE frames of a posed folder, every `stride`-th from row `start`."""
    sequence = open_sequence(folder)
    table = sequence.pose_table()
    return [sequence.frame(int(table.indices[r])) for r in range(start, start + BUNDLE * stride, stride)]


def off(pose: np.ndarray, metres: float, degrees: float) -> np.ndarray:
    """`pose` moved `metres` along x and turned `degrees` about its camera's y axis."""
    moved = pose.copy()
    moved[:3, :3] = pose[:3, :3] @ Rotation.from_euler("y", degrees, degrees=True).as_matrix()
    moved[0, 3] += metres
    return moved


def views_of(graph: EmbeddingPoseGraph, frames: list[Frame], pose: np.ndarray) -> ViewAlignment | None:
    odometry = np.stack([f.pose for f in frames])
    return bundle_views(graph, [f.image() for f in frames], [f.intrinsics for f in frames], odometry, pose,
                        len(frames) // 2)


@pytest.fixture(scope="module")
def world_map(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return views_map(small_world / "walk1", tmp_path_factory.mktemp("bundle-views") / "map.epg")


STARTS = range(0, 160, 20)
"""Where walk2's bundles start (walk2 crosses walk1's rooms on another route at first)."""


@pytest.fixture(scope="module")
def confirmed(world_map: Path, small_world: Path) -> dict[int, ViewAlignment]:
    """walk2's bundles whose loose estimate (0.3 m, 8 deg off their true pose) the node images
    confirm, by start row."""
    graph = load_map(world_map)
    found = {}
    for start in STARTS:
        frames = bundle(small_world / "walk2", start)
        views = views_of(graph, frames, off(frames[len(frames) // 2].pose, 0.3, 8.0))
        assert views is not None
        if views.accepted:
            found[start] = views
    return found


class TestBundleViews:
    def test_loose_estimates_of_stretches_the_map_saw_are_confirmed_and_tightened(
            self, confirmed: dict[int, ViewAlignment], small_world: Path) -> None:
        assert confirmed, "no bundle of walk2 was confirmed by the node images"
        for start, views in confirmed.items():
            assert views.session_nodes >= MIN_VIEW_NODES and views.map_nodes >= MIN_VIEW_NODES
            assert 0 < views.confirmed <= views.predicted <= BUNDLE
            truth = bundle(small_world / "walk2", start)[BUNDLE // 2].pose
            dxyz, dang = pose_errors(views.transform @ truth, truth)  # odometry = truth: identity expected
            assert dxyz[0] < 0.15 and dang[0] < 2.0

    def test_an_estimate_beyond_the_coarse_threshold_is_not_confirmed(
            self, world_map: Path, small_world: Path, confirmed: dict[int, ViewAlignment]) -> None:
        graph = load_map(world_map)
        start = min(confirmed)
        frames = bundle(small_world / "walk2", start)
        views = views_of(graph, frames, off(frames[len(frames) // 2].pose, 0.0, 60.0))
        assert views is not None and not views.accepted and views.reason

    def test_frames_of_another_world_are_not_confirmed(self, world_map: Path, second_world: Path) -> None:
        graph = load_map(world_map)
        for start in STARTS:
            frames = bundle(second_world / "walk2", start)
            for node in range(0, len(graph), max(1, len(graph) // 4)):
                views = views_of(graph, frames, graph.poses[node])
                assert views is not None and not views.accepted

    def test_a_map_without_node_images_cannot_say(self, small_world: Path, tmp_path: Path) -> None:
        graph = imageless(small_world, tmp_path)
        frames = bundle(small_world / "walk1", 100)
        assert views_of(graph, frames, frames[len(frames) // 2].pose) is None

    def test_a_pose_far_from_every_node_places_no_frame(self, world_map: Path, small_world: Path) -> None:
        graph = load_map(world_map)
        frames = bundle(small_world / "walk1", 100)
        views = views_of(graph, frames, off(frames[len(frames) // 2].pose, 100.0, 0.0))
        assert views is not None and not views.accepted and views.predicted == 0


class TestBesideNodes:
    def test_each_pose_gets_its_nearest_nodes_beside_it_facing_its_way(self, world_map: Path) -> None:
        graph = load_map(world_map)
        poses = np.stack([off(graph.poses[n], 0.2, 5.0) for n in range(0, len(graph), 3)])
        for per_pose in (1, 2, 3):
            placed = beside_nodes(graph, poses, per_pose=per_pose)
            rows = [row for row, _ in placed]
            assert set(rows) == set(range(len(poses))) and max(rows.count(r) for r in rows) <= per_pose
            for row, node in placed:
                assert np.linalg.norm(graph.positions[node] - poses[row, :3, 3]) <= PREDICT_M
                assert graph.poses[node, :3, 2] @ poses[row, :3, 2] >= np.cos(np.radians(PREDICT_DEG))
            for row in range(len(poses)):
                mine = [n for r, n in placed if r == row]
                distance = np.linalg.norm(graph.positions[mine] - poses[row, :3, 3], axis=1)
                assert np.all(np.diff(distance) >= 0)

    def test_nothing_is_beside_a_pose_far_away_or_an_empty_list(self, world_map: Path) -> None:
        graph = load_map(world_map)
        assert beside_nodes(graph, off(graph.poses[0], 100.0, 0.0)[None]) == []
        assert beside_nodes(graph, np.zeros((0, 4, 4))) == []


class _Asked:
    """A `views` callback that records whether the verdict asked it."""

    def __init__(self, accepted: bool | None) -> None:
        self.accepted, self.calls = accepted, 0

    def __call__(self) -> ViewAlignment | None:
        self.calls += 1
        if self.accepted is None:
            return None
        return ViewAlignment(np.eye(4), 6, 6, 6, 5, 0.01, 0.2, self.accepted,
                             "" if self.accepted else "only 3 of their images match there (4 needed)")


class TestVerdictAsksTheNodeImages:
    HELD_OUT = Thresholds(simple=0.5, bundle=0.3, appearance=0.65, source="held-out")

    def test_frames_that_match_where_the_estimate_puts_them_need_no_images(self) -> None:
        asked = _Asked(False)
        verdict = judge(self.HELD_OUT, "bundle", 0.45, 0.7, CONSISTENCY_SHARE * 0.5 + 0.01, asked)
        assert verdict.state == "known" and asked.calls == 0

    @pytest.mark.parametrize(("accepted", "state"), [(True, "known"), (False, "unknown"), (None, "unknown")])
    def test_below_the_consistency_the_node_images_decide(self, accepted: bool | None, state: str) -> None:
        asked = _Asked(accepted)
        verdict = judge(self.HELD_OUT, "bundle", 0.45, 0.7, 0.2, asked)
        assert verdict.state == state and asked.calls == 1
        if accepted is False:
            assert "node images" in verdict.reason and "4 needed" in verdict.reason

    def test_a_support_below_the_threshold_is_unknown_without_asking(self) -> None:
        asked = _Asked(True)
        assert judge(self.HELD_OUT, "bundle", 0.2, 0.7, 0.2, asked).state == "unknown"
        assert asked.calls == 0

    def test_the_rule_states_the_images_test(self) -> None:
        text = verdict_rule(self.HELD_OUT, "bundle").text()
        assert "node images confirm" in text and f"at least {MIN_VIEW_NODES} frames" in text


def unreachable(graph: EmbeddingPoseGraph) -> None:
    """Store thresholds under which no bundle's consistency passes (0.95 x an image threshold of
    10) and every support does: the node images alone decide."""
    stored = stored_thresholds(graph)
    assert stored is not None
    store_thresholds(graph, replace(stored, simple=10.0, bundle=0.0))


def imageless(world: Path, tmp_path: Path) -> EmbeddingPoseGraph:
    """A map of `world`'s walk1 whose node images are nowhere: its source removed, its
    thumbnails dropped."""
    shutil.copytree(world, tmp_path / "world")
    graph = load_map(views_map(tmp_path / "world" / "walk1", tmp_path / "map.epg"))
    shutil.rmtree(tmp_path / "world")
    for key in [k for k in graph.extras if k.startswith("thumbnails/")]:
        del graph.extras[key]
    return graph


class TestLocateBundleByViews:
    def test_bundles_the_node_images_confirm_are_known_at_their_pose(
            self, world_map: Path, small_world: Path) -> None:
        graph = load_map(world_map)
        unreachable(graph)
        search, by_views = MapSearch(graph), 0
        for start in STARTS:
            frames = bundle(small_world / "walk2", start)
            location = locate_bundle(search, frames)
            assert location.verdict is not None and location.estimate is not None
            views = location.to_json().get("views")
            assert views is not None  # every support passes, no consistency does: the images were asked
            assert location.verdict.known == views["accepted"], location.verdict.reason
            if views["accepted"]:
                by_views += 1
                assert views["pose_from"] == "node images"
                dxyz, dang = pose_errors(location.estimate.pose, frames[BUNDLE // 2].pose)
                assert dxyz[0] < 0.15 and dang[0] < 2.0
            else:
                assert "node images" in location.verdict.reason and "pose_from" not in views
        assert by_views > 0

    def test_without_images_the_verdict_is_the_consistency_alone(
            self, small_world: Path, tmp_path: Path) -> None:
        graph = imageless(small_world, tmp_path)
        unreachable(graph)
        location = locate_bundle(MapSearch(graph), bundle(small_world / "walk2", 60))
        assert location.verdict is not None and location.verdict.state == "unknown"
        assert "views" not in location.to_json() and "node images" not in location.verdict.reason
