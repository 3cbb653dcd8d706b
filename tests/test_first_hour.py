"""A new user's first hour (issue 16): "not found", routes from off the graph, frames of a
dataset as queries, one confidence scale, merge advice, readers' warnings, contact sheets."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fakes import WordEncoder
from test_cli_build import assert_one_line_error, run_cli, write_folder_dataset
from test_readers import nerf  # noqa: F401  (fixture)
from test_tasks import TestNavigation as Corridor
from test_tasks import make_map, search_of

from epg.cli.main import main
from epg.data.folder import FolderSequence
from epg.data.nerf import NerfSequence
from epg.encoders.base import RelevanceRecipe, create_encoder
from epg.encoders.conse import ConseEncoder
from epg.errors import DatasetError, MapFileError
from epg.graph.storage import load_map
from epg.mapping.build import main as build_main
from epg.mapping.merge import check_compatible, fitted_state_differences
from epg.tasks.disambiguate import disambiguate
from epg.tasks.navigate import navigate
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import BundleConfig, agreement, bundle_estimate
from epg.viz.sheet import contact_sheet, fit_into, tile_size


class TestRelevance:
    def test_recipe_is_a_pairwise_softmax_against_the_canonical_phrases(self) -> None:
        recipe = RelevanceRecipe()
        np.testing.assert_allclose(recipe.relevance([0.3], [[0.3, 0.1]]), [0.5], atol=1e-6)
        high, low = recipe.relevance([0.6, 0.0], [[0.2, 0.1], [0.2, 0.1]])
        assert high > 0.95 and low < 0.15
        shifted = replace(recipe, margin=0.2).relevance([0.3], [[0.3]])
        assert shifted[0] == pytest.approx(1 / (1 + np.exp(-2.0)), abs=1e-6)
        assert recipe.relevance([0.1], np.zeros((1, 0)))[0] == 1.0

    def test_encoders_carry_their_recipe(self) -> None:
        assert ConseEncoder.relevance_recipe.margin < 0 and "measured" in ConseEncoder.relevance_recipe.source
        clip = create_encoder("clip")
        assert clip.relevance_recipe.margin == 0 and clip.relevance_recipe.threshold == 0.5
        assert clip.relevance_recipe.canonical == ("object", "things", "stuff", "texture")

    def test_found_and_not_found(self) -> None:
        graph = make_map([[0, 0, 1], [3, 0, 1]], [[0, 5, 1], [3, 5, 1]], ["sofa", "cat"])
        search = search_of(graph)
        there = search.answer("the cat", 2)
        assert there.found and there.hits[0].node == 1 and there.hits[0].relevance > 0.9
        absent = search.answer("a car", 2)
        assert not absent.found and absent.best_relevance < 0.5 and len(absent.hits) == 2
        out = absent.to_json()
        assert out["found"] is False and out["threshold"] == 0.5 and "relevance" in out["results"][0]
        assert 'did not find "a car"' in absent.not_found_message()

    def test_ask_says_it_did_not_find_it(self) -> None:
        graph = make_map([[0, 0, 1], [3, 0, 1]], [[0, 5, 1], [3, 5, 1]], ["sofa", "cat"])
        result = disambiguate(search_of(graph), "red car")
        assert not result.found and result.groups == [] and not result.ambiguous
        assert result.to_json()["found"] is False
        assert result.not_found_message().startswith("I did not find a red car in this map")
        assert disambiguate(search_of(graph), "cat").found

    def test_scores_are_clipped_and_images_openable(self) -> None:
        graph = make_map([[0, 0, 1]], [[0, 5, 1]], ["cat"])
        hit = search_of(graph).hit(0, 1.0001)
        assert hit.score == 1.0 and hit.image == str(Path("/nowhere") / "0.png")
        relocated = MapSearch(graph, encoders={"semantic": WordEncoder()}, data_root="/data/here")
        assert relocated.hit(0, 0.5).image == str(Path("/data/here") / "0.png")


class TestNavigationStart:
    def test_start_leg_is_part_of_the_route(self) -> None:
        search = search_of(Corridor().corridor())
        nav = navigate(search, "sink", [0.0, 0.3, 1.0], 90.0)
        assert nav.start_leg_m == pytest.approx(0.3, abs=1e-6) and nav.warning is None
        assert nav.length_m == pytest.approx(nav.route.length_m + 0.3, abs=1e-6)
        out = nav.to_json()
        assert out["waypoints"][0] == {"node": None, "position": [0.0, 0.3, 1.0], "yaw_deg": 90.0}
        assert out["waypoints"][1]["node"] == nav.route.start and out["warning"] is None
        assert out["length_m"] == pytest.approx(nav.length_m) and out["start"]["leg_m"] == pytest.approx(0.3)

    def test_a_start_far_from_the_graph_is_warned_about(self) -> None:
        search = search_of(Corridor().corridor())
        nav = navigate(search, "sink", [50.0, -1.2, 1.4])
        assert nav.start_leg_m > 47 and nav.length_m == pytest.approx(nav.start_leg_m + nav.route.length_m)
        assert nav.warning and "farther than a cell" in nav.warning


class TestConfidence:
    def test_agreement_is_a_share_in_zero_one(self) -> None:
        same = np.tile(np.eye(4), (4, 1, 1))
        np.testing.assert_allclose(agreement(same, 0.45), 1.0)
        apart = same.copy()
        apart[:, 0, 3] = [0, 10, 20, 30]
        np.testing.assert_allclose(agreement(apart, 0.45), 0.25)

    def test_bundle_confidence_is_on_the_same_scale(self) -> None:
        candidates = np.tile(np.eye(4), (5, 3, 1, 1))
        candidates[:, 2, 0, 3] = 5.0
        odometry = np.tile(np.eye(4), (5, 1, 1))
        result = bundle_estimate(candidates, odometry, BundleConfig(weighting="uniform"))
        best = result.estimate
        assert 0.0 < best.confidence <= 1.0 and best.confidence == pytest.approx(2 / 3, abs=1e-6)
        assert best.raw_score == pytest.approx(10.0, abs=1e-6)
        out = best.to_json()
        assert out["raw_score_kind"] == "vote score" and "share" in out["confidence_scale"]


@pytest.fixture(scope="module")
def folder_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("first-hour")
    data = write_folder_dataset(root / "data", n=150)
    out = root / "m.epg"
    assert main(["build", str(data), "-o", str(out), "--quiet", "--semantic", "none",
                 "--localization", "color-histogram"]) == 0
    return data, out


def test_build_map_defaults_equal_the_command(folder_map: tuple[Path, Path], tmp_path: Path) -> None:
    """What the README's first hour relies on: the library call with its defaults (the dataset's
    up vector and folder name) writes the bytes `epg build` writes."""
    import hashlib

    from epg.data.detect import open_sequence
    from epg.graph.storage import load_map
    from epg.mapping import build
    from epg.mapping.builder import SequenceInput, build_map

    data, cli_map = folder_map
    graph, _ = build_map([SequenceInput(open_sequence(data))],
                         {"localization": create_encoder("color-histogram")}, progress=False)
    cli = load_map(cli_map)
    np.testing.assert_array_equal(graph.positions, cli.positions)
    np.testing.assert_array_equal(graph.poses[:, :3, :3].astype(np.float32), cli.poses[:, :3, :3])
    np.testing.assert_array_equal(graph.keys, cli.keys)
    np.testing.assert_array_equal(graph.embeddings["localization"], cli.embeddings["localization"])
    assert graph.grid == cli.grid and graph.sequences == cli.sequences
    from epg.tasks.verdict import calibrate_and_store

    py_map = build.main([data], tmp_path / "py.epg", semantic="none", localization="color-histogram",
                        progress=False, before_save=calibrate_and_store).graph
    assert len(py_map) == len(cli)
    digest = hashlib.sha256((tmp_path / "py.epg").read_bytes()).hexdigest()
    assert digest == hashlib.sha256(cli_map.read_bytes()).hexdigest()


class TestDatasetFrames:
    def test_query_and_locate_take_a_dataset_frame(self, folder_map: tuple[Path, Path],
                                                   capsys: pytest.CaptureFixture[str]) -> None:
        data, out = folder_map
        graph = load_map(out)
        frame = int(graph.frame_index[3])
        capsys.readouterr()
        assert main(["query", str(out), "--sequence", str(data), "--frame", str(frame), "-k", "2",
                     "--json"]) == 0
        result = json.loads(capsys.readouterr().out)
        assert result["results"][0]["node"] == 3 and f"frame {frame}" in result["query"]
        assert Path(result["results"][0]["image"]).is_file()
        assert main(["locate", str(out), "--sequence", str(data), "--frame", str(frame), "--truth",
                     "--json"]) == 0
        located = json.loads(capsys.readouterr().out)
        assert located["node"] == 3 and located["error_m"] < 0.5
        assert 0.0 <= located["confidence"] <= 1.0 and located["raw_score_kind"] == "cosine"

    def test_frame_mistakes_are_one_line(self, folder_map: tuple[Path, Path]) -> None:
        data, out = folder_map
        assert_one_line_error(run_cli("query", str(out), "--frame", "3"), "go together")
        assert_one_line_error(run_cli("query", str(out), "--sequence", str(data), "--frame", "9999"),
                              "out of range")
        assert_one_line_error(run_cli("locate", str(out), "--sequence", str(data)), "--frame N")


class TestMergeAdvice:
    def test_what_differs_is_named(self) -> None:
        a = {"centroids": np.zeros((2, 3)), "pca_mean": np.zeros(3), "pca_components": np.zeros((2, 3))}
        b = {"centroids": np.ones((2, 3)), "pca_mean": np.zeros(3), "pca_components": np.zeros((1, 3))}
        differ = fitted_state_differences(a, b, 2, 1)
        assert any("2 dimensions in the first map and 1" in d for d in differ)
        assert "the VLAD vocabularies differ" in differ
        assert fitted_state_differences(a, a, 2, 2) == []

    def test_merge_refusal_says_what_to_do(self) -> None:
        graph = make_map([[0, 0, 1]], [[0, 5, 1]], ["cat"])
        enc = {"name": "v", "modality": "localization", "dim": 2, "config": {"k": 1}}
        a = replace(graph, encoders={"localization": enc},
                    encoder_state={"localization": {"pca_components": np.zeros((2, 3))}})
        b = replace(graph, encoders={"localization": enc | {"dim": 1}},
                    encoder_state={"localization": {"pca_components": np.zeros((1, 3))}})
        with pytest.raises(MapFileError, match="epg fit-vocab") as info:
            check_compatible(a, b)
        assert "PCA keeps 2 dimensions" in str(info.value) and "--vocab" in str(info.value)

    def test_a_vocabulary_file_carries_the_pca(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(0)
        images = [rng.integers(0, 255, (96, 128, 3), dtype=np.uint8) for _ in range(12)]
        first = create_encoder("rootsift-vlad", clusters=4, pca_dim=5)
        first.fit_prior(images)
        first.fit_map(first.map_features(images))
        first.save_vocabulary(tmp_path / "v.safetensors")
        second = create_encoder("rootsift-vlad", clusters=4, pca_dim=5)
        second.load_vocabulary(tmp_path / "v.safetensors")
        second.fit_map(second.map_features(images[:4]))
        state_a, state_b = first.state_dict(), second.state_dict()
        assert set(state_a) == set(state_b)
        assert all(np.array_equal(state_a[k], state_b[k]) for k in state_a)


class TestReaders:
    def test_nerf_warns_and_scales(self, nerf: Path, tmp_path: Path) -> None:  # noqa: F811
        told: list[str] = []
        build_main([nerf], tmp_path / "n.epg", semantic="none", localization="color-histogram",
                   info=told.append, progress=False)
        assert any("not metres" in m and "--scale" in m for m in told)
        plain, scaled = NerfSequence(nerf), NerfSequence(nerf, scale=2.0)
        np.testing.assert_allclose(scaled.pose_table().poses[:, :3, 3],
                                   2 * plain.pose_table().poses[:, :3, 3])
        assert scaled.describe()["metric"] is True
        told.clear()
        build_main([nerf], tmp_path / "s.epg", semantic="none", localization="color-histogram",
                   info=told.append, progress=False, scale=2.0)
        assert not any("not metres" in m for m in told)
        with pytest.raises(DatasetError, match="scale"):
            NerfSequence(nerf, scale=-1.0)

    def write_quaternion_folder(self, root: Path, qw: float) -> Path:
        data = write_folder_dataset(root, n=3)
        with open(data / "poses.csv", newline="") as f:
            rows = list(csv.reader(f))
        rows[2][-4:] = ["0", "0", "0", str(qw)]
        with open(data / "poses.csv", "w", newline="") as f:
            csv.writer(f).writerows(rows)
        return data

    def test_non_unit_quaternions(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match=r"line 3 has norm 0\.5"):
            FolderSequence(self.write_quaternion_folder(tmp_path / "bad", 0.5))
        seq = FolderSequence(self.write_quaternion_folder(tmp_path / "near", 1.01))
        assert any("normalised 1 quaternions" in note for note in seq.notes)
        np.testing.assert_allclose(seq.frame(1).pose[:3, :3], np.eye(3), atol=1e-9)

    def test_opencv_says_nothing_before_our_error(self, tmp_path: Path) -> None:
        broken = tmp_path / "broken.png"
        broken.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
        code = ("import sys; from epg.data.frame import read_rgb\n"
                "import cv2; cv2.imread(sys.argv[1]); cv2.imread(sys.argv[1] + '.missing')\n"
                "try:\n read_rgb(sys.argv[1])\nexcept Exception as e:\n print(e, file=sys.stderr)")
        done = subprocess.run([sys.executable, "-c", code, str(broken)], capture_output=True, text=True,
                              timeout=60)
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"{broken}: cannot decode image"), done.stderr


class TestContactSheet:
    def test_portrait_images_keep_their_shape(self) -> None:
        portrait = np.zeros((400, 300, 3), np.uint8)
        assert tile_size([portrait, portrait]) == (180, 240)
        sheet = contact_sheet([portrait], ["a"])
        assert sheet.shape[1] == 180
        boxed = fit_into(np.zeros((100, 400, 3), np.uint8), 200, 200)
        rows = np.flatnonzero(boxed.min(axis=(1, 2)) == 0)
        assert boxed.shape == (200, 200, 3) and rows.min() == 75 and rows.max() == 124
