"""Numbers on the command line and in the Python configs: every numeric flag of every command
(found from the argparse parsers) with 0, -1, nan, inf and huge values exits 0 or 2 without a
traceback; config dataclasses refuse what the flags refuse, naming the field; an unexpected
exception is one `epg: internal error` line."""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from hardening import INTERNAL, add_word_embeddings, assert_clean, build_small_map, run_cli, write_dataset
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from epg.cli.args import OUTPUT_ALIASES
from epg.cli.main import main, make_parser

VALUES = ("0", "-1", "nan", "inf", "1e18", "99999999999999999999")
NUMERIC_NAMES = {"finite number", "positive number", "non-negative number", "number in range", "integer",
                 "port", "numbers", "parse", "_setting"}


def leaf_parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> Iterator[
        tuple[tuple[str, ...], argparse.ArgumentParser]]:
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
    for action in subs:
        for name, child in action.choices.items():
            yield from leaf_parsers(child, (*path, name))


def arity(kind: object) -> int:
    counts = getattr(kind, "counts", None)
    if counts is None:
        cells = [c.cell_contents for c in (getattr(kind, "__closure__", None) or ())]
        counts = next((c for c in cells if isinstance(c, tuple) and c and all(isinstance(v, int) for v in c)),
                      None)
    return int(counts[0]) if counts else 1


def numeric_flags() -> list[tuple[tuple[str, ...], str, int]]:
    """(command path, flag, number of comma-separated values) of every numeric option."""
    found = []
    for path, parser in leaf_parsers(make_parser()):
        for action in parser._actions:
            kind = action.type
            if not action.option_strings or kind is None:
                continue
            if kind in (int, float) or getattr(kind, "__name__", "") in NUMERIC_NAMES:
                found.append((path, max(action.option_strings, key=len), arity(kind)))
    return found


FLAGS = numeric_flags()
CASES = [pytest.param(path, flag, n, value, id=f"{' '.join(path)} {flag} {value}")
         for path, flag, n in FLAGS for value in VALUES]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("flags")
    ds = root / "ds"
    write_dataset(ds, n=40, depth=True)
    protocol_root = root / "protocol"
    protocol_root.mkdir()
    os.symlink(ds, protocol_root / "walk1")
    write_dataset(protocol_root / "walk2", n=40, seed=1, depth=True)
    plain = build_small_map(ds, root / "plain.epg")
    text_map = add_word_embeddings(plain, root / "text.epg")
    image = next((ds / "images").iterdir())
    return {"DS": str(ds), "MAP": str(text_map), "IMG": str(image), "ROOT": str(protocol_root)}


@pytest.fixture
def words_registered(monkeypatch: pytest.MonkeyPatch) -> None:
    """The map's semantic encoder (the tests' WordEncoder) is found by name, as a plugin would be."""
    from fakes import WordEncoder

    from epg.encoders import base

    real = base.registered_encoders
    monkeypatch.setattr(base, "registered_encoders", lambda: {**real(), "words": WordEncoder})


def base_argv(path: tuple[str, ...], d: dict[str, str], out: Path) -> list[str]:
    bases = {
        ("build",): [d["DS"], "-o", str(out / "m.epg"), "--quiet"],
        ("info",): [d["MAP"]],
        ("merge",): [d["MAP"], d["MAP"], "-o", str(out / "x.epg")],
        ("fleet",): [str(out / "missing"), "-o", str(out / "f.epg")],  # ends at the missing session
        ("cloud",): [d["DS"], "-o", str(out / "c.npz")],
        ("embed",): ["--encoder", "color-histogram", "--image", d["IMG"]],
        ("world", "generate"): ["-o", str(out / "w"), "--frames", "2", "--width", "16", "--height", "16",
                                "--rooms", "1", "-q"],
        ("query",): [d["MAP"], "--image", d["IMG"]],
        ("ask",): [d["MAP"], "where is the cat", "--llm-url", "http://127.0.0.1:9/v1", "--json"],
        ("navigate",): [d["MAP"], "the cat", "--from", "0,0,0"],
        ("view",): [d["MAP"], "--html", str(out / "v.html")],
        ("locate",): [d["MAP"], "--image", d["IMG"]],
        ("eval", "reloc"): ["--protocol", "world", "--root", d["ROOT"], "--localization", "color-histogram",
                            "--methods", "simple", "--quiet"],
        ("eval", "redundancy"): [d["DS"], "--setting", "0.5,30,30"],
        ("bag", "info"): [d["DS"]],
        ("compress",): [d["MAP"], "-o", str(out / "s.epg")],
        ("update",): [d["MAP"], d["MAP"], "-o", str(out / "u.epg")],
        ("changes",): [d["MAP"]],
        ("thumbnails",): [str(shutil.copy(d["MAP"], out / "t.epg"))],  # writes into the map it is given
        ("live",): [d["DS"], "--to", "http://127.0.0.1:9", "--map", "fuzz"],  # nothing listens on port 9
        ("loops",): [d["MAP"], "-o", str(out / "l.epg")],
        ("correct",): [d["MAP"], "--drift", "2,1", "-o", str(out / "c.epg")],
        ("ros2",): ["--map", "fuzz"],  # valid numbers end at the missing --to / --live-dir, not on a bus
        ("serve",): [str(out / "missing.epg")],  # valid numbers end at the missing map, not in a server
        ("fit-vocab",): [d["DS"], "-o", str(out / "v.safetensors"), "--localization", "rootsift-vlad",
                         "--images", "4"],
    }
    assert path in bases, f"no base arguments for 'epg {' '.join(path)}': add them to this test"
    return [*path, *bases[path]]


def run_main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        rc = int(exc.code or 0)
    return rc, capsys.readouterr().err


class TestFlagVocabulary:
    """-q/--quiet, --json, -k, -o/--output and --device are spelled and parsed the same in every
    command that has them (one definition each, in `epg.cli.args`)."""

    def test_each_shared_flag_has_one_spelling_and_meaning(self) -> None:
        spellings = {"-q": ["-q", "--quiet"], "--quiet": ["-q", "--quiet"], "-o": ["-o", "--output"],
                     "--output": ["-o", "--output"], "--json": ["--json"], "-k": ["-k"],
                     "--device": ["--device"]}
        seen = set()
        for path, parser in leaf_parsers(make_parser()):
            for action in parser._actions:
                shared = [o for o in action.option_strings if o in spellings]
                if not shared or (path == ("demo",) and shared[0] == "-o"):
                    continue
                where = f"epg {' '.join(path)} {shared[0]}"
                seen.add(shared[0])
                spelled = [o for o in action.option_strings if not (shared[0] in ("-o", "--output")
                                                                    and o in OUTPUT_ALIASES)]
                assert spelled == spellings[shared[0]], where
                if shared[0] in ("-q", "--json"):
                    assert isinstance(action, argparse._StoreTrueAction), where
                if shared[0] == "-k":
                    assert getattr(action.type, "__name__", "") == "integer", where
                if shared[0] == "--device":
                    assert action.default is None and "EPG_DEVICE" in (action.help or ""), where
        assert seen == {"-q", "-o", "--json", "-k", "--device"}

    def test_commands_that_print_progress_can_be_quiet(self) -> None:
        flags = {path: {o for a in p._actions for o in a.option_strings}
                 for path, p in leaf_parsers(make_parser())}
        for path in [("build",), ("demo",), ("world", "generate"), ("eval", "reloc"), ("fit-vocab",),
                     ("compress",), ("weights", "download")]:
            assert "-q" in flags[path], path


class TestNumericFlags:
    def test_the_flags_are_found(self) -> None:
        assert len(FLAGS) >= 30
        assert {p for p, _, _ in FLAGS} >= {("build",), ("cloud",), ("locate",), ("ask",), ("view",)}

    def test_every_numeric_flag_uses_the_validation_layer(self) -> None:
        raw = [(p, a.option_strings) for p, parser in leaf_parsers(make_parser())
               for a in parser._actions if a.option_strings and a.type in (int, float)]
        assert not raw, f"flags parsed by bare int/float: {raw}"

    @pytest.mark.parametrize(("path", "flag", "n", "value"), CASES)
    def test_value(self, path: tuple[str, ...], flag: str, n: int, value: str, data: dict[str, str],
                   tmp_path: Path, capsys: pytest.CaptureFixture[str], words_registered: None) -> None:
        argv = [*base_argv(path, data, tmp_path), f"{flag}={','.join([value] * n)}"]
        if os.environ.get("EPG_FUZZ_ISOLATE"):  # measuring older code, which may hang or crash
            try:
                result = run_cli(*argv, timeout=60)
            except subprocess.TimeoutExpired:
                pytest.fail(f"epg {' '.join(argv)} ran for more than 60 s")
            rc, err = result.returncode, result.stderr.decode("utf-8", "replace")
        else:
            rc, err = run_main(argv, capsys)
        assert_clean(rc, err, (0, 1, 2) if path == ("navigate",) else (0, 2))
        assert INTERNAL not in err


FIELDS = {
    "epg.geometry.grid:GridConfig": ["dl", "dtheta_deg", "dphi_deg"],
    "epg.mapping.builder:BuildConfig": ["min_revisit_s", "edge_max_angle_deg", "prior_fit_frames"],
    "epg.tasks.relocalize:BundleConfig": ["k_b", "k_c", "sigma_xyz", "sigma_ang_deg", "modes", "stride"],
    "epg.geometry.visibility:VisibilityConfig": ["max_range", "near", "zbuffer_cell", "reference_depth",
                                                 "splat", "tolerance"],
}
NUMBERS = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10, 10**20)
           | st.sampled_from([0, -1, math.nan, math.inf, 1e300, -0.0]))


def _class(spec: str) -> type:
    import importlib

    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)


class TestConfigs:
    @pytest.mark.parametrize(("spec", "field"), [(c, f) for c, fs in FIELDS.items() for f in fs])
    @settings(max_examples=25, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(value=NUMBERS)
    def test_field_is_valid_or_refused_by_name(self, spec: str, field: str, value: float) -> None:
        cls = _class(spec)
        try:
            config = cls(**{field: value})
        except ValueError as exc:
            assert field in str(exc), str(exc)
            return
        stored = getattr(config, field)
        assert math.isfinite(stored) and stored >= 0, f"{cls.__name__}({field}={value!r}) accepted"

    @pytest.mark.parametrize("field", ["fx", "fy", "width", "height"])
    @settings(max_examples=25, deadline=None, derandomize=True)
    @given(value=NUMBERS)
    def test_intrinsics(self, field: str, value: float) -> None:
        from epg.geometry.camera import Intrinsics

        values = {"fx": 40.0, "fy": 40.0, "cx": 32.0, "cy": 24.0, "width": 64, "height": 48, field: value}
        try:
            intr = Intrinsics(**values)
        except ValueError as exc:
            assert field in str(exc)
            return
        assert getattr(intr, field) > 0 and math.isfinite(getattr(intr, field))
        if field in ("width", "height"):
            assert getattr(intr, field) <= 65535

    def test_build_config_names_the_grid_field(self) -> None:
        from epg.geometry.grid import GridConfig

        with pytest.raises(ValueError, match="dl"):
            GridConfig(dl=-1)


class TestInternalError:
    def test_a_bug_is_one_line_and_exit_1(self, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
        from epg.cli import info_cmd

        def broken(args: argparse.Namespace) -> int:
            raise RuntimeError("boom \x1b[31mred")

        monkeypatch.setattr(info_cmd, "run", broken)
        monkeypatch.delenv("EPG_DEBUG", raising=False)
        rc, err = run_main(["info", "x.epg"], capsys)
        lines = err.strip().splitlines()
        assert rc == 1 and len(lines) == 1, err
        assert lines[0].startswith("epg: internal error: RuntimeError: boom") and "EPG_DEBUG=1" in lines[0]
        assert "\x1b" not in err

    def test_debug_shows_the_traceback(self, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
        from epg.cli import info_cmd

        monkeypatch.setattr(info_cmd, "run", lambda args: 1 / 0)
        monkeypatch.setenv("EPG_DEBUG", "1")
        rc, err = run_main(["info", "x.epg"], capsys)
        assert rc == 1 and "Traceback" in err and "ZeroDivisionError" in err


class TestView:
    @pytest.mark.parametrize("port", ["99999", "-1", "65536", "nan"])
    def test_bad_port_exits(self, data: dict[str, str], port: str) -> None:
        result = run_cli("view", data["MAP"], f"--port={port}", timeout=30)
        assert_clean(result.returncode, result.stderr, (2,))

    @pytest.mark.parametrize("host", ["256.1.1.1", "not a host"])
    def test_server_that_cannot_start_exits(self, data: dict[str, str], host: str) -> None:
        pytest.importorskip("viser")
        result = run_cli("view", data["MAP"], "--host", host, "--port", "0", timeout=30)
        assert_clean(result.returncode, result.stderr, (2,))



@pytest.fixture(scope="module")
def lifelong(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A map, a later session of its place, the map updated twice, a trajectory of the whole walk
    (both sessions), odd trajectories, and a session of another place (synthetic place fields:
    no images, built in a second)."""
    import numpy as np
    from places import FieldEncoder, build, walk

    from epg.graph.storage import load_map, save_map
    from epg.mapping.revisit import update_map

    root = tmp_path_factory.mktemp("lifelong")
    first = walk(1800, 1, name="first", rows=slice(0, 1200))
    graph = build(first, FieldEncoder(0))
    session = build(walk(1800, 1, name="later", rows=slice(600, 1800)), FieldEncoder(0))
    save_map(graph, root / "map.epg")
    save_map(session, root / "session.epg")
    save_map(build(walk(1800, 3, name="other"), FieldEncoder(0, dim=24)), root / "other.epg")
    once, _ = update_map(graph, session, 100.0)
    save_map(once, root / "once.epg")
    save_map(update_map(load_map(root / "once.epg"), load_map(root / "session.epg"), 200.0)[0],
             root / "twice.epg")
    table = walk(1800, 1, name="whole").pose_table()
    rows = [" ".join(f"{v:.9f}" for v in (t, *T[:3, 3], *rotation_quat(T))) for t, T in
            zip(table.timestamps, table.poses)]
    (root / "trajectory.tum").write_text("\n".join(rows) + "\n")
    (root / "one.tum").write_text(rows[0] + "\n")
    (root / "nan.tum").write_text("\n".join([*rows[:3], "5.0 nan 0 0 0 0 0 1", *rows[3:]]) + "\n")
    shifted = [" ".join([f"{float(r.split()[0]) + 1e6:.6f}", *r.split()[1:]]) for r in rows]
    (root / "other-clock.tum").write_text("\n".join(shifted) + "\n")
    (root / "notes.txt").write_text("not a map\n")
    assert np.isfinite(table.poses).all()
    return {p.stem: p for p in root.iterdir()}


def rotation_quat(T: object) -> list[float]:
    from scipy.spatial.transform import Rotation
    return [float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat()]  # type: ignore[index]


def lifelong_case(name: str, argv: list[str]) -> object:
    return pytest.param(argv, id=name)


LIFELONG_REFUSED = [
    lifelong_case("update -o its map", ["update", "{map}", "{session}", "-o", "{map}"]),
    lifelong_case("update -o its session", ["update", "{map}", "{session}", "-o", "{session}"]),
    lifelong_case("update -o a link to its map", ["update", "{map}", "{session}", "-o", "{link}"]),
    lifelong_case("update twice, stamp before the last", ["update", "{twice}", "{session}", "-o", "{out}",
                                                          "--stamp", "150"]),
    lifelong_case("update another place", ["update", "{map}", "{other}", "-o", "{out}"]),
    lifelong_case("update a text file", ["update", "{notes}", "{session}", "-o", "{out}"]),
    lifelong_case("update into a read-only folder", ["update", "{map}", "{session}", "-o", "{locked}"]),
    lifelong_case("merge -o its input", ["merge", "{map}", "{session}", "-o", "{session}"]),
    lifelong_case("correct -o its map", ["correct", "{map}", "{trajectory}", "-o", "{map}"]),
    lifelong_case("correct one pose", ["correct", "{map}", "{one}", "-o", "{out}"]),
    lifelong_case("correct a NaN pose", ["correct", "{map}", "{nan}", "-o", "{out}"]),
    lifelong_case("correct another clock", ["correct", "{map}", "{other-clock}", "-o", "{out}"]),
    lifelong_case("correct an updated map with one pose", ["correct", "{twice}", "{one}", "-o", "{out}"]),
    lifelong_case("align a text file", ["align", "{notes}", "--to", "{map}"]),
    lifelong_case("align to a missing map", ["align", "{session}", "--to", "{missing}"]),
    lifelong_case("align another place", ["align", "{other}", "--to", "{map}"]),
    lifelong_case("changes of a text file", ["changes", "{notes}"]),
    lifelong_case("changes since nan", ["changes", "{twice}", "--since", "nan"]),
]


class TestLifelongCommands:
    """update, merge, correct, align and changes on odd inputs: exit 2 with one line, no
    traceback, no output written and no input changed; read-only inputs and maps updated twice
    work."""

    @staticmethod
    def paths(lifelong: dict[str, Path], tmp_path: Path) -> dict[str, str]:
        link = tmp_path / "link.epg"
        link.symlink_to(lifelong["map"])
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o555)
        return {k: str(v) for k, v in lifelong.items()} | {
            "link": str(link), "out": str(tmp_path / "out.epg"), "locked": str(locked / "out.epg"),
            "missing": str(tmp_path / "missing.epg")}

    @staticmethod
    def run(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
        capsys.readouterr()
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = int(exc.code or 0)
        return rc, capsys.readouterr().err

    @pytest.mark.parametrize("argv", LIFELONG_REFUSED)
    def test_refused_in_one_line_and_nothing_changes(self, argv: list[str], lifelong: dict[str, Path],
                                                     tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        if os.geteuid() == 0 and "{locked}" in argv:
            pytest.skip("root writes into a read-only folder")
        paths = self.paths(lifelong, tmp_path)
        before = {p: p.read_bytes() for p in lifelong.values()}
        rc, err = self.run([a.format(**paths) for a in argv], capsys)
        assert rc == 2, err
        assert_clean(rc, err, (2,))
        assert len([line for line in err.splitlines() if line.strip()]) == 1, err
        assert {p: p.read_bytes() for p in lifelong.values()} == before
        assert not (tmp_path / "out.epg").exists()

    def test_read_only_inputs_and_maps_updated_twice_work(self, lifelong: dict[str, Path], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture) -> None:
        inputs = [tmp_path / "twice.epg", tmp_path / "session.epg", tmp_path / "trajectory.tum"]
        for source, target in zip((lifelong["twice"], lifelong["session"], lifelong["trajectory"]), inputs):
            shutil.copyfile(source, target)
            target.chmod(0o444)
        before = {p: p.read_bytes() for p in inputs}
        twice, session, trajectory = (str(p) for p in inputs)
        for argv in (["update", twice, session, "-o", str(tmp_path / "u.epg"), "--stamp", "300"],
                     ["update", str(tmp_path / "u.epg"), session, "-o", str(tmp_path / "v.epg"),
                      "--stamp", "400"],
                     ["changes", str(tmp_path / "v.epg"), "--since", "300", "--json"],
                     ["correct", twice, trajectory, "-o", str(tmp_path / "c.epg"), "--no-source"],
                     ["merge", twice, session, "-o", str(tmp_path / "m.epg")]):
            rc, err = self.run(argv, capsys)
            assert rc == 0, (argv, err)
            assert_clean(rc, err, (0,))
        assert {p: p.read_bytes() for p in inputs} == before
