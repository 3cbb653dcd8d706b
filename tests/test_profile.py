"""One re-localization profile per map, read by every caller; thresholds that follow the map;
`undetermined` instead of a wrong `known` (issue 19)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from hardening import write_dataset

from epg.cli.main import main
from epg.data.detect import open_sequence
from epg.graph.epg import VERDICT_KEY
from epg.graph.storage import load_map, save_map
from epg.presets import INDOOR
from epg.serve.server import ServerThread
from epg.serve.service import MapService
from epg.tasks.locate import locate_bundle
from epg.tasks.profile import PROFILE_KEY, RelocProfile, default_method, map_profile, resolve_profile
from epg.tasks.query import MapSearch
from epg.tasks.verdict import (
    MIN_VERDICT_NODES,
    Thresholds,
    calibrate,
    calibrate_and_store,
    embedding_fingerprint,
    judge,
    map_thresholds,
    verdict_problem,
)

BUILD = ["--semantic", "none", "--localization", "color-histogram", "--quiet"]


def build(dataset: Path, out: Path, *extra: str) -> Path:
    assert main(["build", str(dataset), "-o", str(out), *BUILD, *extra]) == 0
    return out


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("walk") / "walk"
    write_dataset(root, n=600, seed=3)
    return root


@pytest.fixture(scope="module")
def walk_map(walk: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build(walk, tmp_path_factory.mktemp("maps") / "walk.epg", "--dl", "0.3")


def bundle_frames(walk: Path, start: int = 100, count: int = 6, stride: int = 5) -> list[Any]:
    sequence = open_sequence(walk)
    return [sequence.frame(i) for i in range(start, start + count * stride, stride)]


def cli_json(capsys: pytest.CaptureFixture[str], *args: str) -> Any:
    capsys.readouterr()
    assert main(list(args)) == 0
    return json.loads(capsys.readouterr().out)


class TestProfile:
    def test_build_stores_the_profile_the_thresholds_were_calibrated_under(self, walk_map: Path) -> None:
        graph = load_map(walk_map)
        stored = graph.build[PROFILE_KEY]
        assert stored == resolve_profile(graph).to_dict() == map_profile(graph).to_dict()
        assert graph.build[VERDICT_KEY]["profile"] == stored
        assert graph.build[VERDICT_KEY]["fingerprint"] == embedding_fingerprint(graph)
        assert verdict_problem(graph) is None

    def test_the_vote_sigma_follows_the_cell(self, walk_map: Path) -> None:
        graph = load_map(walk_map)
        assert resolve_profile(graph).sigma_xyz == pytest.approx(INDOOR.sigma_xyz * 0.3 / INDOOR.dl)
        graph.grid = type(graph.grid)(**{**graph.grid.__dict__, "dl": 1.0})
        assert resolve_profile(graph).sigma_xyz == pytest.approx(INDOOR.sigma_xyz / INDOOR.dl)

    def test_bundle_frames_are_a_third_of_a_second_apart(self, walk_map: Path) -> None:
        graph = load_map(walk_map)
        rate = np.diff(graph.frame_index.astype(float)).sum() / np.diff(graph.timestamps).sum()
        assert map_profile(graph).stride == max(1, round(rate / 3))

    def test_the_search_index_follows_the_profile(self, walk_map: Path) -> None:
        graph = load_map(walk_map)
        assert MapSearch(graph).index_kind == "auto"
        graph.build[PROFILE_KEY] = map_profile(graph).override(index_kind="ivf").to_dict()
        assert MapSearch(graph).index_kind == "ivf"
        assert MapSearch(graph, index_kind="exact").index_kind == "exact"

    def test_the_default_method_is_one_rule(self) -> None:
        profile = RelocProfile(sigma_xyz=0.45)
        assert default_method(profile, False, True, True)[0] == "icp"
        method, why = default_method(profile, False, True, False)
        assert method == "simple" and "scene cloud" in why
        assert default_method(profile, True, True, True)[0] == "icp-bundle"
        assert default_method(profile, True, False, True)[0] == "bundle"
        assert default_method(RelocProfile(0.45, icp_with_depth=False), False, True, True)[0] == "simple"

    def test_an_override_recalibrates_the_verdict(self, walk_map: Path, walk: Path) -> None:
        search = MapSearch(load_map(walk_map))
        frames = bundle_frames(walk)
        stored = locate_bundle(search, frames)
        assert stored.verdict is not None and stored.verdict.calibration == "stored"
        assert stored.profile == map_profile(search.graph)
        changed = locate_bundle(search, frames, weighting="uniform")
        assert changed.verdict is not None and changed.verdict.calibration == "recalibrated"
        assert changed.profile is not None and changed.profile.weighting == "uniform"
        uniform = calibrate(search.graph, map_profile(search.graph).override(weighting="uniform"))
        assert changed.verdict.threshold == uniform.bundle

    def test_a_changed_stored_profile_is_what_calibration_cli_and_api_use(
            self, walk_map: Path, walk: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        graph = load_map(walk_map)
        changed = map_profile(graph).override(weighting="uniform", candidates=3)
        graph.build[PROFILE_KEY] = changed.to_dict()
        assert verdict_problem(graph) is not None  # thresholds were calibrated under rank weighting
        calibrate_and_store(graph)
        assert graph.build[VERDICT_KEY]["profile"]["weighting"] == "uniform"
        path = save_map(graph, tmp_path / "uniform.epg")
        cli = cli_json(capsys, "locate", str(path), "--sequence", str(walk), "--frames", "100:130", "--json")
        assert cli["reloc_profile"]["weighting"] == "uniform" and cli["reloc_profile"]["candidates"] == 3
        assert cli["known_calibration"] == "stored"
        info = cli_json(capsys, "info", str(path), "--json")
        assert info["reloc_profile"]["weighting"] == "uniform" and info["verdict"]["source"] == "held-out"
        frames = bundle_frames(walk, 100, 6, 5)
        files = [("images", (f"{f.index}.png", Path(f.image_path).read_bytes(), "image/png")) for f in frames]
        poses = [f.pose.tolist() for f in frames]
        with ServerThread(MapService({"m": path}, device="cpu")) as server, \
                httpx.Client(base_url=server.url, timeout=120) as client:
            reply = client.post("/api/locate", data={"poses": json.dumps(poses)}, files=files)
        assert reply.status_code == 200, reply.text
        api = reply.json()
        assert api["reloc_profile"]["weighting"] == "uniform" and api["known_calibration"] == "stored"
        assert api["verdict"] in ("known", "unknown", "undetermined")


class TestThresholdsFollowTheMap:
    def test_compress_recalibrates_on_the_codes(self, walk_map: Path, tmp_path: Path) -> None:
        out = tmp_path / "small.epg"
        assert main(["compress", str(walk_map), "-o", str(out), "--bytes", "8", "--force", "-q"]) == 0
        graph = load_map(out)
        assert "localization" in graph.codes and "localization" not in graph.embeddings
        assert graph.build[VERDICT_KEY]["fingerprint"] == embedding_fingerprint(graph)
        assert graph.build[VERDICT_KEY]["fingerprint"] != load_map(walk_map).build[VERDICT_KEY]["fingerprint"]
        assert verdict_problem(graph) is None
        assert Thresholds.from_dict(graph.build[VERDICT_KEY]) == calibrate(graph)

    def test_merge_recalibrates_on_both_maps_held_out_frames(self, walk: Path, tmp_path: Path) -> None:
        other = tmp_path / "other"
        write_dataset(other, n=300, seed=5, shift=20.0)
        a, b = build(walk, tmp_path / "a.epg", "--dl", "0.3"), build(other, tmp_path / "b.epg", "--dl", "0.3")
        out = tmp_path / "ab.epg"
        assert main(["merge", str(a), str(b), "-o", str(out)]) == 0
        merged = load_map(out)
        verdict = merged.build[VERDICT_KEY]
        runs = {m: len(np.unique(load_map(m).extras["heldout/bundle"])) for m in (a, b)}
        assert verdict["source"] == "held-out" and verdict["samples"]["bundle"] == sum(runs.values())
        assert verdict["fingerprint"] == embedding_fingerprint(merged) and verdict_problem(merged) is None

    def test_subset_drops_the_verdict_and_verify_warns_on_stale_thresholds(
            self, walk_map: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        graph = load_map(walk_map)
        part = graph.subset(np.arange(len(graph) // 2))
        assert VERDICT_KEY not in part.build and VERDICT_KEY in graph.build
        stale = load_map(walk_map)
        stale.embeddings["localization"] = stale.embeddings["localization"][::-1].copy()
        path = save_map(stale, tmp_path / "stale.epg")
        report = cli_json(capsys, "verify", str(path), "--json")
        assert report["ok"] and report["warnings"] and "other embeddings" in report["warnings"][0]


class TestUndetermined:
    def test_a_tiny_map_says_undetermined_never_known(self, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
        root = tmp_path / "tiny"
        write_dataset(root, n=40, seed=1)
        capsys.readouterr()
        out = build(root, tmp_path / "tiny.epg")
        graph = load_map(out)
        assert len(graph) < MIN_VERDICT_NODES
        thresholds = map_thresholds(graph)
        assert thresholds.simple is None and thresholds.bundle is None
        assert "nodes" in thresholds.undetermined["bundle"]
        assert main(["build", str(root), "-o", str(tmp_path / "again.epg"), *BUILD[:-1]]) == 0
        assert "undetermined" in capsys.readouterr().err
        answer = cli_json(capsys, "locate", str(out), "--sequence", str(root), "--frames", "5:35", "--json")
        assert answer["known"] is None and answer["verdict"] == "undetermined"
        assert "nodes" in answer["verdict_reason"]
        one = cli_json(capsys, "locate", str(out), "--sequence", str(root), "--frame", "7", "--json")
        assert one["verdict"] == "undetermined"

    def test_few_dimensions_are_undetermined(self, walk_map: Path) -> None:
        graph = load_map(walk_map)
        graph.source = None  # edited in memory below: no longer the file's tensors
        graph.embeddings["localization"] = np.ascontiguousarray(graph.embeddings["localization"][:, :10])
        graph.embeddings["localization"] /= np.linalg.norm(graph.embeddings["localization"], axis=1,
                                                           keepdims=True)
        graph.extras = {k: v for k, v in graph.extras.items() if not k.startswith("heldout/")}
        assert "dimensions" in calibrate(graph).undetermined["simple"]

    def test_judge_rules(self) -> None:
        t = Thresholds(simple=0.5, bundle=0.4)
        assert judge(t, "bundle", 0.45, appearance=0.6).state == "known"
        look_alike = judge(t, "bundle", 0.35 + 0.1, appearance=0.35)
        assert look_alike.state == "unknown" and "resembles" in look_alike.reason
        assert judge(t, "bundle", 0.45, appearance=0.45).state == "undetermined"  # 0.82-1 x 0.5
        assert judge(t, "bundle", 0.3).state == "unknown"
        gap = judge(Thresholds(None, None, undetermined={"bundle": "too few"}), "bundle", 0.9)
        assert gap.state == "undetermined" and gap.reason == "too few" and gap.known is None


class TestLocateInputs:
    def test_a_depth_image_of_another_size_is_refused_on_the_cli(self, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
        import cv2

        root = tmp_path / "rgbd"
        write_dataset(root, n=60, seed=2, depth=True)
        out = build(root, tmp_path / "rgbd.epg", "--scene-cloud")
        tiny = tmp_path / "tiny.png"
        cv2.imwrite(str(tiny), np.full((1, 1), 1000, np.uint16))
        image = next((root / "images").iterdir())
        capsys.readouterr()
        assert main(["locate", str(out), "--image", str(image), "--depth", str(tiny)]) == 2
        err = capsys.readouterr().err.strip()
        assert "does not go with the colour image" in err and len(err.splitlines()) == 1
        depth = next((root / "depth").iterdir())
        answer = cli_json(capsys, "locate", str(out), "--image", str(image), "--depth", str(depth), "--json")
        assert answer["method"] == "icp"
