"""Defaults a new user can trust: encoders, environments, weights messages, and the Wilson
interval behind every published recall."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import shlex
from pathlib import Path
from typing import Any

import pytest
from test_cli_build import TOY, run_cli, write_folder_dataset

from epg.cli.args import add_flags, field_default, settings_from_args
from epg.cli.main import main, make_parser
from epg.data.options import ReaderOptions
from epg.data.trajectory import write_trajectory
from epg.encoders import choice
from epg.encoders.base import encoder_class
from epg.errors import DatasetError, EpgError
from epg.eval.recall import wilson_interval
from epg.eval.reloc import EvalOptions
from epg.eval.trajectory import trajectory_error
from epg.flags import changed_flags, flag_help, option_name, settings_record
from epg.geometry.grid import GridConfig
from epg.geometry.points import SCENE_CLOUD_VOXEL_M
from epg.graph.codec import MAX_NBITS, CodecSpec
from epg.graph.storage import load_map
from epg.mapping import build
from epg.mapping.build import SETTINGS_KEY, BuildSettings, build_settings
from epg.mapping.builder import BuildConfig
from epg.mapping.correct import drifting_trajectory
from epg.presets import INDOOR, OUTDOOR, resolve_environment
from epg.ros2.settings import OutTopics, ReplayOptions, Ros2Config
from epg.serve.settings import ServeSettings
from epg.tasks.settings import FleetSettings, LoopSettings


class TestWilsonInterval:
    @pytest.mark.parametrize(("hits", "n", "lo", "hi"), [
        (5, 10, 23.659, 76.341),   # (0.5 + z^2/20) / (1 + z^2/10) -/+ z sqrt(0.025 + z^2/400) / (1 + z^2/10)
        (10, 10, 72.247, 100.0),   # 100.0 from 10 queries is [72.2, 100]
        (0, 10, 0.0, 27.753),
        (81, 100, 72.221, 87.485),
        (1, 1, 20.655, 100.0),
    ])
    def test_hand_computed_cases(self, hits: int, n: int, lo: float, hi: float) -> None:
        got = wilson_interval(hits, n)
        assert got == pytest.approx((lo, hi), abs=1e-3)

    def test_no_trials_is_the_whole_range_and_bad_counts_are_refused(self) -> None:
        assert wilson_interval(0, 0) == (0.0, 100.0)
        with pytest.raises(ValueError):
            wilson_interval(3, 2)


class TestDefaultEncoders:
    def test_offline_encoders_when_the_paper_weights_are_missing(self, monkeypatch: pytest.MonkeyPatch,
                                                                no_network: None) -> None:
        for name in ("clip", "dinov2-vlad"):
            monkeypatch.setattr(encoder_class(name), "weights_available", classmethod(lambda cls: False))
        chosen = choice.default_encoder_names()
        assert (chosen["semantic"].name, chosen["localization"].name) == ("conse", "effnet-vlad")
        assert "`epg weights download clip`" in chosen["semantic"].reason
        assert "`epg weights download dinov2-vlad`" in chosen["localization"].reason

    def test_paper_encoders_when_their_weights_are_here(self, monkeypatch: pytest.MonkeyPatch) -> None:
        for name in ("clip", "dinov2-vlad"):
            monkeypatch.setattr(encoder_class(name), "weights_available", classmethod(lambda cls: True))
        chosen = choice.default_encoder_names()
        assert (chosen["semantic"].name, chosen["localization"].name) == ("clip", "dinov2-vlad")
        assert chosen["semantic"].reason == "default: the paper's encoder, weights found"

    def test_the_toy_is_never_a_default(self) -> None:
        assert all("color-histogram" not in names for names in choice.PREFERRED.values())
        encoders, choices = choice.choose_encoders("none", "color-histogram")
        assert list(encoders) == ["localization"] and choices[0].reason == "named"

    def test_build_without_encoder_flags_prints_the_choice(self, tmp_path: Path, no_network: None) -> None:
        if encoder_class("clip").weights_available() or encoder_class("dinov2-vlad").weights_available():
            pytest.skip("paper weights are on this machine: the default is clip / dinov2-vlad here")
        data = write_folder_dataset(tmp_path / "walk", n=60)
        out = tmp_path / "m.epg"
        assert main(["build", str(data), "-o", str(out), "-q"]) == 0
        info = json.loads(run_cli("info", str(out), "--json").stdout)
        assert {m: e["name"] for m, e in info["encoders"].items()} == {
            "semantic": "conse", "localization": "effnet-vlad"}


class TestWeights:
    def test_listing_says_what_is_needed_where_and_how_to_get_it(self, no_network: None,
                                                                 capsys: pytest.CaptureFixture) -> None:
        assert main(["weights", "--json"]) == 0
        rows = {r["encoder"]: r for r in json.loads(capsys.readouterr().out)}
        assert rows["clip"]["download"] == "epg weights download clip"
        assert "Hugging Face cache" in " ".join(rows["dinov2-vlad"]["looks_in"])
        assert rows["effnet-vlad"]["present"] and rows["effnet-vlad"]["download"] is None
        assert main(["weights"]) == 0
        assert "get them: epg weights download" in capsys.readouterr().out or all(
            rows[n]["present"] for n in ("clip", "dinov2-vlad"))

    def test_download_without_network_is_one_line(self, no_network: None, monkeypatch: pytest.MonkeyPatch,
                                                  tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        from huggingface_hub import constants

        monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
        monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
        assert main(["weights", "download", "clip", "-q"]) == 2
        assert "cannot download clip weights" in capsys.readouterr().err
        with pytest.raises(EpgError, match="has no weights to download"):
            from epg.encoders.weights import download_weights

            download_weights("conse")

    def test_missing_weights_name_the_command(self, tmp_path: Path, no_network: None,
                                              capsys: pytest.CaptureFixture) -> None:
        if encoder_class("clip").weights_available():
            pytest.skip("clip weights are on this machine")
        data = write_folder_dataset(tmp_path / "walk", n=20)
        assert main(["build", str(data), "-o", str(tmp_path / "m.epg"), "-q", "--semantic", "clip",
                     "--localization", "color-histogram"]) == 2
        assert "`epg weights download clip`" in capsys.readouterr().err
        assert not (tmp_path / "m.epg").exists()


class TestEnvironments:
    def test_presets_resolve(self) -> None:
        assert resolve_environment(["outdoor", "outdoor"]) == (OUTDOOR, "dataset")
        assert resolve_environment([]) == (INDOOR, "default")
        assert resolve_environment(["outdoor"], "indoor") == (INDOOR, "--environment")
        with pytest.raises(EpgError, match="different environments"):
            resolve_environment(["indoor", "outdoor"])

    def test_folder_declares_it_in_camera_json(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        data = write_folder_dataset(tmp_path / "walk", n=40)
        camera = json.loads((data / "camera.json").read_text())
        (data / "camera.json").write_text(json.dumps(camera | {"environment": "outdoor"}))
        out = tmp_path / "m.epg"
        assert main(["build", str(data), "-o", str(out), *TOY]) == 0
        assert f"environment: outdoor (dataset): dl {OUTDOOR.dl} m" in capsys.readouterr().err
        info = json.loads(run_cli("info", str(out), "--json").stdout)
        assert info["grid"]["dl"] == OUTDOOR.dl and info["build"]["config"]["environment"] == "outdoor"
        assert main(["build", str(data), "-o", str(out), "-q", *TOY, "--environment", "indoor"]) == 0
        assert json.loads(run_cli("info", str(out), "--json").stdout)["grid"]["dl"] == INDOOR.dl
        (data / "camera.json").write_text(json.dumps(camera | {"environment": "space"}))
        from epg.data.folder import FolderSequence

        with pytest.raises(DatasetError, match="'environment' must be indoor or outdoor"):
            FolderSequence(data)

    def test_kitti_layout_builds_with_outdoor_cells(self, small_world: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
        from layouts import write_kitti_sequence

        write_kitti_sequence([small_world / "walk1"], tmp_path / "kitti", "00")
        out = tmp_path / "k.epg"
        assert main(["build", str(tmp_path / "kitti" / "sequences" / "00"), "-o", str(out), *TOY]) == 0
        err = capsys.readouterr().err
        assert "format kitti (detected)" in err and "environment: outdoor (dataset): dl 2.0 m" in err
        assert json.loads(run_cli("info", str(out), "--json").stdout)["grid"]["dl"] == 2.0


class TestEvalFigures:
    def test_seeds_report_mean_spread_and_pooled_intervals(self, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture) -> None:
        pytest.importorskip("moderngl")
        from epg.eval.protocol import builtin_protocol_data

        raw = builtin_protocol_data("world")
        raw["name"] = "tiny-world"
        raw["generate"] = {"rooms": 1, "frames": 150, "width": 96, "height": 72}
        protocol = tmp_path / "tiny.json"
        protocol.write_text(json.dumps(raw))
        report = tmp_path / "seeds.html"
        try:
            code = main(["eval", "reloc", "--protocol", str(protocol), "--seeds", "2", "--worlds",
                         str(tmp_path / "worlds"), "--localization", "color-histogram", "--methods",
                         "simple,bundle", "--json", "-q", "--report", str(report)])
        except EpgError as exc:
            if "EGL" in str(exc):
                pytest.skip(f"no EGL here: {exc}")
            raise
        assert code == 0
        out = json.loads(capsys.readouterr().out)
        assert out["seeds"] == [0, 1] and len(out["per_world"]) == 2
        simple = next(m for m in out["methods"] if m["method"] == "simple")
        assert simple["queries"] == sum(simple["queries_per_world"]) > 0
        assert set(simple["coarse_r1"]) == {"mean", "std", "min", "max", "worlds"}
        lo, hi = simple["pooled_coarse_r1_ci"]
        assert 0 <= lo <= simple["pooled_coarse_r1"] <= hi <= 100
        pooled = simple["pooled_verdicts"]  # three shares of all queries, undetermined included
        assert sum(pooled[s]["count"] for s in ("known", "unknown", "undetermined")) == pooled["queries"] \
            == simple["queries"]
        page = report.read_text()
        assert "data:image/png;base64," in page and "pooled coarse R@1" in page
        assert "undetermined" in page and "foreign: unknown" in page
        assert "http" not in page.replace("http-equiv", "")
        assert main(["eval", "reloc", "--protocol", "7scenes-redkitchen", "--seeds", "2"]) == 2


def command_actions(command: str, *inner: str) -> dict[str, Any]:
    """The flags of one `epg` command (or of its subcommand `inner`) by destination."""
    parser = make_parser(command)
    for name in (command, *inner):
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return {a.dest: a for a in parser._actions}


GENERATED = [(("build",), BuildSettings), (("build",), ReaderOptions), (("cloud",), ReaderOptions),
             (("serve",), ServeSettings), (("eval", "reloc"), EvalOptions), (("ros2",), Ros2Config),
             (("ros2",), OutTopics), (("ros2",), ReplayOptions), (("loops",), LoopSettings),
             (("fleet",), FleetSettings), (("fleet",), ReaderOptions)]
"""Commands whose flags `add_flags` generates from a settings dataclass."""


NO_FLAG = {"build": {"reader_options", "edge_max_angle_deg", "prior_fit_frames"}, "serve": set(),
           "BuildSettings": {"reader_options", "edge_max_angle_deg", "prior_fit_frames"},
           "Ros2Config": {"options", "out", "wait_s", "topics_timeout_s", "bundle", "graph_every_s",
                          "create"},
           "ReplayOptions": {"bad_every"}}
"""Settings only a Python caller sets (reader options are several flags of their own)."""


class TestSettingsDeclaredOnce:
    """A flag's default is its settings field's default (docs/design.md section 3): the CLI, the
    Python call and the server read one declaration, so they cannot drift apart."""

    @pytest.mark.parametrize(("command", "settings"), [("build", BuildSettings), ("serve", ServeSettings)])
    def test_every_flag_default_is_the_settings_default(self, command: str, settings: type) -> None:
        actions = command_actions(command)
        declared = {f.name: f.default for f in dataclasses.fields(settings)}
        flagged = sorted(set(actions) & set(declared))
        assert set(declared) - set(actions) == NO_FLAG[command]
        drifted = {name: (actions[name].default, declared[name]) for name in flagged
                   if actions[name].default != declared[name]}
        assert not drifted, f"{command} flag defaults differ from {settings.__name__}: {drifted}"

    @pytest.mark.parametrize(("path", "settings"), GENERATED,
                             ids=lambda v: v.__name__ if isinstance(v, type) else " ".join(v))
    def test_a_generated_flag_is_its_field(self, path: tuple[str, ...], settings: type) -> None:
        """Name, default and help of every generated flag are its field's (help with the default)."""
        actions = command_actions(*path)
        for f in dataclasses.fields(settings):
            if option_name(f) is None:
                continue
            action = actions[f.name]
            assert (option_name(f) in action.option_strings, action.default, action.help) == (
                True, field_default(f), flag_help(f)), f"{' '.join(path)} --{f.name}"

    def test_ros2_flags_alone_make_the_python_defaults(self, tmp_path: Path) -> None:
        """`epg ros2` and `epg ros2 replay` with their base arguments only: the dataclasses'
        defaults (the topics, backlog, pairing tolerance, replay rate and wait)."""
        from epg.cli.ros2_cmd import config_of

        parser = make_parser("ros2")
        args = parser.parse_args(["ros2", "--map", "m", "--live-dir", str(tmp_path)])
        assert config_of(args) == Ros2Config("m", live_dir=tmp_path)
        replay = parser.parse_args(["ros2", "replay", str(tmp_path)])
        assert settings_from_args(ReplayOptions, replay) == ReplayOptions()
        changed = parser.parse_args(["ros2", "replay", str(tmp_path), "--no-depth", "--wait", "3"])
        assert settings_from_args(ReplayOptions, changed) == ReplayOptions(depth=False, wait_s=3.0)

    @pytest.mark.parametrize(("argv", "settings", "changed", "expected"), [
        (["loops", "MAP", "-o", "OUT"], LoopSettings, ["--candidates", "5", "--min-travel", "3",
                                                       "--drift-deg-per-m", "1.5"],
         LoopSettings(candidates_per_node=5, min_travel_m=3.0, drift_deg_per_m=1.5)),
        (["fleet", "a", "b", "-o", "OUT"], FleetSettings, ["--ray", "auto", "--align-scale", "--require-all"],
         FleetSettings(address="auto", align_scale=True, require_all=True))], ids=["loops", "fleet"])
    def test_base_arguments_make_the_python_defaults(self, tmp_path: Path, argv: list[str], settings: type,
                                                     changed: list[str], expected: Any) -> None:
        """`epg loops` and `epg fleet` with their base arguments only: the settings' defaults, so
        the CLI and `close_loops(graph, sources)` / `build_fleet(...)` run alike; a flag given
        lands on its field."""
        argv = [str(Path(__file__)) if a == "MAP" else str(tmp_path / "o.epg") if a == "OUT" else a
                for a in argv]
        parser = make_parser(argv[0])
        assert settings_from_args(settings, parser.parse_args(argv)) == settings()
        assert settings_from_args(settings, parser.parse_args(argv + changed)) == expected

    @pytest.mark.parametrize(("path", "dest", "function", "parameter"), [
        (("trajectory",), "format", write_trajectory, "format"),
        (("eval", "trajectory"), "align", trajectory_error, "alignment"),
        (("correct",), "seed", drifting_trajectory, "seed")], ids=lambda v: v if isinstance(v, str) else None)
    def test_a_one_call_flag_defaults_to_its_parameter(self, path: tuple[str, ...], dest: str,
                                                       function: Any, parameter: str) -> None:
        """Commands without a settings dataclass (one function, a flag or two): each flag's
        default is the Python call's."""
        expected = inspect.signature(function).parameters[parameter].default
        assert command_actions(*path)[dest].default == expected

    def test_two_flags_cannot_land_on_one_field(self) -> None:
        """`add_flags` refuses a field whose destination a flag of the command already has (fleet's
        `--align-scale` named `scale` would have taken `--scale`'s default, None)."""
        parser = argparse.ArgumentParser()
        add_flags(parser, BuildSettings, "scale")
        with pytest.raises(ValueError, match="lands on 'scale'"):
            add_flags(parser, BuildSettings, "scale")

    @pytest.mark.parametrize("settings", [BuildSettings, ReaderOptions, ServeSettings, Ros2Config,
                                          OutTopics, ReplayOptions, LoopSettings, FleetSettings])
    def test_fields_without_a_flag_are_the_declared_ones(self, settings: type) -> None:
        """A setting gets its flag from its field: only the fields declared flag-less have none."""
        flagless = {f.name for f in dataclasses.fields(settings) if option_name(f) is None}
        assert flagless == NO_FLAG.get(settings.__name__, set())

    def test_cli_python_and_saved_settings_agree(self, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
        """The issue's check: a setting's CLI default (base arguments only), its dataclass default
        and what a built map saves are one value, for the CLI's map and the Python call's."""
        data = write_folder_dataset(tmp_path / "walk", n=40)
        cli_map, py_map = tmp_path / "cli.epg", tmp_path / "py.epg"
        parsed = make_parser("build").parse_args(["build", str(data), "-o", str(cli_map)])
        assert settings_record(settings_from_args(BuildSettings, parsed)) == settings_record(BuildSettings())
        assert settings_from_args(ReaderOptions, parsed) == ReaderOptions()
        assert main(["build", str(data), "-o", str(cli_map), "-q", *TOY]) == 0
        named = {"semantic": "none", "localization": "color-histogram"}
        build.main([data], py_map, BuildSettings(**named), progress=False)
        saved = [load_map(p).build[SETTINGS_KEY] for p in (cli_map, py_map)]
        assert saved[0] == saved[1] == settings_record(BuildSettings()) | named
        assert not {"device", "ray", "ray_workers", "allow_download"} & set(saved[0])  # how, not what
        capsys.readouterr()
        assert main(["info", str(cli_map)]) == 0
        assert "built with       --semantic none --localization color-histogram\n" in capsys.readouterr().out
        assert main(["info", str(cli_map), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["build"][SETTINGS_KEY] == saved[0]

    def test_the_printed_flags_rebuild_the_saved_settings(self, tmp_path: Path) -> None:
        """`epg info`'s `built with` flags, given to `epg build` again, make the same settings."""
        def parsed(flags: list[str]) -> dict[str, Any]:
            args = make_parser("build").parse_args(["build", str(tmp_path), "-o", str(tmp_path / "m.epg"),
                                                    *flags])
            return settings_record(settings_from_args(BuildSettings, args))

        given = ["--dl", "0.1234567", "--offset", "1,2,3", "--offset", "0,0,-1.5", "--frames", ":30",
                 "--keep-fp16", "--codec", "PQ8", "--image-topic", "/cam name", "--depth-tolerance", "0.05",
                 "--thumbnails", "--scene-cloud", "--policy", "keep-best", "--device", "cpu", "--ray", "auto"]
        record = parsed(given)
        flags = changed_flags(BuildSettings, record)
        assert "--codec pq8" in flags and "--frames :30" in flags and "--device cpu" not in flags
        assert parsed(shlex.split(" ".join(shlex.quote(part) for flag in flags
                                           for part in flag.split(" ", 1)))) == record

    def test_build_settings_defaults_are_the_grid_and_build_config_defaults(self) -> None:
        grid, config, settings = GridConfig(), BuildConfig(), BuildSettings()
        assert (settings.dtheta_deg, settings.dphi_deg) == (grid.dtheta_deg, grid.dphi_deg)
        assert (settings.min_revisit_s, settings.policy, settings.prior_fit_frames) == (
            config.min_revisit_s, config.policy, config.prior_fit_frames)
        assert grid.dl == INDOOR.dl and settings.dl is None  # the environment decides

    def test_the_scene_cloud_flag_without_a_voxel_uses_the_declared_voxel(self) -> None:
        assert command_actions("build")["scene_cloud"].const == SCENE_CLOUD_VOXEL_M

    def test_compress_flags_take_the_codec_defaults_and_range(self, capsys: pytest.CaptureFixture) -> None:
        actions = command_actions("compress")
        assert (actions["bytes"].default, actions["bits"].default) == (CodecSpec.m, CodecSpec.nbits)
        with pytest.raises(SystemExit):
            make_parser("compress").parse_args(["compress", str(Path(__file__)), "-o", "s.epg",
                                                "--bits", str(MAX_NBITS + 1)])
        assert "--bits" in capsys.readouterr().err

    def test_python_build_refuses_a_setting_that_does_not_exist(self, tmp_path: Path) -> None:
        with pytest.raises(TypeError, match="dtheta"):
            build_settings(dtheta=10.0)
        assert build_settings(frames=slice(0, 5)).frames == slice(0, 5)

    def test_locate_flags_default_to_the_maps_profile(self) -> None:
        actions = command_actions("locate")
        for name in ("k", "sigma_xyz", "weighting", "stride"):
            assert actions[name].default is None, f"--{name} must default to the map's profile"
