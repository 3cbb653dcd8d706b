"""`epg serve` against hostile and careless use, on the real server (uvicorn on 127.0.0.1, free
ports): map files changed under it (copied over, replaced, reloaded, SIGHUP), slow clients
beside normal ones, decompression bombs wherever an image enters, one slow map beside another,
and bad input that used to be a 500."""

from __future__ import annotations

import json
import mmap
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

import httpx
from hardening import add_word_embeddings, bomb_png, png_bytes, write_dataset

from epg.cli.main import main
from epg.data.folder import FolderSequence
from epg.errors import DatasetError, EpgError
from epg.graph.storage import load_map
from epg.serve.server import ServerThread, no_delay
from epg.serve.service import MapService

STARTUP_S = 180.0


def assert_error(reply: Any, status: int, contains: str = "") -> None:
    assert reply.status_code == status, reply.text
    body = reply.json()
    assert list(body) == ["error"] and "\n" not in body["error"] and "Traceback" not in body["error"]
    assert contains.lower() in body["error"].lower(), body["error"]


def build(dataset: Path, out: Path, *flags: str) -> Path:
    assert main(["build", str(dataset), "-o", str(out), "--quiet", "--dl", "0.5", "--semantic", "none",
                 "--localization", "color-histogram", *flags]) == 0
    return out


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("serve-hardening")
    small, large = root / "small", root / "large"
    write_dataset(small, n=40, seed=0, depth=True)
    write_dataset(large, n=120, seed=1, depth=True)
    return {"small": small, "large": large}


@pytest.fixture(scope="module")
def maps(datasets: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two maps of different sizes (colour histograms, scene clouds) and the small one with the
    tests' word encoder for text."""
    out = tmp_path_factory.mktemp("maps")
    small = build(datasets["small"], out / "small.epg", "--scene-cloud")
    large = build(datasets["large"], out / "large.epg", "--scene-cloud")
    assert len(load_map(large)) > len(load_map(small)) and large.stat().st_size > small.stat().st_size
    words = add_word_embeddings(small, out / "words.epg")
    return {"small": small, "large": large, "words": words}


@pytest.fixture(scope="module")
def words_registered() -> Iterator[None]:
    from fakes import WordEncoder

    from epg.encoders import base

    real = base.registered_encoders
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(base, "registered_encoders", lambda: {**real(), "words": WordEncoder})
        yield


@pytest.fixture(scope="module")
def service(maps: dict[str, Path], words_registered: None) -> MapService:
    return MapService({"words": maps["words"]})


@pytest.fixture(scope="module")
def client(service: MapService) -> Iterator[httpx.Client]:
    with ServerThread(service) as running, httpx.Client(base_url=running.url, timeout=60) as c:
        yield c


def image_of(dataset: Path, index: int = 0) -> bytes:
    return sorted((dataset / "images").iterdir())[index].read_bytes()


def image_query(client: httpx.Client, name: str, image: bytes) -> httpx.Response:
    return client.post("/api/query", data={"map": name, "k": "3"},
                       files={"image": ("q.png", image, "image/png")})


# ---- map files changed under the server ------------------------------------------------------

@contextmanager
def epg_serve(tmp_path: Path, *specs: str) -> Iterator[tuple[subprocess.Popen[str], str, Path]]:
    """`epg serve SPECS --port 0` in a child process: (process, url, its stderr file); stopped
    (then killed, by pid) on leaving."""
    log = tmp_path / "serve.log"
    with open(log, "w") as err:
        process = subprocess.Popen([sys.executable, "-m", "epg.cli.main", "serve", *specs, "--port", "0"],
                                   stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        assert process.stdout is not None
        ready, _, _ = select.select([process.stdout], [], [], STARTUP_S)
        line = process.stdout.readline() if ready else ""
        match = re.search(r"http://127\.0\.0\.1:\d+", line)
        assert match, line + log.read_text()
        yield process, match.group(0), log
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def served_entry(client: httpx.Client, name: str) -> dict[str, Any]:
    entries = {e["name"]: e for e in client.get("/api/maps").json()}
    return entries[name]


def assert_serves(client: httpx.Client, name: str, nodes: int, image: bytes) -> None:
    """Every kind of read answers from a map of `nodes` nodes."""
    for _ in range(3):
        reply = image_query(client, name, image)
        assert reply.status_code == 200, reply.text
        assert all(0 <= hit["node"] < nodes for hit in reply.json()["results"])
        listed = client.get(f"/api/maps/{name}/nodes")
        assert listed.status_code == 200 and len(listed.json()["nodes"]) == nodes
        info = client.get(f"/api/maps/{name}")
        assert info.status_code == 200 and info.json()["nodes"] == nodes


class TestMapFileChanges:
    def test_copy_over_the_same_inode(self, maps: dict[str, Path], datasets: dict[str, Path],
                                      tmp_path: Path) -> None:
        """cp small.epg served.epg truncates the served file in place (SIGBUS on a memory
        map): the server keeps answering from the map it loaded and says the file changed."""
        served = tmp_path / "served.epg"
        shutil.copyfile(maps["large"], served)
        loaded_nodes, loaded_bytes = len(load_map(maps["large"])), served.stat().st_size
        inode = served.stat().st_ino
        with epg_serve(tmp_path, f"m={served}") as (process, url, _), \
                httpx.Client(base_url=url, timeout=60) as c:
            before = served_entry(c, "m")
            assert not before["stale"] and before["changed"] == [] and before["file_bytes"] == loaded_bytes
            shutil.copyfile(maps["small"], served)
            assert served.stat().st_ino == inode
            assert_serves(c, "m", loaded_nodes, image_of(datasets["large"]))
            entry = served_entry(c, "m")
            assert entry["stale"] and "size" in entry["changed"] and entry["nodes"] == loaded_nodes
            assert entry["file_bytes"] == loaded_bytes and entry["loaded_at"] == before["loaded_at"]
            assert c.get("/api/maps/m").json()["file_bytes"] == loaded_bytes
            assert process.poll() is None

    def test_larger_map_copied_over(self, maps: dict[str, Path], datasets: dict[str, Path],
                                    tmp_path: Path) -> None:
        served = tmp_path / "served.epg"
        shutil.copyfile(maps["small"], served)
        with epg_serve(tmp_path, f"m={served}") as (process, url, _), \
                httpx.Client(base_url=url, timeout=60) as c:
            shutil.copyfile(maps["large"], served)
            assert_serves(c, "m", len(load_map(maps["small"])), image_of(datasets["small"]))
            assert served_entry(c, "m")["stale"] and process.poll() is None

    def test_atomic_replace_then_reload(self, maps: dict[str, Path], datasets: dict[str, Path],
                                        tmp_path: Path) -> None:
        """mv new.epg served.epg: the answers and /api/maps/NAME stay the loaded map's (never its
        node count with the new file's size) until POST reload swaps the new one in; a file
        that does not load is refused with the reason and the loaded map stays."""
        served, new = tmp_path / "served.epg", tmp_path / "new.epg"
        shutil.copyfile(maps["large"], served)
        large_nodes, small_nodes = len(load_map(maps["large"])), len(load_map(maps["small"]))
        with epg_serve(tmp_path, f"m={served}") as (process, url, _), \
                httpx.Client(base_url=url, timeout=60) as c:
            shutil.copyfile(maps["small"], new)
            os.replace(new, served)
            info = c.get("/api/maps/m").json()
            assert (info["nodes"], info["file_bytes"]) == (large_nodes, maps["large"].stat().st_size)
            entry = served_entry(c, "m")
            assert entry["stale"] and "inode" in entry["changed"]
            reloaded = c.post("/api/maps/m/reload")
            assert reloaded.status_code == 200, reloaded.text
            assert reloaded.json()["nodes"] == small_nodes and not reloaded.json()["stale"]
            assert_serves(c, "m", small_nodes, image_of(datasets["small"]))
            info = c.get("/api/maps/m").json()
            assert (info["nodes"], info["file_bytes"]) == (small_nodes, served.stat().st_size)

            served.write_bytes(b"not a map at all" * 100)
            assert_error(c.post("/api/maps/m/reload"), 400, "kept the loaded map")
            assert_serves(c, "m", small_nodes, image_of(datasets["small"]))
            assert served_entry(c, "m")["stale"]
            assert_error(c.post("/api/maps/nope/reload"), 404, "nope")
            assert process.poll() is None

    def test_sighup_reloads_the_changed_maps(self, maps: dict[str, Path], tmp_path: Path) -> None:
        a, b = tmp_path / "a.epg", tmp_path / "b.epg"
        shutil.copyfile(maps["large"], a)
        shutil.copyfile(maps["large"], b)
        small_nodes, large_nodes = len(load_map(maps["small"])), len(load_map(maps["large"]))
        with epg_serve(tmp_path, f"a={a}", f"b={b}") as (process, url, log), \
                httpx.Client(base_url=url, timeout=60) as c:
            loaded_b = served_entry(c, "b")["loaded_at"]
            time.sleep(1.1)  # a reload shows as a later loaded_at (whole seconds)
            shutil.copyfile(maps["small"], a)
            process.send_signal(signal.SIGHUP)
            deadline = time.monotonic() + 120
            while served_entry(c, "a")["stale"] and time.monotonic() < deadline:
                time.sleep(0.2)
            entry = served_entry(c, "a")
            assert not entry["stale"] and entry["nodes"] == small_nodes
            assert served_entry(c, "b")["loaded_at"] == loaded_b
            assert served_entry(c, "b")["nodes"] == large_nodes
            assert process.poll() is None
        assert "map 'a' reloaded" in log.read_text() and "map 'b' unchanged" in log.read_text()


class TestReadMapWhole:
    def test_served_arrays_are_in_memory(self, service: MapService) -> None:
        graph = service.get("words").graph
        for array in (graph.positions, graph.embedding("localization"), graph.edges):
            chain = [array]
            while getattr(chain[-1], "base", None) is not None:
                chain.append(chain[-1].base)
            assert not any(isinstance(a, np.memmap | mmap.mmap) for a in chain)


def mapped_files(pid: int) -> set[str]:
    """The files process `pid` has memory-mapped, as /proc/PID/maps names them."""
    lines = Path(f"/proc/{pid}/maps").read_text().splitlines()
    return {parts[5] for parts in (line.split(None, 5) for line in lines) if len(parts) == 6}


def private_copies(pid: int, copies: Path) -> set[str]:
    """The unlinked private copies in `copies` that process `pid` maps."""
    return {f for f in mapped_files(pid) if f.startswith(str(copies)) and f.endswith(" (deleted)")}


def private_serve(tmp_path: Path, *specs: str) -> Any:
    """`epg_serve` serving every map from a private copy in tmp_path/copies."""
    return epg_serve(tmp_path, *specs, "--map-memory", "private-copy", "--copy-dir", str(tmp_path / "copies"))


@pytest.mark.skipif(not Path("/proc/self/maps").is_file(), reason="reads /proc/PID/maps")
class TestPrivateCopy:
    """--map-memory private-copy: the map is memory-mapped from an unlinked copy in a 0700
    folder of the server's, so a file copied over the given one cannot reach it."""

    def test_copy_over_the_same_inode(self, maps: dict[str, Path], datasets: dict[str, Path],
                                      tmp_path: Path) -> None:
        served, copies = tmp_path / "served.epg", tmp_path / "copies"
        copies.mkdir()
        shutil.copyfile(maps["large"], served)
        nodes = len(load_map(maps["large"]))
        with private_serve(tmp_path, f"m={served}") as (process, url, _), \
                httpx.Client(base_url=url, timeout=60) as c:
            [folder] = copies.iterdir()
            assert folder.stat().st_mode & 0o777 == 0o700 and [p.name for p in folder.iterdir()] == [".owner"]
            assert len(private_copies(process.pid, copies)) == 1
            assert str(served) not in mapped_files(process.pid)
            shutil.copyfile(maps["small"], served)
            assert_serves(c, "m", nodes, image_of(datasets["large"]))
            entry = served_entry(c, "m")
            assert entry["stale"] and "size" in entry["changed"] and entry["file"] == str(served)
            assert process.poll() is None
        assert list(copies.iterdir()) == []

    def test_reload_swaps_in_a_new_copy(self, maps: dict[str, Path], datasets: dict[str, Path],
                                        tmp_path: Path) -> None:
        served, new, copies = tmp_path / "served.epg", tmp_path / "new.epg", tmp_path / "copies"
        copies.mkdir()
        shutil.copyfile(maps["large"], served)
        with private_serve(tmp_path, f"m={served}") as (process, url, _), \
                httpx.Client(base_url=url, timeout=60) as c:
            [before] = private_copies(process.pid, copies)
            shutil.copyfile(maps["small"], new)
            os.replace(new, served)
            reloaded = c.post("/api/maps/m/reload")
            assert reloaded.status_code == 200, reloaded.text
            assert not reloaded.json()["stale"]
            assert_serves(c, "m", len(load_map(maps["small"])), image_of(datasets["small"]))
            deadline = time.monotonic() + 30
            while before in private_copies(process.pid, copies) and time.monotonic() < deadline:
                time.sleep(0.2)
            after = private_copies(process.pid, copies)
            assert len(after) == 1 and before not in after
            served.write_bytes(b"not a map at all" * 100)
            assert_error(c.post("/api/maps/m/reload"), 400, "kept the loaded map")
            [folder] = copies.iterdir()
            assert [p.name for p in folder.iterdir()] == [".owner"]

    def test_killed_server_leaves_nothing_past_the_next_start(self, maps: dict[str, Path],
                                                              tmp_path: Path) -> None:
        """SIGKILL after loading leaves the folder and its lock (the copy is unlinked); a copy
        left by a server killed while copying is removed with its folder at the next start."""
        copies = tmp_path / "copies"
        copies.mkdir()
        with private_serve(tmp_path, f"m={maps['small']}") as (process, _, _):
            process.kill()
            process.wait()
        [folder] = copies.iterdir()
        assert [p.name for p in folder.iterdir()] == [".owner"]
        abandoned = copies / "epg-private-dead"
        abandoned.mkdir()
        (abandoned / "copy-half.epg").write_bytes(b"half a map")
        with private_serve(tmp_path, f"m={maps['small']}") as (process, _, _):
            [mine] = copies.iterdir()
            assert mine not in (folder, abandoned)
        assert list(copies.iterdir()) == []


class TestPrivateCopyInProcess:
    def test_answers_equal_the_read_whole_ones(self, maps: dict[str, Path], datasets: dict[str, Path],
                                                words_registered: None, tmp_path: Path) -> None:
        answers = []
        for memory in ("read", "private-copy"):
            service = MapService({"m": maps["words"]}, map_memory=memory, copy_dir=tmp_path)
            with ServerThread(service) as running, httpx.Client(base_url=running.url, timeout=60) as c:
                answers.append([image_query(c, "m", image_of(datasets["small"], 3)).json(),
                                c.post("/api/ask", data={"map": "m", "text": "red chair"}).json(),
                                c.get("/api/maps/m/nodes").json(), c.get("/api/maps/m").json()])
            service.close()
        assert answers[0] == answers[1]
        assert list(tmp_path.iterdir()) == []

    def test_auto_copies_above_the_threshold(self, maps: dict[str, Path], tmp_path: Path) -> None:
        from epg.io.pages import file_mapping

        size_mb = maps["small"].stat().st_size / 1e6
        for limit, copied in ((size_mb * 2, False), (size_mb / 2, True)):
            service = MapService({"m": maps["small"]}, warm=False, read_whole_max_mb=limit, copy_dir=tmp_path)
            assert service.copied(maps["small"]) is copied
            assert (file_mapping(service.get("m").graph.positions) is not None) is copied
            assert service.get("m").graph.source.path == maps["small"]
            service.close()

    def test_a_held_folder_is_kept_and_a_changing_file_refused(self, maps: dict[str, Path], tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
        """A second server in the same parent leaves the first one's folder alone; a file
        written while it is copied is refused and its copy removed."""
        from epg.errors import MapFileError
        from epg.io import privatecopy

        first = privatecopy.PrivateCopies(tmp_path)
        second = privatecopy.PrivateCopies(tmp_path)
        assert first.root.is_dir() and second.root.is_dir()
        source = tmp_path / "m.epg"
        shutil.copyfile(maps["small"], source)
        real_copy = privatecopy.shutil.copyfile

        def copy_while_written(src: Path, dst: Path) -> None:
            real_copy(src, dst)
            with open(src, "ab") as f:
                f.write(b"more")

        monkeypatch.setattr(privatecopy.shutil, "copyfile", copy_while_written)
        with pytest.raises(MapFileError, match="changed while it was copied"), second.copy(source):
            pass
        assert [p.name for p in second.root.iterdir()] == [".owner"]
        first.close()
        second.close()
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m.epg"]

    def test_not_enough_space(self, maps: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
                              monkeypatch: pytest.MonkeyPatch) -> None:
        """A disk without room for the copy: one line and exit 2 at start, 400 on reload (the
        loaded map stays)."""
        from epg.io import privatecopy

        full = SimpleNamespace(total=1, used=1, free=1)
        service = MapService({"m": maps["small"]}, warm=False, map_memory="private-copy", copy_dir=tmp_path)
        monkeypatch.setattr(privatecopy.shutil, "disk_usage", lambda path: full)
        assert main(["serve", str(maps["small"]), "--port", "0", "--map-memory", "private-copy",
                     "--copy-dir", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "not enough space" in err and "Traceback" not in err, err
        with ServerThread(service) as running, httpx.Client(base_url=running.url, timeout=60) as c:
            assert_error(c.post("/api/maps/m/reload"), 400, "not enough space")
            assert c.get("/api/maps/m").json()["nodes"] == len(load_map(maps["small"]))
        service.close()
        assert list(tmp_path.iterdir()) == []


# ---- slow clients ----------------------------------------------------------------------------

def connect(port: int, source: str, payload: bytes) -> socket.socket:
    """A client socket from `source` (any 127.x address is this machine) that sent `payload`."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.settimeout(10)
    sock.bind((source, 0))
    sock.connect(("127.0.0.1", port))
    if payload:
        sock.sendall(payload)
    return sock


def wait_closed(sockets: list[socket.socket], timeout_s: float) -> dict[socket.socket, bytes]:
    """Read every socket until the server closes it or `timeout_s` passes: what each sent
    before closing (sockets still open are left out)."""
    received: dict[socket.socket, bytes] = {s: b"" for s in sockets}
    closed: dict[socket.socket, bytes] = {}
    deadline = time.monotonic() + timeout_s
    while len(closed) < len(sockets) and time.monotonic() < deadline:
        open_ = [s for s in sockets if s not in closed]
        ready, _, _ = select.select(open_, [], [], min(0.5, max(deadline - time.monotonic(), 0)))
        for s in ready:
            try:
                chunk = s.recv(65536)
            except OSError:
                chunk = b""
            if chunk:
                received[s] += chunk
            else:
                closed[s] = received[s]
    return closed


PARTIAL_HEADERS = b"GET /api/maps HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: "
PARTIAL_BODY = (b"POST /api/query HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: 100000\r\n\r\n{\"text\": \"")


def timed_requests(client: httpx.Client, image: bytes, count: int) -> list[float]:
    seconds = []
    for i in range(count):
        start = time.perf_counter()
        reply = client.get("/api/maps") if i % 2 else image_query(client, "words", image)
        seconds.append(time.perf_counter() - start)
        assert reply.status_code == 200, reply.text
    return seconds


class TestSlowClients:
    def test_headers_and_body_that_stop_are_dropped(self, service: MapService) -> None:
        with ServerThread(service, header_timeout_s=0.5, body_timeout_s=0.5) as running:
            silent = connect(running.port, "127.0.0.1", b"")
            headers = connect(running.port, "127.0.0.1", PARTIAL_HEADERS)
            body = connect(running.port, "127.0.0.1", PARTIAL_BODY)
            closed = wait_closed([silent, headers, body], 20)
            assert len(closed) == 3
            assert closed[silent].startswith(b"HTTP/1.1 408") and closed[headers].startswith(b"HTTP/1.1 408")
            assert closed[body].startswith(b"HTTP/1.1 408") and b"did not arrive" in closed[body]
            for s in (silent, headers, body):
                s.close()

    def test_a_client_holds_at_most_its_connections(self, service: MapService) -> None:
        with ServerThread(service, max_client_connections=4) as running, \
                httpx.Client(base_url=running.url, timeout=30) as c:
            held = [connect(running.port, "127.0.0.2", b"") for _ in range(4)]
            extra = connect(running.port, "127.0.0.2", b"")
            closed = wait_closed([extra], 20)
            assert closed.get(extra, b"").startswith(b"HTTP/1.1 503")
            assert b"4 connections" in closed[extra]
            assert wait_closed(held, 0.5) == {}  # the first four stay until their own timeout
            assert c.get("/api/maps").status_code == 200  # another client is served
            for s in (*held, extra):
                s.close()

    def test_slow_connections_make_room_at_the_connection_limit(self, service: MapService) -> None:
        """At the server's connection cap the oldest connection still waiting for headers is
        dropped for a new one (uvicorn alone answered every request 503 once slow connections
        filled its limit_concurrency)."""
        with ServerThread(service, max_connections=20) as running, \
                httpx.Client(base_url=running.url, timeout=30) as c:
            slow = [connect(running.port, f"127.0.0.{60 + i % 5}", PARTIAL_HEADERS) for i in range(20)]
            for _ in range(3):
                assert c.get("/api/maps").status_code == 200
            closed = wait_closed(slow, 5)
            assert slow[0] in closed and closed[slow[0]].startswith(b"HTTP/1.1 503")
            assert b"connection limit" in closed[slow[0]] and len(closed) <= 3
            for s in slow:
                s.close()

    def test_soak_normal_requests_beside_slow_clients(self, service: MapService,
                                                      datasets: dict[str, Path]) -> None:
        """210 slow connections (20 addresses with 10 each that stop mid-headers or mid-body, and
        one address opening 30, over its limit): every normal request succeeds meanwhile, every
        slow connection is dropped. Latencies printed beside an idle run."""
        image = image_of(datasets["small"])
        with ServerThread(service, header_timeout_s=2.0, body_timeout_s=2.0, max_client_connections=16) \
                as running, httpx.Client(base_url=running.url, timeout=30) as c:
            idle = timed_requests(c, image, 20)
            slow = [connect(running.port, f"127.0.0.{10 + a}", PARTIAL_HEADERS if i % 2 else PARTIAL_BODY)
                    for a in range(20) for i in range(10)]
            greedy = [connect(running.port, "127.0.0.50", b"") for _ in range(30)]
            busy = timed_requests(c, image, 20)
            closed = wait_closed(slow + greedy, 30)
            assert len(closed) == len(slow) + len(greedy)
            assert all(closed[s].startswith(b"HTTP/1.1 408") for s in slow)
            assert sum(closed[s].startswith(b"HTTP/1.1 503") for s in greedy) == 30 - 16
            assert timed_requests(c, image, 4)
            for s in slow + greedy:
                s.close()
        print(f"\nnormal requests idle: median {np.median(idle) * 1e3:.1f} ms, max {max(idle) * 1e3:.1f} ms;"
              f" beside 230 slow connections: median {np.median(busy) * 1e3:.1f} ms, "
              f"max {max(busy) * 1e3:.1f} ms")


# ---- decompression bombs ---------------------------------------------------------------------

class TestImageBombs:
    def test_api_refuses_by_the_header(self, client: httpx.Client, datasets: dict[str, Path]) -> None:
        bomb = bomb_png(20000, 20000, truncated=True)
        assert_error(image_query(client, "words", bomb), 400, "400,000,000 pixels, more than the limit")
        assert_error(client.post("/api/locate", files={"image": ("b.png", bomb, "image/png")}), 400,
                     "more than the limit")
        depth_bomb = {"image": ("q.png", image_of(datasets["small"]), "image/png"),
                      "depth": ("d.png", bomb, "image/png")}
        assert_error(client.post("/api/locate", files=depth_bomb), 400, "400,000,000 pixels")

    def test_cli_image_is_one_line(self, maps: dict[str, Path], tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
        path = tmp_path / "bomb.png"
        path.write_bytes(bomb_png(8000, 8000))
        capsys.readouterr()
        assert main(["query", str(maps["small"]), "--image", str(path)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and str(path) in err and "8000x8000" in err, err

    def test_library_reads_the_size_before_decoding(self, tmp_path: Path) -> None:
        from epg.io.images import MAX_IMAGE_PIXELS, decode_image_bytes, image_size, read_image_file

        assert image_size(bomb_png(8000, 6000, truncated=True)) == (8000, 6000)
        assert image_size(png_bytes(np.zeros((48, 64, 3), np.uint8))) == (64, 48)
        _, jpeg = cv2.imencode(".jpg", np.zeros((30, 50, 3), np.uint8))
        assert image_size(jpeg.tobytes()) == (50, 30)
        assert decode_image_bytes(jpeg.tobytes()).shape == (30, 50, 3)
        with pytest.raises(EpgError, match="more than the limit"):
            decode_image_bytes(bomb_png(7000, 7000))
        assert MAX_IMAGE_PIXELS < 7000 * 7000
        with pytest.raises(EpgError, match="limit"):
            decode_image_bytes(png_bytes(np.zeros((10, 20), np.uint8)), max_pixels=100)
        (tmp_path / "b.png").write_bytes(bomb_png(20000, 20000, truncated=True))
        with pytest.raises(DatasetError, match="400,000,000 pixels"):
            read_image_file(tmp_path / "b.png", error=DatasetError)
        with pytest.raises(EpgError, match="cannot decode"):
            decode_image_bytes(b"\x89PNG\r\n\x1a\n garbage")

    def test_bag_compressed_frames(self) -> None:
        pytest.importorskip("rosbags")
        from epg.data.rosbag import COMPRESSED, decode_colour

        data = np.frombuffer(bomb_png(20000, 20000, truncated=True), np.uint8)
        bomb = SimpleNamespace(format="png", data=data)
        with pytest.raises(ValueError, match="400,000,000 pixels"):
            decode_colour(COMPRESSED, bomb)
        frame = SimpleNamespace(format="png", data=np.frombuffer(png_bytes(np.zeros((48, 64, 3), np.uint8)),
                                                                  np.uint8))
        assert decode_colour(COMPRESSED, frame, (64, 48)).shape == (48, 64, 3)
        with pytest.raises(ValueError, match="camera_info is for 640x480"):
            decode_colour(COMPRESSED, frame, (640, 480))


# ---- one slow map beside others ----------------------------------------------------------------

class TestStarvation:
    def test_a_slow_map_starves_neither_other_maps_nor_reads(self, maps: dict[str, Path], tmp_path: Path,
                                                             datasets: dict[str, Path]) -> None:
        shutil.copyfile(maps["small"], tmp_path / "other.epg")
        two = MapService({"slow": maps["small"], "other": tmp_path / "other.epg"}, device="cpu")
        slow = two.get("slow")
        real_image = slow.search.image
        done: list[float] = []

        def sluggish(*args: Any, **kwargs: Any) -> Any:
            time.sleep(0.25)  # stands for an ICP refinement
            return real_image(*args, **kwargs)

        slow.search.image = sluggish  # type: ignore[method-assign]
        image = image_of(datasets["small"])
        limits = httpx.Limits(max_connections=100)
        with ServerThread(two) as running, \
                httpx.Client(base_url=running.url, timeout=120, limits=limits) as c:

            def slow_request(_: int) -> int:
                code = image_query(c, "slow", image).status_code
                done.append(time.monotonic())
                return code

            with ThreadPoolExecutor(60) as pool:
                futures = [pool.submit(slow_request, i) for i in range(60)]
                time.sleep(0.5)
                for request in (lambda: image_query(c, "other", image), lambda: c.get("/api/maps"),
                                lambda: c.get("/api/maps/other/nodes")):
                    assert request().status_code == 200
                finished_first = len(done)
                codes = [f.result() for f in futures]
        assert codes == [200] * 60
        assert finished_first <= 5, f"the other map waited for {finished_first} slow requests"

    def test_warm_up_prepares_calibration_and_icp(self, maps: dict[str, Path], tmp_path: Path,
                                                  words_registered: None,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
        """A request never calibrates the verdict or preprocesses the scene cloud: warm-up did
        (a map that stores no thresholds is calibrated then)."""
        from epg.graph.storage import save_map
        from epg.tasks import verdict

        graph = load_map(maps["words"], mmap=False)
        graph.build.pop(verdict.VERDICT_KEY, None)
        bare = save_map(graph, tmp_path / "bare.epg")
        served = MapService({"bare": bare}).get("bare")

        def no_calibration(*args: Any, **kwargs: Any) -> Any:
            raise AssertionError("calibrated during a request")

        monkeypatch.setattr(verdict, "calibrate", no_calibration)
        assert verdict.map_thresholds(served.graph) is not None
        assert served._refiner is not None

    def test_warm_up_prepares_codes_only_modalities(self, maps: dict[str, Path], datasets: dict[str, Path],
                                                     tmp_path: Path) -> None:
        """A map that keeps only codes (a 10 M-node map does) gets its index and encoder warmed,
        even when its sequences store no intrinsics (the format allows it); a codes-only
        modality whose encoder no server runs is served, and its queries get a one-line 400."""
        from epg.graph.codec import CodecSpec
        from epg.graph.compress import compress_graph
        from epg.graph.storage import save_map

        graph = compress_graph(load_map(maps["large"], mmap=False), CodecSpec(False, 8), force=True)
        assert "localization" in graph.codes and "localization" not in graph.embeddings
        for sequence in graph.sequences:
            sequence.pop("intrinsics", None)
        coded = save_map(graph, tmp_path / "coded.epg")
        graph.encoders["localization"] = graph.encoders["localization"] | {"name": "no-such-encoder"}
        unknown = save_map(graph, tmp_path / "unknown.epg")
        service = MapService({"coded": coded, "unknown": unknown})
        warmed = service.get("coded").search
        assert "localization" in warmed._indexes and "localization" in warmed._encoders
        image = image_of(datasets["large"])
        with ServerThread(service) as running, httpx.Client(base_url=running.url, timeout=60) as c:
            reply = image_query(c, "coded", image)
            assert reply.status_code == 200 and reply.json()["results"], reply.text
            assert_error(image_query(c, "unknown", image), 400, "no-such-encoder")
            assert c.get("/api/maps/unknown").status_code == 200


# ---- bad input that used to be a 500 ---------------------------------------------------------

def bundle_files(dataset: Path, count: int = 4) -> tuple[list[Any], list[list[list[float]]]]:
    seq = FolderSequence(dataset)
    files = [("images", (f"{i}.png", image_of(dataset, i), "image/png")) for i in range(count)]
    return files, [seq.frame(i).pose.tolist() for i in range(count)]


class TestBadInput:
    def test_locate_poses_that_are_not_rigid(self, client: httpx.Client, datasets: dict[str, Path]) -> None:
        files, poses = bundle_files(datasets["small"])
        good = client.post("/api/locate", data={"poses": json.dumps(poses)}, files=files)
        assert good.status_code == 200, good.text
        zeros = [[[0.0] * 4] * 4] * 4
        huge = [[[1e308] * 4] * 4] * 4
        far = [np.eye(4).tolist() for _ in range(4)]
        far[2][0][3] = 1e308
        scaled = [(np.diag([10.0, 10.0, 10.0, 1.0]) @ np.asarray(p)).tolist() for p in poses]
        huge_rotation = [np.diag([1e308, 1e308, 1e308, 1.0]).tolist()] * 4
        cases = ((zeros, "rigid"), (huge, "beyond"), (huge_rotation, "not orthonormal"), (far, "beyond"),
                 (scaled, "orthonormal"))
        for bad, message in cases:
            reply = client.post("/api/locate", data={"poses": json.dumps(bad)}, files=files)
            assert_error(reply, 400, message)
        deep = "[" * 100_000 + "]" * 100_000
        assert_error(client.post("/api/locate", data={"poses": deep}, files=files), 400, "poses")

    def test_navigate_start_must_be_finite_and_bounded(self, client: httpx.Client) -> None:
        start = '{"x": 0.5, "y": 0.5, "z": 0.0'
        for bad in ('"x": NaN', '"x": Infinity', '"x": -Infinity', '"x": 1e308'):
            body = '{"goal": 3, "from": {' + bad + ', "y": 0.5, "z": 0.0}}'
            reply = client.post("/api/navigate", content=body, headers={"content-type": "application/json"})
            assert_error(reply, 422, "from.x")
        for yaw in ("1e308", "NaN", "720"):
            body = '{"goal": 3, "from": ' + start + ', "yaw_deg": ' + yaw + "}}"
            reply = client.post("/api/navigate", content=body, headers={"content-type": "application/json"})
            assert_error(reply, 422, "yaw_deg")
        start_pose = {"x": 0.5, "y": 0.5, "z": 0.0, "yaw_deg": 90}
        ok = client.post("/api/navigate", json={"goal": 3, "from": start_pose})
        assert ok.status_code == 200, ok.text

    def test_text_without_words(self, client: httpx.Client) -> None:
        assert client.post("/api/query", json={"text": "cat"}).status_code == 200
        for text in ("   ", "\x00\x00\x00", " \x00\t\n\u200b"):
            assert_error(client.post("/api/query", json={"text": text}), 422, "no words")
            assert_error(client.post("/api/ask", json={"question": text}), 422, "no words")
            reply = client.post("/api/navigate", json={"goal": text, "from": {"x": 0, "y": 0, "z": 0}})
            assert_error(reply, 422, "no words")

    def test_depth_of_another_size(self, client: httpx.Client, datasets: dict[str, Path]) -> None:
        image = image_of(datasets["small"], 5)
        depth = sorted((datasets["small"] / "depth").iterdir())[5].read_bytes()
        full = client.post("/api/locate", files={"image": ("q.png", image), "depth": ("d.png", depth)})
        assert full.status_code == 200 and full.json()["method"] == "icp", full.text
        raw = cv2.imdecode(np.frombuffer(depth, np.uint8), cv2.IMREAD_UNCHANGED)
        half = png_bytes(cv2.resize(raw, (32, 24), interpolation=cv2.INTER_NEAREST))
        assert client.post("/api/locate", files={"image": ("q.png", image), "depth": ("d.png", half)}
                           ).status_code == 200
        for shape in ((1, 1), (48, 48), (4, 3)):
            small = png_bytes(np.full(shape, 1000, np.uint16))
            reply = client.post("/api/locate", files={"image": ("q.png", image), "depth": ("d.png", small)})
            assert_error(reply, 400, "depth of q.png")

    def test_thumbnail_of_a_frame_whose_name_is_not_utf8(self, tmp_path: Path) -> None:
        dataset = tmp_path / "odd"
        write_dataset(dataset, n=12, image_name=b"\xff\xfe")
        path = build(dataset, tmp_path / "odd.epg")
        odd = MapService({"odd": path}, device="cpu")
        with ServerThread(odd) as running, httpx.Client(base_url=running.url, timeout=30) as c:
            reply = c.get("/api/maps/odd/nodes/0/image", params={"size": 32})
            assert reply.status_code == 200, reply.text
            assert cv2.imdecode(np.frombuffer(reply.content, np.uint8), cv2.IMREAD_COLOR).shape[1] == 32



class TestNoDelay:
    def test_connection_sends_at_once(self) -> None:
        """A socket made without IPPROTO_TCP (proto 0), as the server's are, gets TCP_NODELAY:
        without it Nagle's algorithm held each response body ~40 ms."""
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
            server.bind(("127.0.0.1", 0))
            server.listen(1)
            with socket.create_connection(server.getsockname(), timeout=5) as _client:
                accepted, _ = server.accept()
                with accepted:
                    assert accepted.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 0

                    class Transport:
                        def get_extra_info(self, name: str) -> object:
                            return accepted if name == "socket" else None

                    no_delay(Transport())  # type: ignore[arg-type]
                    assert accepted.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0


CLEANUP_CHILD = """
import sys, time
from epg.cli.main import finish_on_terminate, run_command

def work():
    with finish_on_terminate("cleaning up") if sys.argv[1] == "finish" else open("/dev/null"):
        try:
            print("ready", flush=True)
            time.sleep(60)
        except KeyboardInterrupt:
            time.sleep(1.5)  # a cleanup longer than TERMINATE_GRACE_S (a live map's compaction)
            print("cleaned", flush=True)
            raise

sys.exit(run_command("epg child", work))
"""


def terminated(mode: str, signals: int) -> tuple[int, str, str]:
    """A child running a command with a 1.5 s cleanup, sent SIGTERM `signals` times 0.3 s apart:
    its exit status, stdout and stderr."""
    child = subprocess.Popen([sys.executable, "-c", CLEANUP_CHILD, mode], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline() == "ready\n"
        for _ in range(signals):
            child.send_signal(signal.SIGTERM)
            time.sleep(0.3)
        out, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return child.returncode, out, err


class TestSignals:
    """Issue 35: SIGTERM ends a command within a second, except inside `finish_on_terminate`
    (`epg serve` compacting its live maps), whose cleanup runs to its end; a second SIGTERM
    ends it at once."""

    def test_a_cleanup_is_cut_after_the_grace(self) -> None:
        rc, out, err = terminated("plain", 1)
        assert rc == 130 and "cleaned" not in out and "terminated" in err

    def test_finish_on_terminate_lets_the_cleanup_end(self) -> None:
        rc, out, err = terminated("finish", 1)
        assert rc == 130 and "cleaned" in out and "interrupted" in err, err

    def test_a_second_sigterm_ends_it_at_once(self) -> None:
        rc, out, err = terminated("finish", 2)  # the watcher ends it, or the interrupt cuts the cleanup
        assert rc == 130 and "cleaned" not in out, err
