"""`epg eval reloc`, `epg locate` and protocols, end to end on a generated world."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from epg.cli.main import main
from epg.data.folder import FolderSequence
from epg.errors import DatasetError, EpgError
from epg.eval.protocol import Protocol, builtin_protocol_data, builtin_protocols, open_scenes
from epg.eval.recall import wilson_interval, within
from epg.eval.reloc import (
    EvalOptions,
    QueryRow,
    VerdictShares,
    evaluate,
    method_result,
    precision_by_confidence,
    prepare,
    select_queries,
    verdict_table,
)
from epg.geometry.poses import translation
from epg.tasks.verdict import STATES


class TestProtocols:
    def test_builtin_protocols_load(self) -> None:
        assert {"7scenes-redkitchen", "scannet-16", "kitti-6", "world"} <= set(builtin_protocols())
        scannet = Protocol.load("scannet-16")
        assert len(scannet.map) == len(scannet.queries) == 16
        assert scannet.queries[0]["scene"] == "scene0588_01"
        assert scannet.queries[0]["map_scene"] == "scene0588_00"
        kitti = Protocol.load("kitti-6")
        assert len(kitti.queries) == 6 and len(kitti.map) == 5  # seq00[0:1234] is shared
        assert kitti.thresholds.coarse_m == 15 and kitti.bundle.sigma_xyz == 2.2
        offsets = [tuple(m["offset"]) for m in scannet.map]
        assert len(set(offsets)) == 16

    def test_missing_datasets_are_listed(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match="needs 32 dataset folders that are missing") as err:
            open_scenes(Protocol.load("scannet-16"), tmp_path)
        assert "scene0588_00" in str(err.value)

    def test_unknown_protocol(self) -> None:
        with pytest.raises(EpgError, match="unknown protocol 'nope'"):
            Protocol.load("nope")

    def test_bad_query_filter_is_refused(self, tmp_path: Path) -> None:
        raw = builtin_protocol_data("world")
        path = tmp_path / "p.json"
        path.write_text(json.dumps({**raw, "query_filter": "nearby"}))
        with pytest.raises(EpgError, match="query_filter must be one of pose, position"):
            Protocol.load(path)

    def test_cross_sequence_pairs_without_alignment_are_skipped(self, tmp_path: Path) -> None:
        protocol = Protocol.load("kitti-6")
        assert [q["needs_alignment"] for q in protocol.queries] == [False] * 4 + [True] * 2


class TestConfidence:
    def test_precision_by_confidence(self) -> None:
        stats = precision_by_confidence(np.array([0.9, 0.8, 0.1, 0.2]), np.array([True, True, False, True]))
        assert stats["precision_at_50pct"] == 100.0 and stats["precision_at_100pct"] == 75.0
        assert 0 < stats["average_precision"] <= 100


class TestRelocOnAWorld:
    def test_eval_runs_every_method_and_writes_outputs(self, small_world: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
        out_csv = tmp_path / "q.csv"
        assert main(["eval", "reloc", "--protocol", "world", "--root", str(small_world),
                     "--localization", "color-histogram", "--json", "--csv", str(out_csv), "--quiet",
                     "--pr-curve", str(tmp_path / "pr.png")]) == 0
        assert (tmp_path / "pr.png").read_bytes()[:4] == b"\x89PNG"
        report = json.loads(capsys.readouterr().out)
        assert report["protocol"] == "world" and report["queries"] >= 5
        names = [m["method"] for m in report["methods"]]
        assert names == ["anyloc", "anyloc-pca", "simple", "bundle", "icp", "icp-bundle", "chance"]
        for m in report["methods"]:
            for key in ("coarse_r1", "coarse_r5", "fine_r1", "fine_r5", "descriptors", "bytes",
                        "seconds_per_query"):
                assert key in m
            assert 0 <= m["coarse_r1"] <= m["coarse_r5"] <= 100
            assert m["fine_r1"] <= m["coarse_r1"]
        by = {m["method"]: m for m in report["methods"]}
        assert by["anyloc"]["descriptors"] > 5 * by["simple"]["descriptors"]
        assert by["icp"]["bytes"] > by["simple"]["bytes"]  # the scene cloud counts
        assert by["simple"]["coarse_r1"] > by["chance"]["coarse_r1"]
        rows = list(csv.DictReader(out_csv.open()))
        assert len(rows) == report["queries"] * 6
        assert {"query", "method", "error_m", "coarse@1", "confidence"} <= set(rows[0])

    def test_icp_refines_estimates(self, small_world: Path) -> None:
        options = EvalOptions(localization="color-histogram", methods=("simple", "icp"),
                              data_root=small_world)
        report = evaluate(Protocol.load("world"), options, progress=False)
        rows = {(r.query, r.method): r for r in report.rows}
        pairs = [(rows[(q, "simple")].error_m, rows[(q, "icp")].error_m)
                 for q in {r.query for r in report.rows}]
        improved = [s - i for s, i in pairs if s < 0.8]
        assert np.median(improved) > 0  # ICP moves near-enough guesses closer


class TestQueryFilter:
    def test_pose_filter_keeps_only_queries_the_map_can_answer(self, small_world: Path) -> None:
        protocol = Protocol.load("world")
        options = EvalOptions(localization="color-histogram", methods=("simple",), data_root=small_world)
        ctx = prepare(protocol, options, progress=False)
        t, nodes = protocol.thresholds, ctx.graph.poses

        def answerable(queries: list[tuple[int, int]]) -> list[bool]:
            return [bool(within(nodes, ctx.query_scenes[s].table.poses[r], t.coarse_m, t.angle_deg).any())
                    for s, r in queries]

        assert all(answerable(ctx.queries))
        by_position = select_queries(replace(protocol, query_filter="position"), ctx.query_scenes,
                                     ctx.graph, None)
        assert not all(answerable(by_position))  # the walks face different ways in places


class TestLocate:
    def test_image_sequence_and_icp(self, small_world: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture) -> None:
        out = tmp_path / "m.epg"
        assert main(["build", str(small_world / "walk1"), "-o", str(out), "--quiet",
                     "--scene-cloud", "--semantic", "none", "--localization", "color-histogram"]) == 0
        capsys.readouterr()
        walk = small_world / "walk1"
        image, depth = walk / "images" / "000120.jpg", walk / "depth" / "000120.png"
        assert main(["locate", str(out), "--image", str(image), "--json"]) == 0
        simple = json.loads(capsys.readouterr().out)
        assert simple["method"] == "simple" and len(simple["position"]) == 3
        assert main(["locate", str(out), "--image", str(image), "--depth", str(depth), "--json"]) == 0
        icp = json.loads(capsys.readouterr().out)
        assert icp["method"] == "icp"
        for method in ("bundle", "icp-bundle"):
            assert main(["locate", str(out), "--sequence", str(walk), "--frames", "110:125", "--stride", "1",
                         "--method", method, "--truth", "--json"]) == 0
            result = json.loads(capsys.readouterr().out)
            assert result["method"] == method and result["frame"] == "images/000117.jpg"
            assert "error_m" in result and np.isfinite(result["confidence"])

    def test_locate_mistakes(self, small_world: Path, tmp_path: Path) -> None:
        out = tmp_path / "m.epg"
        assert main(["build", str(small_world / "walk1"), "-o", str(out), "--quiet", "--semantic", "none",
                     "--localization", "color-histogram"]) == 0
        image = small_world / "walk1" / "images" / "000010.jpg"
        depth = small_world / "walk1" / "depth" / "000010.png"
        assert main(["locate", str(out)]) == 2
        assert main(["locate", str(out), "--image", str(image), "--method", "bundle"]) == 2
        no_cloud = ["locate", str(out), "--image", str(image), "--depth", str(depth), "--method", "icp"]
        assert main(no_cloud) == 2

    def test_depth_without_a_cloud_falls_back_to_simple_with_a_note(self, small_world: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
        out = tmp_path / "m.epg"
        assert main(["build", str(small_world / "walk1"), "-o", str(out), "--quiet", "--semantic", "none",
                     "--localization", "color-histogram"]) == 0
        image = small_world / "walk1" / "images" / "000010.jpg"
        depth = small_world / "walk1" / "depth" / "000010.png"
        capsys.readouterr()
        assert main(["locate", str(out), "--image", str(image), "--depth", str(depth), "--json"]) == 0
        answer = json.loads(capsys.readouterr().out)
        assert answer["method"] == "simple" and "no scene cloud" in answer["method_note"]


ScanNetPairs = tuple[Path, Path, np.ndarray]


@pytest.fixture(scope="module")
def scannet_pairs(small_world: Path, second_world: Path,
                  tmp_path_factory: pytest.TempPathFactory) -> ScanNetPairs:
    """Two ScanNet-layout scene pairs from two generated worlds (the rescans moved by a known
    yaw and shift, as real rescans have their own frames) and a 2-pair scannet-16 protocol."""
    from layouts import write_scannet_scene
    from scipy.spatial.transform import Rotation

    root = tmp_path_factory.mktemp("scannet")
    second = second_world
    moved = np.eye(4)
    moved[:3, :3] = Rotation.from_euler("z", 97, degrees=True).as_matrix()
    moved[:3, 3] = [1.5, -2.0, 0.0]
    protocol = builtin_protocol_data("scannet-16")
    protocol["name"] = "scannet-2"
    protocol["map"], protocol["queries"] = [], []
    for k, (scene, world) in enumerate((("scene0000", small_world), ("scene0001", second))):
        write_scannet_scene(world / "walk1", root / "scans" / f"{scene}_00")
        write_scannet_scene(world / "walk2", root / "scans" / f"{scene}_01", moved)
        protocol["map"].append({"scene": f"{scene}_00", "path": f"scans/{scene}_00", "format": "scannet",
                                "frames": None, "offset": [50.0 * k, 0.0, 0.0]})
        protocol["queries"].append({"scene": f"{scene}_01", "path": f"scans/{scene}_01", "format": "scannet",
                                    "frames": None, "map_scene": f"{scene}_00"})
    path = root / "scannet-2.json"
    path.write_text(json.dumps(protocol))
    return root, path, moved


class TestScanNetProtocol:
    def test_rescans_are_aligned_to_their_map_scene(self, scannet_pairs: ScanNetPairs) -> None:
        root, path, moved = scannet_pairs
        maps, queries, notes = open_scenes(Protocol.load(path), root)
        assert [m.world[0, 3] for m in maps] == [0.0, 50.0]
        for m, q in zip(maps, queries, strict=True):
            expected = m.world @ np.linalg.inv(moved)
            assert np.abs(q.world[:3, 3] - expected[:3, 3]).max() < 0.05
            assert np.degrees(np.arccos(np.clip((np.trace(q.world[:3, :3].T @ expected[:3, :3]) - 1) / 2,
                                                -1, 1))) < 1.0
        assert len(notes) == 2 and "aligned to scene0000_00 by ICP" in notes[0]

    def test_eval_reloc_on_the_combined_map(self, scannet_pairs: ScanNetPairs,
                                            capsys: pytest.CaptureFixture) -> None:
        root, path, _ = scannet_pairs
        assert main(["eval", "reloc", "--protocol", str(path), "--root", str(root), "--localization",
                     "color-histogram", "--methods", "simple,bundle,icp-bundle", "--json", "--quiet"]) == 0
        report = json.loads(capsys.readouterr().out)
        by = {m["method"]: m for m in report["methods"]}
        assert report["map"]["nodes"] > 0 and report["queries"] > 10
        assert by["icp-bundle"]["fine_r1"] > by["chance"]["fine_r1"] + 30
        assert by["icp-bundle"]["coarse_r1"] >= by["simple"]["coarse_r1"]


KittiRoot = tuple[Path, Path, dict]


@pytest.fixture(scope="module")
def kitti_root(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> KittiRoot:
    """KITTI layout: sequence 00 = walk1 then walk2 (a pair split inside one sequence, like
    pairs 1-4) and 01 = walk2 alone in its own frame (a cross-sequence pair, like 5-6), with
    the 01 -> 00 world transform a GPS alignment would give; a 2-pair kitti-6 protocol."""
    from layouts import write_kitti_sequence

    root = tmp_path_factory.mktemp("kitti")
    first00 = write_kitti_sequence([small_world / "walk1", small_world / "walk2"], root, "00")
    first01 = write_kitti_sequence([small_world / "walk2"], root, "01")
    n = len(FolderSequence(small_world / "walk1").pose_table().poses)
    protocol = builtin_protocol_data("kitti-6")
    protocol.update(name="kitti-2", thresholds={"coarse_m": 0.8, "fine_m": 0.3, "angle_deg": 30.0},
                    thin={"min_distance_m": 0.3, "min_angle_deg": 20.0},
                    grid={"dl": 0.4, "dtheta_deg": 30.0, "dphi_deg": 30.0})
    protocol["bundle"].update(sigma_xyz=0.45, stride=10)
    protocol["map"] = [{"scene": f"seq00[0:{n}]", "path": "sequences/00", "format": "kitti",
                        "frames": [0, n], "offset": [100.0, 0.0, 0.0], "sequence": "00"}]
    protocol["queries"] = [
        {"scene": f"seq00[{n}:]", "path": "sequences/00", "format": "kitti", "frames": [n, 2 * n],
         "map_scene": f"seq00[0:{n}]", "sequence": "00", "needs_alignment": False},
        {"scene": "seq01", "path": "sequences/01", "format": "kitti", "frames": None,
         "map_scene": f"seq00[0:{n}]", "sequence": "01", "needs_alignment": True}]
    path = root / "kitti-2.json"
    path.write_text(json.dumps(protocol))
    world00 = translation([100.0, 0.0, 0.0])
    alignment = {"01": (world00 @ np.linalg.inv(first00) @ first01).tolist()}
    return root, path, alignment


class TestKittiProtocol:
    def _run(self, root: Path, protocol: Path, extra: list[str], capsys: pytest.CaptureFixture) -> dict:
        assert main(["eval", "reloc", "--protocol", str(protocol), "--root", str(root), "--localization",
                     "color-histogram", "--json", "--quiet", *extra]) == 0
        return json.loads(capsys.readouterr().out)

    def test_cross_sequence_pair_waits_for_an_alignment(self, kitti_root: KittiRoot, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
        root, protocol, alignment = kitti_root
        alone = self._run(root, protocol, [], capsys)
        assert any("seq01: skipped, needs a world alignment" in n for n in alone["notes"])
        assert any("icp methods skipped" in n for n in alone["notes"])
        assert [m["method"] for m in alone["methods"]] == ["anyloc", "anyloc-pca", "simple", "bundle",
                                                           "chance"]
        file = tmp_path / "gps.json"
        file.write_text(json.dumps(alignment))
        both = self._run(root, protocol, ["--alignment", str(file)], capsys)
        assert not any("seq01" in n for n in both["notes"])
        # seq01 replays the query half of seq00: aligned, it adds the same queries again
        assert both["queries"] == 2 * alone["queries"] > 10
        by_alone = {m["method"]: m for m in alone["methods"]}
        by_both = {m["method"]: m for m in both["methods"]}
        for method in ("simple", "anyloc"):
            assert by_both[method]["coarse_r1"] == pytest.approx(by_alone[method]["coarse_r1"], abs=1e-6)
        assert by_both["simple"]["coarse_r1"] > by_both["chance"]["coarse_r1"] + 20


class TestMergedMapKeepsItsCloud:
    def test_merged_map_still_does_icp_bundle(self, small_world: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
        from epg.graph.scene import graph_scene_cloud
        from epg.graph.storage import load_map

        walk = small_world / "walk1"
        a, b, merged = tmp_path / "a.epg", tmp_path / "b.epg", tmp_path / "ab.epg"
        for out, frames in ((a, "0:200"), (b, "200:400")):
            assert main(["build", str(walk), "-o", str(out), "--quiet", "--frames", frames,
                         "--scene-cloud", "--semantic", "none", "--localization", "color-histogram"]) == 0
        assert main(["index", str(a), "--kind", "exact"]) == 0
        capsys.readouterr()
        assert main(["merge", str(a), str(b), "-o", str(merged)]) == 0
        assert "rebuilding" in capsys.readouterr().err
        graph = load_map(merged)
        cloud, cloud_a = graph_scene_cloud(graph), graph_scene_cloud(load_map(a))
        assert cloud is not None and cloud_a is not None and len(cloud) >= len(cloud_a)
        assert "index/localization" in graph.extras
        assert main(["locate", str(merged), "--sequence", str(walk), "--frames", "110:125",
                     "--method", "icp-bundle", "--truth", "--json"]) == 0
        result = json.loads(capsys.readouterr().out)
        assert result["method"] == "icp-bundle" and result["error_m"] < 0.3
        assert main(["merge", str(a), str(b), "-o", str(merged), "--offset", "100,0,0"]) == 0
        shifted = graph_scene_cloud(load_map(merged))
        assert shifted is not None and shifted.points[:, 0].max() > 90 > cloud_a.points[:, 0].max()


class TestVerdictShares:
    """Known, unknown and undetermined are each a share of all queries (issue 36)."""

    def rows(self, states: list[str]) -> list[QueryRow]:
        return [QueryRow(f"q:{i}", "bundle", [0.0, 0.0, 0.0], 0.1, 1.0,
                         {"coarse@1": True, "coarse@5": True, "fine@1": True, "fine@5": True}, 0.5, state)
                for i, state in enumerate(states)]

    def test_undetermined_queries_stay_in_the_denominator(self) -> None:
        states = ["known"] * 5 + ["undetermined"] * 2 + ["unknown"]
        result = method_result("bundle", self.rows(states), 10, 100, 0.1)
        shares = result.verdicts
        assert shares is not None and shares.queries == 8
        assert shares.known.count == 5 and shares.known.rate == pytest.approx(62.5)
        assert shares.undetermined.rate == pytest.approx(25.0) and shares.unknown.rate == pytest.approx(12.5)
        assert shares.known.ci == wilson_interval(5, 8)
        assert sum(shares.share(s).rate for s in STATES) == pytest.approx(100.0)
        assert shares.text("known") == "62.5 [30.6, 86.3] (5/8)"

    def test_methods_without_a_verdict_have_no_shares(self) -> None:
        rows = self.rows(["known"])
        rows[0].verdict = None
        assert method_result("anyloc", rows, 1, 1, 0.0).verdicts is None
        assert VerdictShares.of([]) is None
        with pytest.raises(ValueError, match="unknown verdict state"):
            VerdictShares.of(["maybe"])

    def test_the_table_prints_three_shares_for_real_and_foreign_queries(self) -> None:
        real = VerdictShares.of(["known", "undetermined"])
        foreign = VerdictShares.of(["unknown"] * 3 + ["undetermined"])
        lines = verdict_table([("bundle", real, foreign), ("anyloc", None, None)])
        assert lines[-1] == ("| bundle | 50.0 [9.5, 90.5] (1/2) | 0.0 [0.0, 65.8] (0/2) "
                             "| 50.0 [9.5, 90.5] (1/2) | 0.0 [0.0, 49.0] (0/4) "
                             "| 75.0 [30.1, 95.4] (3/4) | 25.0 [4.6, 69.9] (1/4) |")
        assert not any(line.startswith("| anyloc") for line in lines)
        assert verdict_table([("anyloc", None, None)]) == []
