"""Known or unknown: a map calls bundles from its own place known and rejects bundles from a
place it never saw (another generated world)."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from epg.cli.main import main
from epg.data.detect import open_sequence
from epg.eval.protocol import builtin_protocol_data
from epg.eval.recall import covered_by_map
from epg.graph.codec import CodecSpec
from epg.graph.compress import compress_graph
from epg.graph.epg import HELD_OUT_BUNDLE, HELD_OUT_PREFIX, StoredPoses
from epg.graph.storage import load_map
from epg.tasks import verdict
from epg.tasks.index import SCAN_QUERY_BLOCK, SCAN_TILE, EmbeddingIndex, exact_scan
from epg.tasks.profile import map_profile
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import BundleConfig, PoseEstimate, bundle_relocalize
from epg.tasks.verdict import (
    APPEARANCE_UNDETERMINED_SHARE,
    CONSISTENCY_SHARE,
    METHOD_STATISTIC,
    STATES,
    VERDICT_KEY,
    Thresholds,
    assess,
    calibrate,
    held_out_frames,
    held_out_search,
    judge,
    map_thresholds,
    statistic_of,
    verdict_rule,
)

STRIDE, K_B = 10, 15


def bundle_verdicts(graph_path: Path, walk: Path, covered_only: bool, every: int = 40) -> list[bool | None]:
    """The map's verdict on bundles of `walk` (15 frames, every 10th) starting every `every`
    frames: known, unknown, or None (undetermined)."""
    graph = load_map(graph_path)
    search = MapSearch(graph)
    table = open_sequence(walk).pose_table()
    encoder = search.encoder("localization")
    span = (K_B - 1) * STRIDE + 1
    verdicts = []
    for start in range(0, len(table) - span, every):
        rows = np.arange(start, start + span, STRIDE)
        middle = rows[len(rows) // 2]
        if covered_only and not covered_by_map(table.poses[middle][None], graph.poses, 0.8, 30.0)[0]:
            continue
        sequence = open_sequence(walk)
        images = [sequence.frame(int(table.indices[r])).image() for r in rows]
        result = bundle_relocalize(search, encoder.encode(images), table.poses[rows],
                                   BundleConfig(k_b=K_B), middle=len(rows) // 2)
        verdict = assess(graph, result.estimate)
        assert verdict.threshold is not None
        verdicts.append(verdict.known)
    return verdicts


@pytest.fixture(scope="module")
def world_map(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("verdict") / "m.epg"
    assert main(["build", str(small_world / "walk1"), "-o", str(out), "-q", "--semantic", "none",
                 "--localization", "effnet-vlad"]) == 0
    return out


class TestVerdict:
    def test_thresholds_are_stored_with_the_map(self, world_map: Path) -> None:
        graph = load_map(world_map)
        stored = Thresholds.from_dict(graph.build[VERDICT_KEY])
        assert stored.simple is not None and stored.bundle is not None
        assert stored.source == "held-out"
        assert stored.samples["simple"] == graph.build["stats"]["frames_encoded_held_out"] >= 10
        assert stored.samples["bundle"] == len(np.unique(graph.extras[HELD_OUT_BUNDLE])) >= 2
        assert map_thresholds(graph) == stored
        graph.build.pop(VERDICT_KEY)
        assert map_thresholds(graph) == calibrate(graph)  # maps without one are calibrated on demand

    def test_a_map_rejects_bundles_from_another_world(self, world_map: Path, small_world: Path,
                                                      second_world: Path) -> None:
        foreign = bundle_verdicts(world_map, second_world / "walk2", covered_only=False)
        own = bundle_verdicts(world_map, small_world / "walk2", covered_only=True, every=10)
        assert len(foreign) >= 5 and len(own) >= 3
        assert np.mean([k is False for k in foreign]) >= 0.7, foreign
        assert not any(k is True for k in foreign), foreign
        said = [k for k in own if k is not None]
        assert len(said) >= 3 and np.mean(said) >= 0.6, own

    def test_a_map_without_held_out_frames_falls_back_to_leave_one_out(self, world_map: Path) -> None:
        graph = load_map(world_map)
        held = calibrate(graph)
        graph.extras = {k: v for k, v in graph.extras.items() if not k.startswith(HELD_OUT_PREFIX)}
        loo = calibrate(graph)
        assert loo.source == "leave-one-out" and loo.samples["simple"] == len(graph)
        assert loo.simple is not None and held.simple is not None and loo.simple < held.simple

    def test_locate_prints_the_verdict(self, world_map: Path, small_world: Path,
                                       capsys: pytest.CaptureFixture) -> None:
        capsys.readouterr()
        assert main(["locate", str(world_map), "--sequence", str(small_world / "walk1"), "--frames",
                     "100:250", "--stride", "10", "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["known"] is True and out["known_threshold"] > 0
        assert out["known_statistic"] >= out["known_threshold"]

    def test_the_statistic_is_the_cosine_of_an_image_and_the_support_of_a_bundle(self) -> None:
        pose = np.eye(4)
        image = PoseEstimate(pose, confidence=0.2, method="icp", raw_score=0.83)
        bundle = PoseEstimate(pose, confidence=0.61, method="bundle", raw_score=27.5)
        assert statistic_of(image) == pytest.approx(0.83) and statistic_of(bundle) == pytest.approx(0.61)

    def test_judge_rules(self) -> None:
        thresholds = Thresholds(simple=0.5, bundle=0.4)
        assert judge(thresholds, "simple", 0.6).known and not judge(thresholds, "icp", 0.4).known
        assert judge(thresholds, "bundle", 0.45).known and not judge(thresholds, "icp-bundle", 0.35).known
        assert judge(Thresholds(None, None), "bundle", 0.9).known is None
        with pytest.raises(ValueError):
            judge(thresholds, "anyloc", 1.0)

    def test_a_bundle_that_looks_partly_like_the_map_is_undetermined(self) -> None:
        thresholds = Thresholds(simple=0.5, bundle=0.4, appearance=0.7)
        floor = APPEARANCE_UNDETERMINED_SHARE * 0.7
        assert judge(thresholds, "bundle", 0.45, appearance=0.75).known is True
        between = judge(thresholds, "bundle", 0.45, appearance=(floor + 0.7) / 2)
        assert between.known is None and between.state == "undetermined"
        assert f"{floor:.3f}" in between.reason and "another route" in between.reason
        below = judge(thresholds, "bundle", 0.45, appearance=floor - 0.01)
        assert below.known is False and "resembles the map" in below.reason
        assert judge(thresholds, "bundle", 0.3, appearance=0.75).known is False  # votes decide first


RULE_NUMBER = r"(\d+\.\d+)"


def rule_numbers(rule: str) -> dict[str, float]:
    """The numbers `known_rule` states: the statistic's threshold and, for a bundle, the
    appearance threshold and the floor of its undetermined band."""
    found = {"threshold": re.search(rf"(?:top cosine|bundle support) >= {RULE_NUMBER}", rule),
             "appearance": re.search(rf"median top cosine >= {RULE_NUMBER}", rule),
             "floor": re.search(rf"median is >= {RULE_NUMBER}", rule),
             "consistency": re.search(rf"where the estimate puts them >= {RULE_NUMBER}", rule)}
    return {k: float(m.group(1)) for k, m in found.items() if m is not None}


def state_by_rule(numbers: dict[str, float], value: float, appearance: float | None,
                  consistency: float | None = None) -> str:
    """What the rule's text says the verdict is, from its stated numbers alone."""
    if value < numbers["threshold"]:
        return "unknown"
    if "consistency" in numbers and consistency is not None:
        return "known" if consistency >= numbers["consistency"] else "unknown"
    if "appearance" not in numbers or appearance is None or appearance >= numbers["appearance"]:
        return "known"
    return "undetermined" if appearance >= numbers["floor"] else "unknown"


class TestKnownRule:
    """`known_rule` states the numbers and comparisons `judge` decides by (issue 37, item 1)."""

    HELD_OUT = Thresholds(simple=0.511, bundle=0.3, appearance=0.657, source="held-out")

    def test_a_bundle_rule_names_the_appearance_threshold_not_the_image_one(self) -> None:
        rule = verdict_rule(self.HELD_OUT, "bundle")
        numbers = rule_numbers(rule.text())
        assert numbers == pytest.approx({"threshold": 0.3, "appearance": 0.657,
                                         "floor": APPEARANCE_UNDETERMINED_SHARE * 0.657,
                                         "consistency": CONSISTENCY_SHARE * 0.511}, abs=5e-5)
        assert "0.511" not in rule.text() and "appearance threshold" in rule.text()

    @pytest.mark.parametrize(("support", "appearance", "state"), [
        (0.45, 0.70, "known"), (0.45, 0.60, "undetermined"), (0.45, 0.52, "unknown"),
        (0.20, 0.70, "unknown"), (0.45, None, "known")])
    def test_the_verdict_is_what_its_rule_says(self, support: float, appearance: float | None,
                                               state: str) -> None:
        verdict = judge(self.HELD_OUT, "bundle", support, appearance)
        assert verdict.state == state
        stated = verdict.to_json()["known_rule"]
        assert stated == verdict_rule(self.HELD_OUT, "bundle").text()
        assert state_by_rule(rule_numbers(stated), support, appearance) == state

    @pytest.mark.parametrize(("support", "consistency", "state"), [
        (0.45, 0.49, "known"), (0.45, 0.48, "unknown"), (0.20, 0.90, "unknown")])
    def test_a_bundle_whose_frames_match_where_it_puts_them_is_known(
            self, support: float, consistency: float, state: str) -> None:
        verdict = judge(self.HELD_OUT, "bundle", support, 0.60, consistency)  # 0.60: undetermined band
        assert verdict.state == state
        assert state_by_rule(rule_numbers(verdict.rule), support, 0.60, consistency) == state
        if state == "unknown" and support >= 0.3:
            assert "where the estimate puts them" in verdict.reason and f"{consistency:.3f}" in verdict.reason

    def test_decisions_and_rule_agree_over_a_grid(self) -> None:
        for thresholds in (self.HELD_OUT, Thresholds(simple=0.62, bundle=0.25)):  # + leave-one-out
            for method in ("simple", "bundle", "icp", "icp-bundle"):
                numbers = rule_numbers(verdict_rule(thresholds, method).text())
                for value in np.linspace(0.0, 1.0, 41):
                    for appearance in (None, *np.linspace(0.3, 0.9, 25)):
                        for consistency in (None, float(appearance or 0.5) - 0.1):
                            verdict = judge(thresholds, method, float(value), appearance, consistency)
                            bundle = METHOD_STATISTIC[method] == "bundle"
                            shown = (appearance, consistency) if bundle else (None, None)
                            assert verdict.state == state_by_rule(numbers, float(value), *shown), \
                                (method, value, appearance, consistency, verdict.rule)

    def test_leave_one_out_bundles_are_held_to_the_image_threshold(self) -> None:
        rule = verdict_rule(Thresholds(simple=0.62, bundle=0.25), "bundle").text()
        assert rule_numbers(rule)["appearance"] == pytest.approx(0.62)
        assert "image threshold" in rule and "leave-one-out" in rule

    def test_an_undetermined_map_says_why_in_its_rule(self) -> None:
        thresholds = Thresholds(None, None, undetermined={"bundle": "the map has 12 nodes"})
        verdict = judge(thresholds, "bundle", 0.9, 0.9)
        assert verdict.state == "undetermined" and "the map has 12 nodes" in verdict.to_json()["known_rule"]
        assert not rule_numbers(verdict.rule)

    def test_locate_and_query_state_the_map_s_thresholds(self, world_map: Path, small_world: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
        stored = Thresholds.from_dict(load_map(world_map).build[VERDICT_KEY])
        assert stored.appearance is not None and stored.simple is not None
        capsys.readouterr()
        assert main(["locate", str(world_map), "--sequence", str(small_world / "walk2"), "--frames",
                     "100:250", "--stride", "10", "--method", "bundle", "--json"]) == 0
        bundle = json.loads(capsys.readouterr().out)
        assert rule_numbers(bundle["known_rule"]) == pytest.approx(
            {"threshold": stored.bundle, "appearance": stored.appearance,
             "floor": APPEARANCE_UNDETERMINED_SHARE * stored.appearance,
             "consistency": CONSISTENCY_SHARE * stored.simple}, abs=5e-5)
        image = small_world / "walk2" / "images" / "000175.jpg"
        assert main(["query", str(world_map), "--image", str(image), "--json"]) == 0
        query = json.loads(capsys.readouterr().out)
        assert rule_numbers(query["known_rule"]) == pytest.approx({"threshold": stored.simple}, abs=5e-5)
        assert query["verdict"] == state_by_rule(rule_numbers(query["known_rule"]),
                                                 query["known_statistic"], None)
        assert main(["info", str(world_map), "--json"]) == 0  # epg info shows the appearance one too
        info = json.loads(capsys.readouterr().out)
        assert info["verdict"]["appearance"] == pytest.approx(stored.appearance)


class TestEvalVerdictsAreLocateVerdicts:
    """`epg eval reloc` counts each query's verdict as `epg locate` gives it on the same map and
    bundle, and its three shares cover all queries (issue 36)."""

    def test_eval_csv_verdicts_equal_locate_and_shares_sum_to_100(
            self, small_world: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        protocol = builtin_protocol_data("world")
        protocol["thin"] = {"min_distance_m": 0.1, "min_angle_deg": 10.0}  # more queries, same rule
        (tmp_path / "p.json").write_text(json.dumps(protocol))
        out_map, out_csv = tmp_path / "eval.epg", tmp_path / "q.csv"
        capsys.readouterr()
        assert main(["eval", "reloc", "--protocol", str(tmp_path / "p.json"), "--root", str(small_world),
                     "--localization", "effnet-vlad", "--methods", "simple,bundle", "--json", "--quiet",
                     "--csv", str(out_csv), "--save-map", str(out_map),
                     "--report", str(tmp_path / "r.html")]) == 0
        report = json.loads(capsys.readouterr().out)
        page = (tmp_path / "r.html").read_text()
        headers = ("known", "unknown", "undetermined", "foreign: undetermined")
        assert all(f"<th>{h}</th>" in page for h in headers)
        for method in report["methods"][:2]:
            shares = method["verdicts"]
            assert sum(shares[s]["count"] for s in STATES) == shares["queries"] == report["queries"]
            assert sum(shares[s]["rate"] for s in STATES) == pytest.approx(100.0)
        rows = {(r["query"], r["method"]): r for r in csv.DictReader(out_csv.open())}
        span, n = (K_B - 1) * STRIDE, len(open_sequence(small_world / "walk2").pose_table())
        centred = sorted({int(q.split(":")[1]) for q, _ in rows
                          if span // 2 <= int(q.split(":")[1]) < n - span // 2})  # locate's middle frame
        assert len(centred) >= 4, centred
        for frame in centred:
            start = frame - span // 2
            assert main(["locate", str(out_map), "--sequence", str(small_world / "walk2"), "--frames",
                         f"{start}:{start + 150}", "--stride", str(STRIDE), "--method", "bundle", "--truth",
                         "--json"]) == 0
            located = json.loads(capsys.readouterr().out)
            row = rows[(f"walk2:{frame}", "bundle")]
            assert located["frame"] == f"images/{frame:06d}.jpg"
            assert located["known_calibration"] == "stored"
            assert located["verdict"] == row["verdict"], (frame, located, row)
            assert located["known_statistic"] == pytest.approx(float(row["confidence"]), rel=1e-3)
            assert located["error_m"] == pytest.approx(float(row["error_m"]), abs=1e-3)
            image = small_world / "walk2" / "images" / f"{frame:06d}.jpg"
            assert main(["locate", str(out_map), "--image", str(image), "--json"]) == 0
            simple = json.loads(capsys.readouterr().out)
            assert simple["verdict"] == rows[(f"walk2:{frame}", "simple")]["verdict"]
        assert {r["verdict"] for r in rows.values()} <= set(STATES)


def unit_rows(n: int, d: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)).astype(np.float32)
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float16)


class TestExactScan:
    """`exact_scan`: a chunked exact search, FAISS's exact answer without a float32 copy of the
    rows, and the same bits whatever the chunking (issue 33)."""

    def test_equals_an_exact_index_ties_included(self) -> None:
        x = unit_rows(5000, 64)
        x[100:104] = x[7]
        x[4000:4003] = x[7]  # 8 nodes tie for the top of query 0
        queries = np.concatenate([x[[7, 8]].astype(np.float32), unit_rows(300, 64, 1).astype(np.float32)])
        whole = EmbeddingIndex(x, "exact").search(queries, 20)
        found = exact_scan((x[a:a + 1500] for a in range(0, len(x), 1500)), queries, 20)
        assert np.array_equal(found.ids, whole.ids)
        np.testing.assert_allclose(found.scores, whole.scores, atol=1e-5)

    def test_the_same_bits_whatever_the_chunking(self) -> None:
        x = unit_rows(3 * SCAN_TILE + 77, 32)
        queries = unit_rows(SCAN_QUERY_BLOCK + 5, 32, 2)
        ref = exact_scan([x], queries, 9)
        for rows in (1, 100, SCAN_TILE, 2 * SCAN_TILE + 1):
            got = exact_scan((x[a:a + rows] for a in range(0, len(x), rows)), queries, 9)
            assert np.array_equal(got.scores, ref.scores) and np.array_equal(got.ids, ref.ids), rows

    def test_fewer_rows_than_k_and_none(self) -> None:
        x = unit_rows(3, 16)
        found = exact_scan([x], x, 10)
        assert found.ids.shape == (3, 3) and (found.ids[:, 0] == np.arange(3)).all()
        empty = exact_scan([], x, 4)
        assert empty.ids.shape == (3, 0) and empty.scores.shape == (3, 0)


class TestBoundedCalibration:
    """The verdict is calibrated on the whole map by exact scans read CALIBRATION_SCAN_ROWS rows
    at a time: the thresholds of a whole-map exact search, nothing decoded or made whole."""

    def test_held_out_search_is_the_whole_maps_exact_search(self, world_map: Path) -> None:
        graph = load_map(world_map)
        config = map_profile(graph).bundle_config()
        held = held_out_frames(graph)
        found = held_out_search(graph, config)
        assert held is not None and found is not None
        whole = MapSearch(graph, index_kind="exact").index("localization").search(held[0], found.ids.shape[1])
        assert np.array_equal(found.ids, whole.ids)
        np.testing.assert_allclose(found.scores, whole.scores, atol=1e-5)

    @pytest.mark.parametrize("held_out", [True, False])
    def test_thresholds_do_not_depend_on_the_chunk(self, world_map: Path, held_out: bool,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
        graph = load_map(world_map)
        if not held_out:
            graph.extras = {k: v for k, v in graph.extras.items() if not k.startswith(HELD_OUT_PREFIX)}
        whole = calibrate(graph)
        monkeypatch.setattr(verdict, "CALIBRATION_SCAN_ROWS", 7)
        assert calibrate(graph) == whole

    def test_a_codes_only_map_is_calibrated_without_a_whole_decode(self, world_map: Path) -> None:
        small = compress_graph(load_map(world_map), CodecSpec.parse("pq16x4"), force=True)
        assert not small.embeddings and isinstance(small.pose_table, StoredPoses)
        thresholds = calibrate(small)
        assert small._decoded == {} and isinstance(small.pose_table, StoredPoses)
        small.embedding("localization")  # the decode the exact index of before made
        assert calibrate(small) == thresholds and thresholds.simple is not None
