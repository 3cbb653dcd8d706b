"""Session alignment (`epg align`, `merge --align`): sessions recorded in other odometry frames
are put into a map's frame by its own re-localization (docs/design.md section 26)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from boxroom import room_points
from places import FieldEncoder, build, walk
from scipy.spatial.transform import Rotation

from epg.cli.main import main
from epg.errors import EpgError, MapFileError
from epg.geometry.points import SceneCloud
from epg.geometry.poses import pose_errors, rotation_angle, similarity_scale, transform_poses
from epg.geometry.twoview import RelativeView, plane_share, relative_view, view_features
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import attach_scene_cloud, graph_scene_cloud
from epg.graph.storage import load_map, save_map
from epg.graph.views import NodeViews
from epg.mapping.merge import move_map
from epg.tasks.align import align_sessions
from epg.tasks.align_views import (
    ACCURACY_DEG,
    ACCURACY_M,
    MAX_PREDICTED,
    MIN_CONFIRMED_SHARE,
    MIN_VIEW_NODES,
    PREDICT_DEG,
    PREDICT_M,
    ViewPair,
    accuracy_bounds,
    chosen_views,
    confirms,
    predicted_pairs,
    require_accuracy,
    view_consensus,
)
from epg.tasks.query import MapSearch
from epg.tasks.verdict import calibrate_and_store

MOVE = np.array([[np.cos(2.0), -np.sin(2.0), 0.0, 12.0],
                 [np.sin(2.0), np.cos(2.0), 0.0, -7.0],
                 [0.0, 0.0, 1.0, 0.5],
                 [0.0, 0.0, 0.0, 1.0]])
"""Where the second session's odometry frame lies: 115 deg of yaw and 14 m away."""


def session(rows: slice, encoder: FieldEncoder, cloud: bool = True) -> EmbeddingPoseGraph:
    """A session of frames `rows` of one 60 s walk (sessions overlap where their rows do)."""
    graph = build(walk(1800, 1, name=f"walk{rows.start}", rows=rows), encoder)
    if cloud:
        attach_scene_cloud(graph, SceneCloud(room_points(0.1).astype(np.float32), voxel=0.1))
    calibrate_and_store(graph)
    return graph


@pytest.fixture(scope="module")
def maps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("align")
    place = FieldEncoder(0)
    elsewhere = FieldEncoder(7)
    elsewhere.seed = 0
    later = slice(600, 1800)
    graphs = {"map": session(slice(0, 1200), place), "again": move_map(session(later, place), MOVE),
              "bare": move_map(session(later, place, cloud=False), MOVE),
              "other": move_map(session(later, elsewhere), MOVE)}
    for name, graph in graphs.items():
        calibrate_and_store(graph)
        save_map(graph, out / f"{name}.epg")
    return {name: out / f"{name}.epg" for name in graphs}


def recovered(transform: np.ndarray) -> tuple[float, float]:
    """Position (metres, worst over a 3 m box) and angle (degrees) error of a found transform."""
    corners = np.array([[x, y, 1.4] for x in (-3, 3) for y in (-3, 3)])
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = corners
    dxyz, dang = pose_errors(transform_poses(np.asarray(transform) @ MOVE, poses), poses)
    return float(dxyz.max()), float(dang.max())


class TestAlign:
    def test_align_recovers_the_session_frame_with_clouds(self, maps: dict[str, Path],
                                                           capsys: pytest.CaptureFixture) -> None:
        capsys.readouterr()
        assert main(["align", str(maps["again"]), "--to", str(maps["map"]), "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert np.asarray(out["transform"]).shape == (4, 4)
        dxyz, dang = recovered(out["transform"])
        assert dxyz < 0.05 and dang < 1.0, (dxyz, dang, out)
        assert out["verdict"] == "known" and out["icp"]["accepted"]
        assert out["agreeing_bundles"] >= 3 and out["scale"] == pytest.approx(1.0)

    def test_align_without_clouds_is_unverified_and_coarse(self, maps: dict[str, Path]) -> None:
        alignment = align_sessions(load_map(maps["bare"]), load_map(maps["map"]))
        dxyz, dang = recovered(alignment.transform)
        assert alignment.verdict == "undetermined" and alignment.unverified and not alignment.icp
        assert "neither scene clouds nor node images (no node images)" in alignment.reason
        with pytest.raises(EpgError, match="--unverified accepts it"):
            alignment.require_overlap()
        assert alignment.require_overlap(accept_unverified=True) is alignment
        assert dxyz < 0.25 and dang < 3.0, (dxyz, dang)

    def test_the_cli_refuses_an_unverified_alignment_unless_asked(self, maps: dict[str, Path],
                                                                 capsys: pytest.CaptureFixture) -> None:
        capsys.readouterr()
        assert main(["align", str(maps["bare"]), "--to", str(maps["map"]), "--json"]) == 2
        captured = capsys.readouterr()
        assert captured.out == "" and len(captured.err.strip().splitlines()) == 1
        assert "--unverified" in captured.err
        assert main(["align", str(maps["bare"]), "--to", str(maps["map"]), "--json", "--unverified"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["unverified"] and not out["verified"] and out["verdict"] == "undetermined"
        assert main(["align", str(maps["again"]), "--to", str(maps["map"]), "--no-icp"]) == 2

    def test_another_place_without_clouds_is_refused_even_unverified(self, maps: dict[str, Path]) -> None:
        other = load_map(maps["other"])
        other.extras = {k: v for k, v in other.extras.items() if not k.startswith("scene_")}
        assert graph_scene_cloud(other) is None
        alignment = align_sessions(other, load_map(maps["map"]))
        assert not alignment.unverified and alignment.verdict != "known"
        with pytest.raises(EpgError, match="cannot align"):
            alignment.require_overlap(accept_unverified=True)

    def test_scale_is_estimated_for_maps_of_another_scale(self, maps: dict[str, Path]) -> None:
        session = move_map(load_map(maps["bare"]), np.diag([1.25, 1.25, 1.25, 1.0]))
        rigid = align_sessions(session, load_map(maps["map"]))
        scaled = align_sessions(session, load_map(maps["map"]), scale=True)
        assert rigid.scale == pytest.approx(1.0)
        assert scaled.unverified and scaled.scale == pytest.approx(0.8, rel=0.02)
        dxyz, dang = recovered(scaled.transform @ np.diag([1.25, 1.25, 1.25, 1.0]))
        assert dxyz < 0.25 and dang < 3.0, (dxyz, dang)

    def test_align_and_merge_refuse_another_place(self, maps: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
        capsys.readouterr()
        out = tmp_path / "merged.epg"
        assert main(["merge", str(maps["map"]), str(maps["other"]), "--align", "-o", str(out)]) == 2
        assert not out.exists() and "cannot align" in capsys.readouterr().err
        assert main(["align", str(maps["other"]), "--to", str(maps["map"]), "--json"]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""
        assert len(captured.err.strip().splitlines()) == 1 and "cannot align" in captured.err

    def test_merge_align_puts_the_session_in_place_and_records_the_transform(
            self, maps: dict[str, Path], tmp_path: Path) -> None:
        out = tmp_path / "merged.epg"
        assert main(["merge", str(maps["map"]), str(maps["again"]), "--align", "-o", str(out)]) == 0
        merged = load_map(out)
        record = merged.build["merged"]
        assert recovered(record["transform_b"])[0] < 0.05
        assert record["alignment"]["verdict"] == "known"
        cloud = graph_scene_cloud(merged)
        assert cloud is not None and np.abs(cloud.points).max() < 10

    def test_sessions_with_separately_fitted_embeddings_are_refused(self, maps: dict[str, Path]) -> None:
        graph = load_map(maps["again"])
        graph.encoders["localization"] = graph.encoders["localization"] | {"config": {"seed": 5}}
        with pytest.raises(MapFileError, match="encoders differ"):
            align_sessions(graph, load_map(maps["map"]))


class TestMoveMap:
    def test_moving_a_map_moves_nodes_held_out_frames_and_cloud(self, maps: dict[str, Path]) -> None:
        graph = load_map(maps["map"])
        moved = move_map(graph, MOVE)
        dxyz, dang = pose_errors(moved.poses, MOVE @ graph.poses)
        assert dxyz.max() < 1e-9 and dang.max() < 0.1
        assert np.allclose(moved.extras["heldout/pose"], MOVE @ graph.extras["heldout/pose"])
        before, after = graph_scene_cloud(graph), graph_scene_cloud(moved)
        assert before is not None and after is not None
        assert np.allclose(after.points, before.points @ MOVE[:3, :3].T + MOVE[:3, 3], atol=1e-4)
        back = move_map(moved, np.linalg.inv(MOVE))
        assert np.array_equal(back.keys, graph.keys)

    def test_a_transform_that_is_not_a_similarity_is_refused(self, maps: dict[str, Path]) -> None:
        from epg.errors import ConfigError
        with pytest.raises(ConfigError, match="similarity"):
            move_map(load_map(maps["map"]), np.diag([1.0, 2.0, 1.0, 1.0]))


def views_map(folder: Path, out: Path, **settings: object) -> Path:
    """A cloudless map of a posed folder (colour histograms: retrieval needs no weights)."""
    from epg.mapping import build as build_map
    build_map.main([folder], out, semantic="none", localization="color-histogram", progress=False,
                   before_save=calibrate_and_store, **settings)
    return out


@pytest.fixture(scope="module")
def walks(small_world: Path, second_world: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("views")
    maps = {"map": views_map(small_world / "walk1", out / "map.epg"),
            "other": views_map(second_world / "walk2", out / "other.epg")}
    save_map(move_map(load_map(views_map(small_world / "walk2", out / "again.epg")), MOVE), out / "moved.epg")
    return maps | {"again": out / "again.epg", "moved": out / "moved.epg"}


class TestAlignByViews:
    def test_a_session_without_clouds_is_aligned_by_its_node_images(self, walks: dict[str, Path],
                                                                    capsys: pytest.CaptureFixture) -> None:
        alignment = align_sessions(load_map(walks["moved"]), load_map(walks["map"]))
        assert alignment.verdict == "known" and alignment.verified_by == "views" and not alignment.unverified
        assert alignment.views["accepted"] and alignment.views["session_nodes"] >= MIN_VIEW_NODES
        dxyz, dang = recovered(alignment.transform)
        assert dxyz < 0.25 and dang < 3.0, (dxyz, dang)
        capsys.readouterr()
        assert main(["align", str(walks["moved"]), "--to", str(walks["map"]), "--json"]) == 0
        printed = json.loads(capsys.readouterr().out)
        assert printed["verified_by"] == "views" and printed["views"]["accepted"]
        assert recovered(printed["transform"])[0] < 0.25

    def test_the_node_images_of_another_world_do_not_verify(self, walks: dict[str, Path],
                                                             capsys: pytest.CaptureFixture) -> None:
        other = move_map(load_map(walks["other"]), MOVE)
        alignment = align_sessions(other, load_map(walks["map"]))
        assert alignment.verdict != "known" and not alignment.views["accepted"]
        assert alignment.views["reason"] in alignment.reason
        capsys.readouterr()
        assert main(["align", str(walks["other"]), "--to", str(walks["map"]), "--json"]) == 2
        assert "cannot align" in capsys.readouterr().err

    def test_without_views_the_same_session_is_unverified(self, walks: dict[str, Path],
                                                          capsys: pytest.CaptureFixture) -> None:
        alignment = align_sessions(load_map(walks["moved"]), load_map(walks["map"]), views=False)
        assert alignment.verdict != "known" and not alignment.views
        assert main(["align", str(walks["moved"]), "--to", str(walks["map"]), "--no-views"]) == 2

    def test_merge_align_takes_the_views_transform(self, walks: dict[str, Path], tmp_path: Path) -> None:
        out = tmp_path / "merged.epg"
        assert main(["merge", str(walks["map"]), str(walks["moved"]), "--align", "-o", str(out)]) == 0
        record = load_map(out).build["merged"]
        assert record["alignment"]["verified_by"] == "views"
        assert recovered(record["transform_b"])[0] < 0.25


@pytest.fixture(scope="module")
def look_alike_walks(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """World 4 of 3 rooms, walks of 300 frames: walk1 stays in rooms 0-1, walk2 in rooms 1-2 and
    they see no common place (no walk2 node lies within 1 m and 30 deg of a walk1 node), but
    rooms 0 and 2 look alike turned by 180 deg. effnet-vlad with one vocabulary for both walks,
    no scene clouds."""
    pytest.importorskip("moderngl")
    from epg.mapping import build as build_map
    from epg.mapping import vocab
    from epg.world.generate import generate_world

    out = tmp_path_factory.mktemp("look-alike")
    try:
        generate_world(out / "world", seed=4, rooms=3, frames=300, width=160, height=120)
    except EpgError as exc:
        if "EGL" in str(exc):
            pytest.skip(f"no EGL here: {exc}")
        raise
    walks = [out / "world" / "walk1", out / "world" / "walk2"]
    vocab.main(walks, out / "vocab.safetensors", images=100)
    for folder in walks:
        build_map.main([folder], out / f"{folder.name}.epg", semantic="none", localization="effnet-vlad",
                       vocab=out / "vocab.safetensors", progress=False, before_save=calibrate_and_store)
    return {"map": out / "walk1.epg", "session": out / "walk2.epg"}


class TestLookAlikeRooms:
    def test_a_transform_the_images_do_not_confirm_is_refused(self, look_alike_walks: dict[str, Path],
                                                               tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
        """A few neighbouring nodes of walk2 agree on 170 deg and 17 m (the images of two rooms that
        look alike); everywhere else that transform puts walk2 beside walk1 nodes, the images do
        not match. Before the check: known, verified by views."""
        session, target = load_map(look_alike_walks["session"]), load_map(look_alike_walks["map"])
        alignment = align_sessions(move_map(session, MOVE), target)
        assert alignment.verdict != "known" and not alignment.views["accepted"], alignment.views
        views = alignment.views
        assert views["session_nodes"] >= MIN_VIEW_NODES and views["off_plane_pairs"] >= 2
        assert views["confirmed_pairs"] < MIN_CONFIRMED_SHARE * views["predicted_pairs"]
        assert "do not support" in alignment.reason
        capsys.readouterr()
        args = [str(look_alike_walks["session"]), "--to", str(look_alike_walks["map"])]
        assert main(["align", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "do not support" in err[0]
        out = tmp_path / "updated.epg"
        assert main(["update", str(look_alike_walks["map"]), str(look_alike_walks["session"]), "--align",
                     "-o", str(out)]) == 2
        assert not out.exists()

    def test_the_walks_of_one_world_are_confirmed(self, walks: dict[str, Path]) -> None:
        alignment = align_sessions(load_map(walks["moved"]), load_map(walks["map"]))
        views = alignment.views
        assert views["accepted"] and views["predicted_pairs"] >= MIN_VIEW_NODES
        assert views["confirmed_pairs"] >= MIN_CONFIRMED_SHARE * views["predicted_pairs"]


class TestPredictedPairs:
    def test_a_session_predicts_the_map_nodes_it_stands_beside(self, maps: dict[str, Path]) -> None:
        target, moved = load_map(maps["map"]), load_map(maps["again"])
        back = np.linalg.inv(MOVE)
        pairs = predicted_pairs(moved, target, back)
        assert len(pairs) >= MIN_VIEW_NODES and len(pairs) <= MAX_PREDICTED
        poses = transform_poses(back, moved.poses)
        for node, map_node in pairs:
            dxyz, _ = pose_errors(poses[node], target.poses[map_node])
            assert dxyz[0] <= PREDICT_M
            assert poses[node, :3, 2] @ target.poses[map_node, :3, 2] >= np.cos(np.radians(PREDICT_DEG))
        assert predicted_pairs(moved, target, np.eye(4)) == []
        assert len(predicted_pairs(moved, target, back, max_pairs=5)) == 5

    def test_pairs_agreeing_with_the_transform_confirm_it(self) -> None:
        T = np.array(MOVE)
        good = synthetic_pairs(T, 6, np.random.default_rng(1), noise_deg=1.0)
        turned = np.eye(4)
        turned[:3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
        assert all(confirms(p, T) for p in good)
        assert not any(confirms(p, T @ turned) for p in good)


class TestAlignRedKitchenByViews:
    def test_the_second_half_without_clouds_is_put_back(self, redkitchen: Path, tmp_path: Path) -> None:
        """RedKitchen frames 500-999 against 0-499, 0.2 m cells, no scene clouds: the bundles alone
        cannot tell (no bundle known), the node images put the session back within 25 cm / 3 deg."""
        first = load_map(views_map(redkitchen, tmp_path / "a.epg", frames=slice(0, 500), dl=0.2))
        second = load_map(views_map(redkitchen, tmp_path / "b.epg", frames=slice(500, 1000), dl=0.2))
        assert graph_scene_cloud(first) is None and graph_scene_cloud(second) is None
        alignment = align_sessions(move_map(second, MOVE), first)
        assert alignment.verdict == "known" and alignment.verified_by == "views", alignment.reason
        assert align_sessions(move_map(second, MOVE), first, views=False).verdict != "known"
        dxyz, dang = pose_errors(transform_poses(alignment.transform @ MOVE, second.poses), second.poses)
        assert float(np.sqrt(np.mean(dxyz ** 2))) < 0.25 and float(dang.max()) < 3.0, (dxyz, dang)


class TestRelativeView:
    def test_an_image_against_itself_has_no_rotation(self, walks: dict[str, Path]) -> None:
        graph = load_map(walks["map"])
        features = view_features(NodeViews(graph).image(3), graph.intrinsics(3))
        view = relative_view(features, features)
        assert view is not None and view.inliers >= 15
        assert np.degrees(rotation_angle(view.rotation)) < 0.5

    def test_two_nodes_of_a_walk_give_their_relative_rotation(self, walks: dict[str, Path]) -> None:
        graph = load_map(walks["map"])
        views = NodeViews(graph)
        checked = []
        for a in range(len(graph) - 1):
            b = a + 1
            view = relative_view(view_features(views.image(a), graph.intrinsics(a)),
                                 view_features(views.image(b), graph.intrinsics(b)))
            if view is None or view.inliers < 40:
                continue
            truth = graph.poses[a][:3, :3].T @ graph.poses[b][:3, :3]
            checked.append(float(np.degrees(rotation_angle(view.rotation @ truth.T))))
        assert len(checked) >= 5 and float(np.median(checked)) < 3.0, checked

    def test_points_on_a_plane_share_one_homography_and_a_scene_does_not(self) -> None:
        rng = np.random.default_rng(2)
        xy = rng.uniform(-1, 1, (200, 2))

        def seen(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            points = np.column_stack([xy * depth[:, None], depth])
            moved = points - [0.5, 0.0, 0.0]
            return 500 * points[:, :2] / points[:, 2:], 500 * moved[:, :2] / moved[:, 2:]

        assert plane_share(*seen(np.full(200, 3.0))) > 0.95
        assert plane_share(*seen(rng.uniform(1.0, 6.0, 200))) < 0.5

    def test_a_blank_image_has_no_relative_view(self, walks: dict[str, Path]) -> None:
        graph = load_map(walks["map"])
        blank = view_features(np.full((120, 160, 3), 128, np.uint8), graph.intrinsics(0))
        seen = view_features(NodeViews(graph).image(0), graph.intrinsics(0))
        assert len(blank.descriptors) == 0 and relative_view(seen, blank) is None


def synthetic_pairs(T: np.ndarray, nodes: int, rng: np.random.Generator, noise_deg: float = 1.0,
                    plane: float = 0.4) -> list[ViewPair]:
    """Pairs of session nodes on a 4 m circle with map nodes near them, under map = T session;
    `plane`: the share of each pair's matches on one plane."""
    pairs = []
    for i in range(nodes):
        seen = np.eye(4)
        seen[:3, :3] = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix()
        seen[:3, 3] = [4 * np.cos(i), 4 * np.sin(i), 1.5]
        truth = T @ seen
        truth[:3, :3] /= np.cbrt(np.linalg.det(T[:3, :3]))
        there = truth.copy()
        there[:3, 3] += rng.normal(scale=0.5, size=3)
        wobble = Rotation.from_rotvec(np.radians(noise_deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
        rotation = there[:3, :3].T @ truth[:3, :3] @ wobble
        direction = there[:3, :3].T @ (truth[:3, 3] - there[:3, 3])
        view = RelativeView(rotation, direction / np.linalg.norm(direction), 50, 80, plane)
        pairs.append(ViewPair.between(seen, there, i, i + 100, view))
    return pairs


class TestViewConsensus:
    def test_agreeing_pairs_give_the_transform_despite_outliers(self) -> None:
        rng = np.random.default_rng(3)
        pairs = synthetic_pairs(MOVE, 12, rng)
        wrong = synthetic_pairs(np.linalg.inv(MOVE), 5, rng)
        fit = view_consensus(pairs + wrong)
        assert fit.accepted and fit.agreeing == 12 and fit.session_nodes == 12
        dxyz, dang = pose_errors(fit.transform, MOVE)
        assert dxyz[0] < 0.1 and dang[0] < 1.0, (dxyz, dang)

    def test_scale_is_fitted_from_the_lines(self) -> None:
        scaled = MOVE @ np.diag([0.8, 0.8, 0.8, 1.0])
        fit = view_consensus(synthetic_pairs(scaled, 12, np.random.default_rng(4), noise_deg=0.2), scale=True)
        assert fit.accepted and similarity_scale(fit.transform) == pytest.approx(0.8, rel=0.02)

    def test_pairs_that_match_on_one_plane_only_are_not_accepted(self) -> None:
        """A photograph hung in two worlds: many nodes agree, every match on its plane."""
        fit = view_consensus(synthetic_pairs(MOVE, 12, np.random.default_rng(6), plane=0.95))
        assert not fit.accepted and fit.session_nodes == 12 and fit.off_plane == 0
        assert "one plane only" in fit.reason
        mixed = synthetic_pairs(MOVE, 10, np.random.default_rng(6), plane=0.95)
        mixed += synthetic_pairs(MOVE, 2, np.random.default_rng(7), plane=0.5)
        assert view_consensus(mixed).accepted

    def test_pairs_from_too_few_nodes_are_not_accepted(self) -> None:
        pairs = synthetic_pairs(MOVE, 3, np.random.default_rng(5))
        fit = view_consensus(pairs + pairs)
        assert not fit.accepted and fit.agreeing == 6 and "only 3 session" in fit.reason
        assert not view_consensus([]).accepted


class TestChosenViews:
    def test_half_spread_half_most_like_the_map(self, maps: dict[str, Path]) -> None:
        session, target = load_map(maps["again"]), load_map(maps["map"])
        search = MapSearch(target)
        chosen = chosen_views(session, search, max_views=10)
        assert len(chosen) == 10 and len(np.unique(chosen)) == 10 and len(session) > 10
        scores = np.array([h[0].score for h in search.search(
            "localization", np.asarray(session.embedding("localization"), np.float32), 1)])
        assert int(np.argmax(scores)) in chosen.tolist()

    def test_a_small_session_matches_every_node(self, maps: dict[str, Path]) -> None:
        session = load_map(maps["again"])
        chosen = chosen_views(session, MapSearch(load_map(maps["map"])), max_views=len(session))
        assert sorted(chosen.tolist()) == list(range(len(session)))


class TestAccuracyBound:
    def test_lines_that_all_run_one_way_do_not_fix_the_translation(self) -> None:
        """A road: every session camera seen straight ahead of (or behind) its map node."""
        pairs = synthetic_pairs(MOVE, 12, np.random.default_rng(8), noise_deg=0.2)
        road = [ViewPair(p.session_node, p.map_node, p.view, p.rotation, p.centre,
                         np.array([1.0, 0.0, 0.0]), p.session_centre) for p in pairs]
        fit = view_consensus(road)
        assert fit.accepted and not np.isfinite(accuracy_bounds(fit.members, fit.transform)[0])
        require_accuracy(fit, np.stack([p.session_centre for p in pairs]))
        assert not fit.accepted and "fix the transform only" in fit.reason

    def test_agreeing_pairs_bound_their_own_error(self) -> None:
        fit = view_consensus(synthetic_pairs(MOVE, 12, np.random.default_rng(3)))
        require_accuracy(fit, np.stack([p.session_centre for p in fit.members]))
        centres = np.stack([p.session_centre for p in fit.members])
        gap = fit.transform - MOVE
        off = np.linalg.norm(centres @ gap[:3, :3].T + gap[:3, 3], axis=1)
        _, dang = pose_errors(fit.transform, MOVE)
        assert fit.accepted and dang[0] <= fit.bound_deg <= ACCURACY_DEG
        assert np.sqrt(np.mean(off ** 2)) <= fit.bound_m <= ACCURACY_M
        assert fit.to_json()["bound_m"] == round(fit.bound_m, 4)

    def test_scattered_rotations_are_refused(self) -> None:
        fit = view_consensus(synthetic_pairs(MOVE, 5, np.random.default_rng(9), noise_deg=2.5))
        require_accuracy(fit, np.stack([p.session_centre for p in fit.members]))
        assert fit.bound_deg > 1.0
        assert fit.accepted == (fit.bound_deg <= ACCURACY_DEG and fit.bound_m <= ACCURACY_M)
