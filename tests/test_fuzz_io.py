"""Files in and out: outputs never destroy what they must not (devices, FIFOs, inputs, a full
disk), images are read by bytes (any file name), readers refuse bad numbers and depth types,
degenerate results are errors, and the LLM client is bounded."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from hardening import (
    CAMERA,
    add_word_embeddings,
    assert_clean,
    assert_one_line_error,
    build_small_map,
    crashed_live_map,
    flip_byte,
    png_bytes,
    run_cli,
    write_bytes,
    write_dataset,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from epg.cli.main import main
from epg.errors import DatasetError, EpgError
from epg.graph.storage import verify_map

FUZZ = settings(max_examples=30, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("io")
    write_dataset(root / "ds", n=40, depth=True)
    plain = build_small_map(root / "ds", root / "plain.epg")
    return {"root": root, "DS": root / "ds", "MAP": add_word_embeddings(plain, root / "text.epg"),
            "IMG": next((root / "ds" / "images").iterdir())}


@pytest.fixture
def words_registered(monkeypatch: pytest.MonkeyPatch) -> None:
    from fakes import WordEncoder

    from epg.encoders import base

    real = base.registered_encoders
    monkeypatch.setattr(base, "registered_encoders", lambda: {**real(), "words": WordEncoder})


def run_main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    return rc, capsys.readouterr().err


# --------------------------------------------------------------------------- outputs

def output_commands(d: dict[str, Path]) -> dict[str, Callable[[str], list[str]]]:
    """Every command that writes a file, with the output as the argument."""
    return {
        "build": lambda o: ["build", str(d["DS"]), "-o", o, "--quiet"],
        "merge": lambda o: ["merge", str(d["MAP"]), str(d["MAP"]), "-o", o],
        "cloud": lambda o: ["cloud", str(d["DS"]), "-o", o, "--voxel", "0.1"],
        "fit-vocab": lambda o: ["fit-vocab", str(d["DS"]), "-o", o, "--localization", "rootsift-vlad",
                                "--images", "4"],
        "query --save-grid": lambda o: ["query", str(d["MAP"]), "--image", str(d["IMG"]), "--save-grid", o],
        "navigate --plot": lambda o: ["navigate", str(d["MAP"]), "the cat", "--from=0,0,0", "--plot", o],
        "view --html": lambda o: ["view", str(d["MAP"]), "--html", o],
    }


SUFFIX = {"build": ".epg", "merge": ".epg", "cloud": ".npz", "fit-vocab": ".safetensors",
          "query --save-grid": ".png", "navigate --plot": ".png", "view --html": ".html"}
COMMANDS = list(SUFFIX)


def leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


@contextlib.contextmanager
def fifo_with_reader(folder: Path, suffix: str) -> Iterator[tuple[Path, list[bytes]]]:
    """A FIFO with a reader draining it, so a writer that wrongly opens it cannot block."""
    path = folder / f"pipe{suffix}"
    os.mkfifo(path)
    read: list[bytes] = []
    stop = threading.Event()

    def drain() -> None:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        try:
            while not stop.is_set():
                with contextlib.suppress(BlockingIOError):
                    chunk = os.read(fd, 65536)
                    if chunk:
                        read.append(chunk)
                time.sleep(0.01)
        finally:
            os.close(fd)

    thread = threading.Thread(target=drain, daemon=True)
    thread.start()
    try:
        yield path, read
    finally:
        stop.set()
        thread.join(5)


def character_device(folder: Path) -> Path:
    """A character device to write to: a private null device when root (never the real
    /dev/null, which a broken writer running as root would replace), else /dev/null (which a
    user cannot replace)."""
    if os.geteuid() != 0:
        return Path("/dev/null")
    path = folder / "null.dev"
    os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    return path


class TestOutputRefusals:
    @pytest.mark.parametrize("command", COMMANDS)
    def test_character_device(self, command: str, data: dict[str, Path], tmp_path: Path,
                              capsys: pytest.CaptureFixture[str], words_registered: None) -> None:
        device = character_device(tmp_path)
        rc, err = run_main(output_commands(data)[command](str(device)), capsys)
        assert stat.S_ISCHR(os.stat(device).st_mode), "the device was replaced by a regular file"
        assert_clean(rc, err, (2,))
        assert str(device) in err

    @pytest.mark.parametrize("command", COMMANDS)
    def test_fifo(self, command: str, data: dict[str, Path], tmp_path: Path, words_registered: None,
                  capsys: pytest.CaptureFixture[str]) -> None:
        with fifo_with_reader(tmp_path, SUFFIX[command]) as (fifo, read):
            rc, err = run_main(output_commands(data)[command](str(fifo)), capsys)
        assert stat.S_ISFIFO(os.stat(fifo).st_mode), "the FIFO was replaced by a regular file"
        assert_clean(rc, err, (2,))
        assert "FIFO" in err and not read

    @pytest.mark.parametrize("command", COMMANDS)
    def test_proc(self, command: str, data: dict[str, Path], words_registered: None,
                  capsys: pytest.CaptureFixture[str]) -> None:
        rc, err = run_main(output_commands(data)[command](f"/proc/x{SUFFIX[command]}"), capsys)
        assert_clean(rc, err, (2,))
        assert "/proc/x" in err

    @pytest.mark.parametrize("command", ["cloud", "query --save-grid", "navigate --plot", "view --html"])
    def test_unknown_extension(self, command: str, data: dict[str, Path], tmp_path: Path,
                               words_registered: None, capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "out.txt"
        rc, err = run_main(output_commands(data)[command](str(out)), capsys)
        assert_clean(rc, err, (2,))
        assert "out.txt" in err and not out.exists() and not leftovers(tmp_path)

    def test_dataset_file_as_map(self, tmp_path: Path) -> None:
        ds = Path(os.fsdecode(write_dataset(tmp_path / "ds", n=20)))
        before = (ds / "poses.csv").read_bytes()
        assert_one_line_error(run_cli("build", str(ds), "-o", str(ds / "poses.csv")), "poses.csv")
        assert (ds / "poses.csv").read_bytes() == before

    def test_input_map_as_output(self, data: dict[str, Path], tmp_path: Path) -> None:
        a = tmp_path / "a.epg"
        shutil.copy(data["MAP"], a)
        before = a.read_bytes()
        assert_one_line_error(run_cli("merge", str(a), str(data["MAP"]), "-o", str(a)), "input")
        assert a.read_bytes() == before

    def test_query_image_as_contact_sheet(self, data: dict[str, Path], tmp_path: Path,
                                          words_registered: None, capsys: pytest.CaptureFixture[str]) -> None:
        image = tmp_path / "q.png"
        shutil.copy(data["IMG"], image)
        before = image.read_bytes()
        argv = ["query", str(data["MAP"]), "--image", str(image), "--save-grid", str(image)]
        rc, err = run_main(argv, capsys)
        assert_clean(rc, err, (2,))
        assert image.read_bytes() == before

    def test_rebuilding_a_map_inside_the_dataset_is_allowed(self, tmp_path: Path) -> None:
        ds = Path(os.fsdecode(write_dataset(tmp_path / "ds", n=20)))
        for _ in range(2):
            assert main(["build", str(ds), "-o", str(ds / "map.epg"), "--quiet"]) == 0


def root_only() -> None:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")


@contextlib.contextmanager
def tmpfs(where: Path, size: str, read_only: bool = False) -> Iterator[Path]:
    where.mkdir()
    options = f"size={size}" + (",ro" if read_only else "")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True)
    if done.returncode:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)
        where.rmdir()


class TestWriteFailures:
    @pytest.mark.parametrize("command", COMMANDS)
    def test_read_only_folder(self, command: str, data: dict[str, Path], tmp_path: Path,
                              words_registered: None, capsys: pytest.CaptureFixture[str]) -> None:
        root_only()
        with tmpfs(tmp_path / "ro", "1m", read_only=True) as ro:
            rc, err = run_main(output_commands(data)[command](str(ro / f"out{SUFFIX[command]}")), capsys)
            assert_clean(rc, err, (2,))
            assert "Read-only" in err

    @pytest.mark.parametrize("command", ["build", "merge", "cloud", "query --save-grid", "view --html"])
    def test_full_disk_keeps_the_old_file(self, command: str, data: dict[str, Path], tmp_path: Path,
                                          words_registered: None, capsys: pytest.CaptureFixture[str]) -> None:
        root_only()
        with tmpfs(tmp_path / "full", "64k") as full:
            out = full / f"out{SUFFIX[command]}"
            out.write_bytes(b"the previous good file")
            filler = full / "filler"
            with contextlib.suppress(OSError), open(filler, "wb") as f:
                while True:
                    f.write(b"\0" * 4096)
                    f.flush()
            rc, err = run_main(output_commands(data)[command](str(out)), capsys)
            assert_clean(rc, err, (2,))
            assert out.read_bytes() == b"the previous good file"
            assert not leftovers(full), leftovers(full)
            assert "space" in err


class TestTemporaryFiles:
    def test_umask_is_honoured(self, data: dict[str, Path], tmp_path: Path) -> None:
        old = os.umask(0o027)
        try:
            out = tmp_path / "m.epg"
            assert main(["merge", str(data["MAP"]), str(data["MAP"]), "-o", str(out)]) == 0
        finally:
            os.umask(old)
        assert stat.S_IMODE(out.stat().st_mode) == 0o640

    def test_kill_9_during_a_write_is_cleaned_by_the_next_write(self, data: dict[str, Path],
                                                                tmp_path: Path) -> None:
        from epg.io.atomic import TEMP_PREFIX

        script = ("import sys, time\nfrom epg.io.atomic import atomic_output\n"
                  "with atomic_output(sys.argv[1]) as tmp:\n"
                  "    tmp.write_bytes(b'x' * 100000)\n    print('writing', flush=True)\n"
                  "    time.sleep(60)\n")
        child = subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "a.epg")],
                                 stdout=subprocess.PIPE, env={**os.environ})
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == b"writing"
            stale = [p for p in tmp_path.iterdir() if p.name.startswith(TEMP_PREFIX)]
            assert len(stale) == 1 and stale[0].name.endswith(".a.epg")
            live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
            kept = tmp_path / f"{TEMP_PREFIX}{live.pid}-0000.other.epg"
            kept.write_bytes(b"a live writer's file")
            child.kill()
            child.wait(10)
            assert main(["merge", str(data["MAP"]), str(data["MAP"]), "-o", str(tmp_path / "b.epg")]) == 0
            assert not stale[0].exists() and kept.exists()
            live.kill()
            live.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(10)

    def test_failure_removes_the_temporary_file(self, tmp_path: Path) -> None:
        from epg.io.atomic import atomic_output

        with pytest.raises(RuntimeError), atomic_output(tmp_path / "x.png") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError
        assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- images and readers

NAMES = st.binary(min_size=1, max_size=12).filter(lambda b: b"/" not in b and b"\0" not in b
                                                  and b not in (b".", b".."))


class TestImageNames:
    @settings(max_examples=8, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(name=NAMES)
    def test_build_with_any_image_and_folder_name(self, tmp_path_factory: pytest.TempPathFactory,
                                                  name: bytes) -> None:
        root = os.fsencode(tmp_path_factory.mktemp("names")) + b"/ds" + name.replace(b".", b"_")
        write_dataset(root, n=12, image_name=name)
        result = run_cli(b"build", root, b"-o", root + b"/m.epg", b"--quiet", timeout=120)
        assert_clean(result.returncode, result.stderr, (0,))

    def test_query_image_with_non_utf8_name(self, data: dict[str, Path], tmp_path: Path) -> None:
        image = os.fsencode(tmp_path) + b"/img\xff.png"
        write_bytes(image, data["IMG"].read_bytes())
        result = run_cli(b"query", os.fsencode(data["MAP"]), b"--image", image, b"--json")
        assert_clean(result.returncode, result.stderr, (0,))

    def test_contact_sheet_to_non_utf8_name(self, data: dict[str, Path], tmp_path: Path) -> None:
        sheet = os.fsencode(tmp_path) + b"/sheet\xfe.png"
        result = run_cli(b"query", os.fsencode(data["MAP"]), b"--image", os.fsencode(data["IMG"]),
                         b"--save-grid", sheet)
        assert_clean(result.returncode, result.stderr, (0,))
        assert os.path.getsize(sheet) > 100


class TestImageFiles:
    @FUZZ
    @given(cut=st.floats(0, 0.99))
    def test_truncated_or_empty_image(self, data: dict[str, Path], tmp_path: Path, cut: float) -> None:
        from epg.data.frame import read_rgb

        raw = data["IMG"].read_bytes()
        path = tmp_path / "t.png"
        path.write_bytes(raw[:int(cut * len(raw))])
        try:
            image = read_rgb(path)
        except DatasetError as exc:
            assert "t.png" in str(exc)
        else:
            assert image.ndim == 3

    def test_zero_byte_image_in_a_build(self, tmp_path: Path) -> None:
        ds = Path(os.fsdecode(write_dataset(tmp_path / "ds", n=20)))
        for image in (ds / "images").iterdir():
            image.write_bytes(b"")
        assert_one_line_error(run_cli("build", str(ds), "-o", str(tmp_path / "m.epg")), "empty")
        assert not (tmp_path / "m.epg").exists()

    @pytest.mark.parametrize(("dtype", "channels"), [(np.uint8, 1), (np.uint8, 3), (np.uint16, 3)])
    def test_wrong_depth_type(self, tmp_path: Path, dtype: type, channels: int) -> None:
        from epg.data.frame import read_depth

        shape = (48, 64) if channels == 1 else (48, 64, channels)
        path = tmp_path / "d.png"
        path.write_bytes(png_bytes(np.full(shape, 100, dtype)))
        with pytest.raises(DatasetError) as info:
            read_depth(path, 0.001)
        assert "16-bit" in str(info.value) or "one channel" in str(info.value)

    def test_eight_bit_depth_cloud_is_refused_naming_the_type(self, tmp_path: Path) -> None:
        ds = Path(os.fsdecode(write_dataset(tmp_path / "ds", n=20, depth=True)))
        for depth in (ds / "depth").iterdir():
            depth.write_bytes(png_bytes(np.full((48, 64), 100, np.uint8)))
        assert_one_line_error(run_cli("cloud", str(ds), "-o", str(tmp_path / "c.npz")), "uint16")


CAMERA_FIELDS = ["fx", "fy", "cx", "cy", "width", "height", "depth_scale"]


class TestCameraFile:
    @settings(max_examples=40, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(field=st.sampled_from(CAMERA_FIELDS),
           value=st.sampled_from([0, -1, -640, 1e12, 1e300, 0.5, "x", None, True, [1]])
           | st.floats(-1e3, 1e13))
    def test_bad_camera_values(self, tmp_path_factory: pytest.TempPathFactory, field: str,
                               value: object) -> None:
        from epg.data.folder import FolderSequence

        root = tmp_path_factory.mktemp("cam")
        write_dataset(root, n=3, depth=True, camera={**CAMERA, field: value})
        try:
            seq = FolderSequence(root)
        except DatasetError as exc:
            assert "camera.json" in str(exc)
            return
        intr = seq.intrinsics
        assert intr.fx > 0 and intr.fy > 0 and 0 < intr.width <= 65535 and 0 < intr.height <= 65535
        assert seq.frame(0).depth_scale > 0

    def test_poses_csv_with_a_byte_order_mark(self, tmp_path: Path) -> None:
        ds = Path(os.fsdecode(write_dataset(tmp_path / "ds", n=20, bom=True)))
        assert main(["build", str(ds), "-o", str(tmp_path / "m.epg"), "--quiet"]) == 0


class TestDegenerateResults:
    def test_all_poses_unusable_is_an_error(self, tmp_path: Path) -> None:
        ds = Path(os.fsdecode(write_dataset(tmp_path / "ds", n=20)))
        lines = (ds / "poses.csv").read_text().splitlines()
        rows = [lines[0]] + [",".join([*r.split(",")[:3], "nan", *r.split(",")[4:]]) for r in lines[1:]]
        (ds / "poses.csv").write_text("\n".join(rows) + "\n")
        assert_one_line_error(run_cli("build", str(ds), "-o", str(tmp_path / "m.epg")), "no nodes")
        assert not (tmp_path / "m.epg").exists()

    @pytest.mark.parametrize("frames", ["5000:6000", "30:40", "-5000:-4000"])
    def test_frames_past_the_end(self, data: dict[str, Path], tmp_path: Path, frames: str) -> None:
        assert_one_line_error(run_cli("build", str(data["DS"]), "-o", str(tmp_path / "m.epg"),
                                      f"--frames={frames}") if frames != "30:40" else
                              run_cli("build", str(data["DS"]), "-o", str(tmp_path / "m.epg"),
                                      "--frames=3000:3010"), "no nodes")

    @pytest.mark.parametrize("offset", ["nan,0,0", "0,inf,0", "1e300,0,0"])
    def test_merge_offset(self, data: dict[str, Path], tmp_path: Path, offset: str) -> None:
        result = run_cli("merge", str(data["MAP"]), str(data["MAP"]), "-o", str(tmp_path / "m.epg"),
                         f"--offset={offset}")
        assert_clean(result.returncode, result.stderr, (2,))
        assert not (tmp_path / "m.epg").exists()

    def test_merge_offset_in_python(self, data: dict[str, Path]) -> None:
        from epg.graph.storage import load_map
        from epg.mapping.merge import merge_maps

        graph = load_map(data["MAP"])
        with pytest.raises(ValueError, match="offset"):
            merge_maps(graph, graph, (float("nan"), 0.0, 0.0))

    def test_eval_reloc_with_no_query_left(self, data: dict[str, Path], tmp_path: Path) -> None:
        root = tmp_path / "protocol"
        root.mkdir()
        os.symlink(data["DS"], root / "walk1")
        write_dataset(root / "walk2", n=20, seed=1, shift=500.0)
        result = run_cli("eval", "reloc", "--protocol", "world", "--root", str(root), "--localization",
                         "color-histogram", "--methods", "simple", "--quiet")
        assert_one_line_error(result, "no query")


# --------------------------------------------------------------------------- the LLM client

class Server:
    """A local HTTP-ish server that answers with `reply(conn)` (bounded: it stops with the test)."""

    def __init__(self, reply: Callable[[socket.socket], None]) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.sock.settimeout(0.2)
        self.reply = reply
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.loop, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.sock.getsockname()[1]}/v1"

    def loop(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(2)
                with contextlib.suppress(OSError):
                    conn.recv(65536)
                    self.reply(conn)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def http_reply(body: bytes, length: int | None = None) -> bytes:
    n = len(body) if length is None else length
    return b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n" % n + body


def completion(content: object) -> bytes:
    return json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()


def trickle(conn: socket.socket) -> None:
    data = http_reply(completion("red backpack"))
    deadline = time.monotonic() + 6
    for byte in data:
        if time.monotonic() > deadline:
            return
        conn.sendall(bytes([byte]))
        time.sleep(0.3)


def huge(conn: socket.socket) -> None:
    conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\r\n")
    chunk = b"[" * 65536
    for _ in range(64):  # 4 MB, then stop
        conn.sendall(chunk)


BEHAVIOURS: dict[str, Callable[[socket.socket], None]] = {
    "trickle": trickle,
    "huge body": huge,
    "huge declared length": lambda c: c.sendall(http_reply(b"{}", 300_000_000)),
    "not HTTP": lambda c: c.sendall(b"SSH-2.0-OpenSSH_9.0\r\n" * 3),
    "short body": lambda c: c.sendall(http_reply(b'{"choi', 100)),
    "nested JSON": lambda c: c.sendall(http_reply(b"[" * 100_000 + b"]" * 100_000)),
    "HTTP 500": lambda c: c.sendall(b"HTTP/1.1 500 Oops\r\nContent-Length: 0\r\n\r\n"),
    "no completion": lambda c: c.sendall(http_reply(b'{"choices": []}')),
    "content not text": lambda c: c.sendall(http_reply(completion({"a": [1]}))),
    "empty answer": lambda c: c.sendall(http_reply(completion(" \n "))),
    "nothing": lambda c: None,
}


class TestLlmClient:
    @pytest.mark.parametrize("behaviour", list(BEHAVIOURS))
    def test_every_failure_is_one_line_within_the_deadline(self, behaviour: str) -> None:
        from epg.tasks.extract import extract_query_llm

        server = Server(BEHAVIOURS[behaviour])
        try:
            start = time.monotonic()
            with pytest.raises(EpgError) as info:
                extract_query_llm("where is my red backpack", server.url, timeout_s=1.5)
            assert time.monotonic() - start < 5.0  # timeout 1.5 s; the trickle alone holds 6 s
            assert "\n" not in str(info.value)
        finally:
            server.close()

    @pytest.mark.parametrize("behaviour", ["trickle", "not HTTP", "nested JSON", "huge body"])
    def test_ask_falls_back_to_the_rules(self, behaviour: str, data: dict[str, Path],
                                         words_registered: None, capsys: pytest.CaptureFixture[str]) -> None:
        server = Server(BEHAVIOURS[behaviour])
        try:
            start = time.monotonic()
            rc, err = run_main(["ask", str(data["MAP"]), "Where is my cat?", "--llm-url", server.url,
                                "--llm-timeout", "1", "--json"], capsys)
            assert time.monotonic() - start < 30.0  # the whole command, on a busy machine
        finally:
            server.close()
        assert_clean(rc, err, (0,))
        assert "rule-based" in err and len(err.strip().splitlines()) == 1

    @pytest.mark.parametrize("url", ["not a url", "ftp://x/v1", "http://", "http://host:99999/v1"])
    def test_bad_url_is_a_usage_error(self, data: dict[str, Path], url: str) -> None:
        result = run_cli("ask", str(data["MAP"]), "where is the cat", "--llm-url", url)
        assert_clean(result.returncode, result.stderr, (2,))

    @FUZZ
    @given(content=st.text(min_size=1, max_size=40))
    def test_answer_is_stripped_of_control_characters(self, content: str) -> None:
        from epg.tasks.extract import extract_query_llm

        payload = completion("\x1b[2J\x1b]0;pwned\x07" + content + "\x9b31m")
        server = Server(lambda c: c.sendall(http_reply(payload)))
        try:
            try:
                phrase = extract_query_llm("where is it", server.url, timeout_s=2)
            except EpgError:
                return
        finally:
            server.close()
        assert phrase and not any(ord(ch) < 32 or 0x7F <= ord(ch) <= 0x9F for ch in phrase), repr(phrase)


class TestPrintedText:
    @FUZZ
    @given(name=st.text(alphabet=st.characters(min_codepoint=0, max_codepoint=0x200), min_size=1,
                        max_size=20))
    def test_frame_paths_are_printed_without_escape_sequences(self, name: str) -> None:
        from epg.cli.search_args import hit_line
        from epg.tasks.query import QueryHit

        line = hit_line(1, QueryHit(0, 0.5, (0.0, 0.0, 0.0), 0.0, 0.0, "\x1b[31m" + name + "\x1b]0;t\x07"))
        assert not any(ord(ch) < 32 or 0x7F <= ord(ch) <= 0x9F for ch in line), repr(line)



# --------------------------------------------------------------------------- lifelong commands

@pytest.fixture(scope="module")
def crashed_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of a live map left by a crash (90 frames journalled, not folded)."""
    folder = tmp_path_factory.mktemp("crashed")
    crashed_live_map(folder, 90, seed=12)
    return folder


@pytest.fixture(scope="module")
def offline_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small map made by a build (not a live map), with the weight-free encoder."""
    from test_builder import walk_sequence

    from epg.encoders.histogram import ColorHistogramEncoder
    from epg.graph.storage import save_map
    from epg.mapping.builder import BuildConfig, SequenceInput, build_map

    encoders = {"localization": ColorHistogramEncoder()}
    graph, _ = build_map([SequenceInput(walk_sequence(60, seed=1))], encoders, BuildConfig(), progress=False)
    return save_map(graph, tmp_path_factory.mktemp("offline") / "walk.epg")


def copy_of(folder: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of a live map's folder: its map and its journal."""
    shutil.copytree(folder, tmp_path / "live")
    return tmp_path / "live" / "walk.epg", tmp_path / "live" / "walk.journal"


class TestLiveMapCommands:
    """Issue 35: `epg compact` and `epg changes` on what a careless operator gives them: exit 0
    or a one-line exit 2, and a journal is folded or kept, never deleted unfolded."""

    def test_compact_refuses_what_is_not_a_live_map(self, offline_map: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
        tum = tmp_path / "some.tum"
        tum.write_text("0 0 0 0 0 0 0 1\n")
        for path, needle in ((tum, "not an epg map"), (offline_map, "not a live map"),
                             (tmp_path / "none.epg", "no such map file")):
            rc, err = run_main(["compact", str(path)], capsys)
            assert_clean(rc, err, (2,))
            assert needle in err, err

    def test_compact_with_a_journal_folder(self, crashed_map: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
        path, journal = copy_of(crashed_map, tmp_path)
        journal.rename(tmp_path / "aside")
        journal.mkdir()
        rc, err = run_main(["compact", str(path)], capsys)
        assert_clean(rc, err, (2,))
        assert "not a regular file" in err and journal.is_dir()

    def test_changes_since_must_be_a_stamp(self, offline_map: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
        for since in ("-1", "nan", "1e308"):
            rc, err = run_main(["changes", str(offline_map), f"--since={since}"], capsys)
            assert_clean(rc, err, (2,))

    @settings(max_examples=8, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(where=st.floats(0.0, 0.999), flips=st.integers(1, 3))
    def test_compact_of_a_damaged_journal(self, crashed_map: Path, tmp_path_factory: pytest.TempPathFactory,
                                          capsys: pytest.CaptureFixture[str], where: float,
                                          flips: int) -> None:
        """Flipped bytes anywhere: exit 0 with the damage reported and the damaged journal kept
        aside, or (the session record hit) exit 2 with the journal as it was."""
        path, journal = copy_of(crashed_map, tmp_path_factory.mktemp("c"))
        size = journal.stat().st_size
        for k in range(flips):
            damaged = flip_byte(journal, int((where + 0.01 * k) % 1.0 * size))
        rc, err = run_main(["compact", str(path)], capsys)
        assert_clean(rc, err)
        if rc == 2:
            assert "session record" in err and journal.read_bytes() == damaged
            return
        aside = [p for p in path.parent.iterdir() if ".journal.damaged-" in p.name]
        assert not journal.exists() and verify_map(path).ok
        assert ("skipped" in err) == bool(aside), err
        assert not aside or aside[0].read_bytes() == damaged
