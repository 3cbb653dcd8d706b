"""benchmarks/bench_verdict.py takes KITTI and TUM sequences by path with the issue's pairings
(KITTI: one half of a sequence against the other, and against another sequence; TUM: each
sequence against a map of another dataset and against each other), on small folders in those
formats written from generated worlds, through their real readers."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest
from layouts import write_kitti_sequence, write_tum_sequence

from epg.encoders.effnet import EffNetVladEncoder
from epg.tasks.verdict import STATES

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_verdict", ROOT / "benchmarks" / "bench_verdict.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_verdict"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def keep_encoder(monkeypatch: pytest.MonkeyPatch) -> None:
    """The bench memoises EffNet's local descriptors on the class; undo it after the test."""
    monkeypatch.setattr(EffNetVladEncoder, "local_descriptors", EffNetVladEncoder.local_descriptors)


def run(bench: ModuleType, tmp_path: Path, *argv: str) -> tuple[list[dict], str]:
    out = tmp_path / "rows.json"
    rows = bench.main(["--seeds", "", "--sizes", "", *argv, "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(rows))
    return rows, out.read_text()


def by_map(rows: list[dict]) -> dict[str, dict]:
    return {r["map"]: r for r in rows}


def assert_counted(row: dict) -> None:
    """Every judged query is in exactly one group's counts, and own = own_correct + own_wrong."""
    counts, none = row["counts"], dict.fromkeys(STATES, 0)
    for kind in {d["kind"] for d in row["details"]}:
        mine = [d for d in row["details"] if d["kind"] == kind]
        for group in ("own", "foreign", "edge"):
            states = [d["state"] for d in mine if d["group"] == group]
            assert counts.get(f"{kind}:{group}", none) == {s: states.count(s) for s in STATES}
        own = counts.get(f"{kind}:own", none)
        split = [counts.get(f"{kind}:own_{c}", none) for c in ("correct", "wrong")]
        assert own == {s: split[0][s] + split[1][s] for s in STATES}
        assert all((d["consistency"] is None) == (kind == "image") for d in mine)
        assert all(0 <= d["seen"] <= d["frames"] for d in mine)
        whole = [d["state"] for d in mine
                 if d["group"] == "own" and d["correct"] and d["seen"] == d["frames"]]
        if kind == "bundle":
            assert counts.get(f"{kind}:own_correct_whole", none) == {s: whole.count(s) for s in STATES}


@pytest.mark.slow
@pytest.mark.usefixtures("keep_encoder")
def test_kitti_halves_and_another_sequence(bench: ModuleType, small_world: Path, second_world: Path,
                                           tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_kitti_sequence([small_world / "walk1"], tmp_path / "kitti", "00")
    write_kitti_sequence([second_world / "walk1"], tmp_path / "kitti", "01")
    seqs = [tmp_path / "kitti" / "sequences" / n for n in ("00", "01")]
    rows, _ = run(bench, tmp_path, "--kitti", str(seqs[0]), "--kitti", str(seqs[1]), "--own", "3",
                  "--foreign", "1", "--images")
    maps = by_map(rows)
    assert set(maps) == {"kitti 00", "kitti 01"}
    for name, other in (("00", "01"), ("01", "00")):
        row = maps[f"kitti {name}"]
        assert row["frames"] == 200
        assert_counted(row)
        own = [d for d in row["details"] if d["from"] == name]
        foreign = [d for d in row["details"] if d["from"] == other]
        assert len(own) == 2 * 3 and len(foreign) == 2 * 2
        assert {d["group"] for d in foreign} == {"foreign"}
        assert {d["kind"] for d in own} == {"bundle", "image"}
        # the second half of a walk through two rooms passes the first's nodes (15 m, 30 deg outdoors)
        assert {d["group"] for d in own} <= {"own", "edge"} and any(d["group"] == "own" for d in own)
        if row["nodes"] < 30:
            assert {d["state"] for d in row["details"]} == {"undetermined"}
            assert all("nodes" in d["reason"] for d in row["details"])
    printed = capsys.readouterr().out
    assert "| kitti 00 | 200 |" in printed and "\nimages\n" in printed


@pytest.mark.slow
@pytest.mark.usefixtures("keep_encoder")
def test_tum_against_another_map_and_each_other(bench: ModuleType, small_world: Path, second_world: Path,
                                                tmp_path: Path) -> None:
    a = write_tum_sequence(small_world / "walk1", tmp_path / "rgbd_dataset_freiburg1_a", every=2)
    b = write_tum_sequence(small_world / "walk2", tmp_path / "rgbd_dataset_freiburg1_b", every=2)
    rows, _ = run(bench, tmp_path, "--tum", str(a), "--tum", str(b), "--tum-map", str(second_world / "walk1"),
                  "--own", "4", "--foreign", "1")
    maps = by_map(rows)
    assert set(maps) == {"walk1 (tum foreign)", f"tum {a.name}", f"tum {b.name}"}
    foreign = maps["walk1 (tum foreign)"]
    assert {d["group"] for d in foreign["details"]} == {"foreign"}
    assert sorted({d["from"] for d in foreign["details"]}) == sorted([a.name, b.name])
    groups = []
    for row, other in ((maps[f"tum {a.name}"], b.name), (maps[f"tum {b.name}"], a.name)):
        assert_counted(row)
        assert {d["from"] for d in row["details"]} == {other}
        assert len(row["details"]) == 4
        groups += [d["group"] for d in row["details"]]
    # another walk through the same rooms, in the same frame: own where the map has a node near
    # its pose, never foreign (every frame is within 1.6 m of some node), else left out (edge)
    assert "own" in groups and "foreign" not in groups


def test_frames_for_nodes_is_the_shortest_prefix(bench: ModuleType, small_world: Path) -> None:
    from dataclasses import replace

    from epg.mapping import build
    from epg.mapping.builder import default_build_config, plan_nodes

    frames = bench.frames_for_nodes(small_world / "walk1", 20)
    assert frames is not None and frames.start == 0
    inputs = [d.input for d in build.open_datasets([small_world / "walk1"])]
    config = default_build_config(inputs)

    def nodes(n: int) -> int:
        return len(plan_nodes([replace(inputs[0], frames=slice(0, n))], config).frame_index)

    assert nodes(frames.stop) >= 20 > nodes(frames.stop - 1)
    assert bench.frames_for_nodes(small_world / "walk1", 100_000) is None


def test_node_sizes_need_a_world(bench: ModuleType) -> None:
    with pytest.raises(SystemExit):
        bench.parse_args(["--node-sizes", "10,30"])
