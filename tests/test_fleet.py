"""`epg.tasks.fleet` without a cluster: session naming, the encoders and vocabulary every
session shares, and the aligned merge of session maps (the cluster runs are in
tests/test_ray_cluster.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from moved import yaw_move
from test_cli_build import write_folder_dataset

from epg.errors import EpgError
from epg.graph.storage import load_map, save_map
from epg.mapping import build
from epg.mapping.build import BuildSettings
from epg.mapping.merge import move_map
from epg.tasks.fleet import fleet_sessions, merge_sessions, pinned_settings, store_verdict
from epg.tasks.profile import PROFILE_KEY

TOY = {"semantic": "none", "localization": "color-histogram"}


class TestSessions:
    def test_each_session_gets_its_own_map_in_order(self, tmp_path: Path) -> None:
        a = write_folder_dataset(tmp_path / "a" / "walk", n=5)
        b = write_folder_dataset(tmp_path / "b" / "walk", n=5)
        built = tmp_path / "built.epg"
        built.write_bytes(b"")
        sessions = fleet_sessions([a, b, built], tmp_path / "out")
        assert [s.name for s in sessions] == ["00-walk", "01-walk", "02-built"]
        assert [s.map_path for s in sessions] == [tmp_path / "out" / "00-walk.epg",
                                                   tmp_path / "out" / "01-walk.epg", built]

    def test_a_missing_session_is_named(self, tmp_path: Path) -> None:
        with pytest.raises(EpgError, match="no such session") as info:
            fleet_sessions([tmp_path / "nope"], tmp_path)
        assert "nope" in str(info.value)
        with pytest.raises(EpgError, match="at least one session"):
            fleet_sessions([], tmp_path)


class TestPinnedSettings:
    def test_encoders_are_named_and_one_vocabulary_is_fitted_on_every_dataset(self, tmp_path: Path) -> None:
        datasets = [write_folder_dataset(tmp_path / f"d{i}", n=30, seed=i) for i in range(2)]
        log: list[str] = []
        pinned = pinned_settings(BuildSettings(semantic="none", localization="rootsift-vlad", ray="auto"),
                                 datasets, tmp_path, log.append)
        assert (pinned.semantic, pinned.localization, pinned.ray) == ("none", "rootsift-vlad", None)
        assert pinned.vocab == tmp_path / "vocab.safetensors" and Path(pinned.vocab).is_file()
        assert any("vocabulary" in line for line in log)

    def test_an_encoder_without_fitted_state_needs_no_vocabulary(self, tmp_path: Path) -> None:
        pinned = pinned_settings(BuildSettings(**TOY), [tmp_path], tmp_path, print)
        assert pinned.vocab is None and pinned.localization == "color-histogram"


@pytest.fixture(scope="module")
def session_maps(small_world: Path, second_world: Path, tmp_path_factory: pytest.TempPathFactory
                 ) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("fleet")
    paths = {}
    for name, walk in (("reference", small_world / "walk1"), ("again", small_world / "walk2"),
                       ("stranger", second_world / "walk1")):
        paths[name] = out / f"{name}.epg"
        build.main([walk], paths[name], progress=False, before_save=store_verdict, **TOY)
    save_map(move_map(load_map(paths["again"]), MOVE), out / "moved.epg")
    return paths | {"moved": out / "moved.epg"}


MOVE = yaw_move(2.0, 12.0, -3.0)


class TestMergeSessions:
    def test_a_stranger_is_left_out_and_the_others_merged_in_the_first_frame(
            self, session_maps: dict[str, Path], tmp_path: Path) -> None:
        sessions = fleet_sessions([session_maps[k] for k in ("reference", "stranger", "moved")], tmp_path)
        log: list[str] = []
        merged = merge_sessions(sessions, log=log.append)
        assert [s.state for s in sessions] == ["reference", "left out", "merged"]
        assert "cannot align" in sessions[1].reason and any("left out 01-stranger" in m for m in log)
        found = np.asarray(sessions[2].alignment.transform) @ MOVE  # type: ignore[union-attr]
        assert np.linalg.norm(found[:3, 3]) < 0.5 and np.allclose(found[:3, :3], np.eye(3), atol=0.05)
        reference, again = load_map(session_maps["reference"]), load_map(session_maps["again"])
        assert max(len(reference), len(again)) <= len(merged) <= len(reference) + len(again)
        assert PROFILE_KEY in merged.build and merged.build["merged"]["nodes_b"] == len(again)

    def test_one_session_is_its_own_map(self, session_maps: dict[str, Path], tmp_path: Path) -> None:
        sessions = fleet_sessions([session_maps["reference"]], tmp_path)
        assert len(merge_sessions(sessions)) == len(load_map(session_maps["reference"]))
        assert sessions[0].state == "reference"
