"""Places that stay current (`epg update`, `epg changes`, GET /api/maps/{name}/changes): a later
session whose view of a cell differs replaces it, unchanged cells are confirmed
(docs/design.md section 26)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from places import FieldEncoder, build, walk

from epg.cli.main import main
from epg.errors import EpgError
from epg.graph.storage import load_map, save_map
from epg.mapping.revisit import CHANGE_NOISE, CONFIRMATIONS, change_rule, update_map

MOVED = [((1.0, 1.0, 1.4), 1.0), ((-1.5, -0.5, 1.4), 1.0)]
"""Where objects moved between the two sessions (the place looks different within 1 m)."""


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("changes")
    later = walk(1800, 1, name="later", rows=slice(600, 1800))
    graphs = {"map": build(walk(1800, 1, name="first", rows=slice(0, 1200)), FieldEncoder(0)),
              "moved": build(later, FieldEncoder(0, changed=MOVED)), "same": build(later, FieldEncoder(0))}
    for name, graph in graphs.items():
        save_map(graph, out / f"{name}.epg")
    return {name: out / f"{name}.epg" for name in graphs}


def moved_cells(map_path: Path, session_path: Path) -> set[tuple[int, ...]]:
    """The revisited cells whose place lies where objects moved (the truth)."""
    graph, session = load_map(map_path), load_map(session_path)
    node_of = {tuple(k): i for i, k in enumerate(graph.keys.tolist())}
    inside = [any(np.linalg.norm(p - np.asarray(c)) < r for c, r in MOVED) for p in session.positions]
    return {tuple(k) for j, k in enumerate(session.keys.tolist())
            if tuple(k) in node_of and (inside[j] or any(
                np.linalg.norm(graph.positions[node_of[tuple(k)]] - np.asarray(c)) < r for c, r in MOVED))}


class TestChanges:
    def test_changed_places_are_found_and_listed(self, sessions: dict[str, Path], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
        out = tmp_path / "updated.epg"
        assert main(["update", str(sessions["map"]), str(sessions["moved"]), "-o", str(out),
                     "--stamp", "100"]) == 0
        capsys.readouterr()
        assert main(["changes", str(out), "--since", "50", "--json"]) == 0
        answer = json.loads(capsys.readouterr().out)
        updated = load_map(out)
        changed = {tuple(updated.keys[c["node"]].tolist())
                   for c in answer["changes"] if c["change"] == "changed"}
        truth = moved_cells(sessions["map"], sessions["moved"])
        assert truth and changed == truth
        assert all(c["stamp"] == 100 and c["last_seen"] == 100 for c in answer["changes"])
        assert any(c["change"] == "new" for c in answer["changes"])
        assert updated.build["revisits"][-1]["changed"] == len(changed)

    def test_an_unchanged_revisit_confirms_and_flags_nothing(self, sessions: dict[str, Path]) -> None:
        graph = load_map(sessions["map"])
        updated, report = update_map(graph, load_map(sessions["same"]), 100.0)
        assert report.changed == [] and report.confirmed == report.revisited > 10
        assert updated.extras[CONFIRMATIONS].sum() == report.confirmed
        again, _ = update_map(updated, load_map(sessions["same"]), 200.0)
        assert again.extras[CONFIRMATIONS].max() == 2

    def test_the_threshold_is_measured_on_the_maps_own_revisits(self, sessions: dict[str, Path]) -> None:
        """At the node's pose a change is anything below 1 less the noise; further away the
        threshold falls as the map's own unchanged revisits fall."""
        rule = change_rule(load_map(sessions["map"]))
        assert rule.same_pose == pytest.approx(1.0 - CHANGE_NOISE) and "held-out" in rule.source
        assert rule.per_cell > 0
        near, far = rule.thresholds(np.array([0.0, 1.0]))
        assert near > far

    def test_the_same_cosine_is_a_change_at_the_same_pose_only(self, sessions: dict[str, Path]) -> None:
        """A session whose every revisit sees its place at the node's very pose with a view
        only 0.97 like the stored one changed there (a fixed threshold of 0.9 says it did not)."""
        graph = load_map(sessions["map"])
        node_of = {tuple(k): i for i, k in enumerate(graph.keys.tolist())}
        rows = np.array([i for i, k in enumerate(graph.keys.tolist()) if tuple(k) in node_of][:10])
        session = graph.subset(rows)
        vectors = np.asarray(session.embedding("localization"), np.float32)
        noise = np.random.default_rng(0).normal(size=vectors.shape).astype(np.float32)
        noise -= (noise * vectors).sum(axis=1, keepdims=True) * vectors
        noise /= np.linalg.norm(noise, axis=1, keepdims=True)
        blurred = 0.97 * vectors + np.sqrt(1 - 0.97 ** 2) * noise
        session.embeddings["localization"] = blurred.astype(np.float16)
        _, report = update_map(graph, session, 100.0)
        assert len(report.changed) == report.revisited == 10
        assert report.threshold > 0.97 and report.threshold_per_cell > 0
        _, fixed = update_map(graph, session, 100.0, threshold=0.9)
        assert fixed.changed == [] and fixed.threshold_per_cell == 0.0

    def test_since_and_stamps(self, sessions: dict[str, Path]) -> None:
        updated, _ = update_map(load_map(sessions["map"]), load_map(sessions["moved"]), 100.0)
        from epg.tasks.answers import changes_answer
        assert changes_answer(updated, 150.0)["count"] == 0
        with pytest.raises(EpgError, match="before the map's last update"):
            update_map(updated, load_map(sessions["same"]), 50.0)

    def test_the_api_lists_the_changes(self, sessions: dict[str, Path], tmp_path: Path) -> None:
        from fastapi.testclient import TestClient

        from epg.serve.app import create_app
        from epg.serve.service import MapService

        updated, _ = update_map(load_map(sessions["map"]), load_map(sessions["moved"]), 100.0)
        save_map(updated, tmp_path / "u.epg")
        with TestClient(create_app(MapService({"u": tmp_path / "u.epg"}, warm=False))) as client:
            answer = client.get("/api/maps/u/changes", params={"since": 50}).json()
            assert answer["count"] > 0 and answer["changes"][0]["stamp"] == 100
            assert client.get("/api/maps/u/changes", params={"since": "soon"}).status_code == 422


class TestUpdateAgain:
    """A map that was updated (its life records are read-only views of its file) updates again,
    the command never writes over its inputs, and its counts are what happened to the map."""

    def test_a_map_updated_twice_from_files(self, sessions: dict[str, Path], tmp_path: Path) -> None:
        once, twice = tmp_path / "once.epg", tmp_path / "twice.epg"
        assert main(["update", str(sessions["map"]), str(sessions["map"]), "-o", str(once),
                     "--stamp", "100"]) == 0
        assert main(["update", str(once), str(sessions["same"]), "-o", str(twice), "--stamp", "200"]) == 0
        assert load_map(twice).extras[CONFIRMATIONS].max() == 2

    def test_a_repeated_session_does_not_weigh_its_held_out_frames_up(self, sessions: dict[str, Path],
                                                                      tmp_path: Path) -> None:
        """Updating with the same session again adds none of its held-out runs a second time:
        the change rule is measured on each held-out frame once."""
        from epg.graph.epg import HELD_OUT_EMBEDDING

        graph, same = load_map(sessions["map"]), load_map(sessions["same"])
        if HELD_OUT_EMBEDDING not in same.extras or not len(same.extras[HELD_OUT_EMBEDDING]):
            pytest.skip("the session has no held-out frames")
        once, _ = update_map(graph, same, 100.0)
        twice, _ = update_map(once, same, 200.0)
        held = {n: len(m.extras[HELD_OUT_EMBEDDING]) for n, m in (("once", once), ("twice", twice))}
        assert held["once"] == len(graph.extras[HELD_OUT_EMBEDDING]) + len(same.extras[HELD_OUT_EMBEDDING])
        assert held["twice"] == held["once"]

    @pytest.mark.parametrize("which", ["map", "session"])
    def test_an_input_is_never_the_output(self, sessions: dict[str, Path], tmp_path: Path, which: str,
                                          capsys: pytest.CaptureFixture) -> None:
        paths = {"map": tmp_path / "m.epg", "session": tmp_path / "s.epg"}
        paths["map"].write_bytes(sessions["map"].read_bytes())
        paths["session"].write_bytes(sessions["same"].read_bytes())
        before = paths[which].read_bytes()
        assert main(["update", str(paths["map"]), str(paths["session"]), "-o", str(paths[which])]) == 2
        err = capsys.readouterr().err.strip()
        assert "input of this command" in err and len(err.splitlines()) == 1
        assert paths[which].read_bytes() == before

    def test_counts_match_the_map_and_changes(self, sessions: dict[str, Path]) -> None:
        """A session moved into the map's frame (turned 7 deg, shifted 5 cm) puts several nodes
        in one cell: what is reported added and changed is what the map gained and what `epg
        changes` lists."""
        from scipy.spatial.transform import Rotation

        from epg.mapping.merge import move_map
        from epg.mapping.revisit import changes_since

        graph = load_map(sessions["map"])
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_euler("z", 7, degrees=True).as_matrix()
        turn[:3, 3] = (0.05, 0.03, 0.0)
        session = move_map(load_map(sessions["moved"]), turn)
        assert len({tuple(k) for k in session.keys.tolist()}) < len(session)
        updated, report = update_map(graph, session, 100.0)
        assert report.shared_cells > 0 and report.session_nodes == len(session)
        assert len(updated) == len(graph) + report.added
        assert report.revisited == len(report.changed) + report.confirmed
        listed = changes_since(updated, 100.0)
        assert sum(c["change"] == "new" for c in listed) == report.added
        assert sorted(c["node"] for c in listed if c["change"] == "changed") == sorted(report.changed)
