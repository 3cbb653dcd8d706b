"""Crafted or damaged map files: every mutation of a real small map either loads or raises
MapFileError (one line), never anything else; data damage is caught by `epg verify`."""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hardening import assert_clean, build_small_map, run_cli, write_dataset, write_old_format
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from epg.cli.main import main
from epg.errors import EpgError, MapFileError
from epg.graph.storage import FORMAT_VERSION, load_map

FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


class MapBytes(bytes):
    """A map file's bytes with a short repr (hypothesis prints the arguments of a failure)."""

    def __repr__(self) -> str:
        return f"<map, {len(self)} bytes>"


@pytest.fixture(scope="module")
def small_map(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    root = tmp_path_factory.mktemp("fuzzmap")
    write_dataset(root / "ds", n=60)
    return MapBytes(build_small_map(root / "ds", root / "m.epg").read_bytes())


def split(data: bytes) -> tuple[dict, dict, int]:
    (size,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + size])
    return header, json.loads(header["__metadata__"]["epg"]), 8 + size


def join(header: dict, meta: dict | None, body: bytes) -> bytes:
    """A crafted map: `header` (and `meta`) written with a matching header checksum, so what
    is tested is the schema check behind it."""
    from epg.graph.storage import encode_header

    header = dict(header)
    if meta is not None:
        header["__metadata__"] = {**header.get("__metadata__", {}), "epg": json.dumps(meta)}
    return encode_header(header, header_checksum=True) + body


def load_or_map_error(path: Path) -> object:
    """Load and use the map; only MapFileError (an EpgError) may come out."""
    try:
        graph = load_map(path)
        graph.summary()
        for modality in graph.embeddings:
            graph.embedding(modality)
        return graph
    except MapFileError as exc:
        assert "\n" not in str(exc)
        return exc


def regions(data: bytes) -> dict[str, tuple[int, int]]:
    """Byte ranges of the size field, the header JSON and every tensor's data."""
    header, _, start = split(data)
    out = {"size": (0, 8), "header": (8, start)}
    for name, info in header.items():
        if name != "__metadata__":
            a, b = info["data_offsets"]
            if b > a:
                out[name] = (start + a, start + b)
    return out


class TestTruncation:
    @FUZZ
    @given(cut=st.floats(0, 1, exclude_max=True), region=st.integers(0, 100))
    def test_truncated_in_each_region(self, small_map: bytes, tmp_path: Path, cut: float,
                                      region: int) -> None:
        spans = list(regions(small_map).values())
        a, b = spans[region % len(spans)]
        end = a + int(cut * (b - a))
        path = tmp_path / "t.epg"
        path.write_bytes(small_map[:end])
        result = load_or_map_error(path)
        assert isinstance(result, MapFileError), f"a map truncated at byte {end} loaded"


class TestByteFlips:
    @FUZZ
    @given(offset=st.integers(0, 10**9), flip=st.integers(1, 255))
    def test_flip_in_header(self, small_map: bytes, tmp_path: Path, offset: int, flip: int) -> None:
        _, _, start = split(small_map)
        data = bytearray(small_map)
        data[offset % start] ^= flip
        path = tmp_path / "h.epg"
        path.write_bytes(bytes(data))
        load_or_map_error(path)

    @FUZZ
    @given(offset=st.integers(0, 10**9), flip=st.integers(1, 255))
    def test_flip_in_data_is_caught_by_verify(self, small_map: bytes, tmp_path: Path, offset: int,
                                              flip: int) -> None:
        from epg.graph.storage import verify_map

        _, _, start = split(small_map)
        data = bytearray(small_map)
        data[start + offset % (len(data) - start)] ^= flip
        path = tmp_path / "d.epg"
        path.write_bytes(bytes(data))
        load_or_map_error(path)
        assert not verify_map(path).ok


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True)
    | st.text(max_size=8), lambda inner: st.lists(inner, max_size=3)
    | st.dictionaries(st.text(max_size=5), inner, max_size=3), max_leaves=8)


def json_paths(value: object, prefix: tuple = ()) -> list[tuple]:
    paths = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            paths += json_paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            paths += json_paths(v, (*prefix, i))
    return paths


def replaced(value: object, path: tuple, new: object) -> object:
    if not path:
        return new
    copy = dict(value) if isinstance(value, dict) else list(value)  # type: ignore[call-overload]
    copy[path[0]] = replaced(copy[path[0]], path[1:], new)
    return copy


class TestHeaderMutations:
    @FUZZ
    @given(which=st.integers(0, 10**6), new=JSON_VALUES)
    def test_metadata_field_of_any_type(self, small_map: bytes, tmp_path: Path, which: int,
                                        new: object) -> None:
        header, meta, start = split(small_map)
        paths = json_paths(meta)
        target = paths[which % len(paths)]
        path = tmp_path / "m.epg"
        path.write_bytes(join(header, replaced(meta, target, new), small_map[start:]))
        load_or_map_error(path)

    @FUZZ
    @given(which=st.integers(0, 10**6), new=JSON_VALUES)
    def test_tensor_table_field_of_any_type(self, small_map: bytes, tmp_path: Path, which: int,
                                            new: object) -> None:
        header, _, start = split(small_map)
        table = {k: v for k, v in header.items() if k != "__metadata__"}
        paths = json_paths(table)[1:]
        target = paths[which % len(paths)]
        mutated = replaced(table, target, new) | {"__metadata__": header["__metadata__"]}
        path = tmp_path / "t.epg"
        path.write_bytes(join(mutated, None, small_map[start:]))
        load_or_map_error(path)

    @pytest.mark.parametrize("shape", [[2**62, 4], [-1, 4], [1, 2**31, 2**31], ["3", 4], [1.5]])
    def test_absurd_shapes(self, small_map: bytes, tmp_path: Path, shape: list) -> None:
        header, _, start = split(small_map)
        header["node/rotation"] = dict(header["node/rotation"], shape=shape)
        path = tmp_path / "s.epg"
        path.write_bytes(join(header, None, small_map[start:]))
        assert isinstance(load_or_map_error(path), MapFileError)

    @pytest.mark.parametrize("depth", [100, 5000, 100_000])
    def test_nested_metadata(self, small_map: bytes, tmp_path: Path, depth: int) -> None:
        header, meta, start = split(small_map)
        nested = "[" * depth + "]" * depth
        header["__metadata__"]["epg"] = json.dumps(meta)[:-1] + f', "deep": {nested}}}'
        path = tmp_path / "n.epg"
        path.write_bytes(join(header, None, small_map[start:]))
        result = load_or_map_error(path)
        assert isinstance(result, MapFileError)

    @pytest.mark.parametrize("field", ["nodes", "grid", "sequences", "encoders", "format_version"])
    def test_missing_field(self, small_map: bytes, tmp_path: Path, field: str) -> None:
        header, meta, start = split(small_map)
        del meta[field]
        path = tmp_path / "f.epg"
        path.write_bytes(join(header, meta, small_map[start:]))
        result = load_or_map_error(path)
        if field in ("nodes", "grid", "format_version"):
            assert isinstance(result, MapFileError)

    def test_format_version_as_text_says_so(self, small_map: bytes, tmp_path: Path) -> None:
        header, meta, start = split(small_map)
        meta["format_version"] = "1"
        path = tmp_path / "v.epg"
        path.write_bytes(join(header, meta, small_map[start:]))
        with pytest.raises(MapFileError) as info:
            load_map(path)
        assert "'1'" in str(info.value) and "str" in str(info.value)
        assert "version 1 is not" not in str(info.value)


def rewrite_tensor(data: bytes, name: str, change) -> bytes:
    """The map with tensor `name` changed in place and its checksum updated (a valid file whose
    content is bad, e.g. NaN poses)."""
    header, meta, start = split(data)
    info = header[name]
    a, b = info["data_offsets"]
    dtype = {"F64": np.float64, "F16": np.float16, "F32": np.float32}[info["dtype"]]
    array = np.frombuffer(data[start + a:start + b], dtype=dtype).copy()
    change(array)
    body = bytearray(data[start:])
    body[a:b] = array.tobytes()
    sums = meta.get("checksums", {}).get("tensors", {})
    if name in sums:
        sums[name] = f"{zlib.crc32(array.tobytes()):08x}"
    return join(header, meta, bytes(body))


class TestNonFinite:
    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    @pytest.mark.parametrize("tensor", ["node/position", "node/rotation"])
    def test_nan_pose_is_refused_on_load(self, small_map: bytes, tmp_path: Path, value: float,
                                         tensor: str, capsys: pytest.CaptureFixture[str]) -> None:
        path = tmp_path / "p.epg"
        path.write_bytes(rewrite_tensor(small_map, tensor, lambda a: a.__setitem__(5, value)))
        with pytest.raises(MapFileError, match="non-finite"):
            load_map(path)
        assert_clean(main(["info", str(path)]), capsys.readouterr().err, (2,))

    @pytest.mark.parametrize("value", [math.nan, math.inf])
    def test_nan_embedding_is_an_error_not_zero_results(self, small_map: bytes, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str],
                                                        value: float) -> None:
        path = tmp_path / "e.epg"
        path.write_bytes(rewrite_tensor(small_map, "embedding/localization",
                                        lambda a: a.__setitem__(slice(None), value)))
        image = tmp_path / "q.png"
        image.write_bytes(Path(load_map_frame(small_map, tmp_path)).read_bytes())
        rc = main(["query", str(path), "--image", str(image)])
        err = capsys.readouterr().err
        assert rc == 2 and "not finite" in err, err


def flip_exponent(data: bytes, name: str, node: int, fix_checksum: bool) -> bytes:
    """The map with one exponent bit of node `node`'s largest component of fp16 tensor `name`
    flipped (x 2^16): finite, so only its checksum or its impossible scores give it away."""
    header, _, start = split(data)
    a, _ = header[name]["data_offsets"]
    dim = header[name]["shape"][1]
    row = np.frombuffer(data[start + a + node * dim * 2:start + a + (node + 1) * dim * 2], np.float16)
    at = start + a + (node * dim + int(np.argmax(np.abs(row)))) * 2 + 1
    flipped = bytearray(data)
    flipped[at] ^= 0x40
    if not fix_checksum:
        return bytes(flipped)
    return rewrite_tensor(bytes(flipped), name, lambda _a: None)


class TestDamageIsNeverAnswered:
    """No command answers from a map whose read data fails its checks: embeddings are compared
    with their checksum on first read, and a score no intact map gives is refused."""

    @pytest.mark.parametrize("command", ["query", "locate"])
    def test_exponent_flip_fails_the_checksum_before_any_answer(self, small_map: bytes, tmp_path: Path,
                                                               command: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
        path = tmp_path / "x.epg"
        path.write_bytes(flip_exponent(small_map, "embedding/localization", 8, fix_checksum=False))
        image = load_map_frame(small_map, tmp_path)
        rc = main([command, str(path), "--image", str(image)])
        out, err = capsys.readouterr()
        assert_clean(rc, err, (2,))
        assert "embedding/localization" in err and "checksum" in err, err
        assert "node" not in out

    def test_text_query_on_a_flipped_semantic_embedding_is_refused(self, small_map: bytes, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
        path = tmp_path / "s.epg"
        path.write_bytes(flip_exponent(small_map, "embedding/semantic", 8, fix_checksum=False))
        rc = main(["query", str(path), "a chair"])
        assert_clean(rc, capsys.readouterr().err, (2,))

    @pytest.mark.parametrize("command", ["query", "locate"])
    def test_impossible_score_is_refused_where_the_checksum_agrees(
            self, small_map: bytes, tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]) -> None:
        path = tmp_path / "c.epg"
        path.write_bytes(flip_exponent(small_map, "embedding/localization", 8, fix_checksum=True))
        image = load_map_frame(small_map, tmp_path)
        rc = main([command, str(path), "--image", str(image)])
        _, err = capsys.readouterr()
        assert_clean(rc, err, (2,))
        assert "node 8 scores" in err and "no intact map gives" in err, err

    def test_score_guard(self) -> None:
        from epg.tasks.index import SearchResult, check_scores

        ok = SearchResult(np.array([[1.0001, 0.3, -1.0]], np.float32), np.array([[4, 2, 7]]))
        assert check_scores(ok) is ok
        for bad in (1.5, -1.2, math.nan, math.inf):
            with pytest.raises(MapFileError, match="node 2 scores"):
                check_scores(SearchResult(np.array([[0.9, bad]], np.float32), np.array([[4, 2]])))
        padded = SearchResult(np.array([[0.5, -np.inf]], np.float32), np.array([[3, -1]]))
        assert check_scores(padded) is padded


class TestNoLaundering:
    """Commands that write a map back verify what they read: a damaged map is refused, never
    rewritten with fresh checksums."""

    @pytest.mark.parametrize("command", ["compress", "index", "merge"])
    def test_damaged_map_is_refused_not_rewritten(self, small_map: bytes, tmp_path: Path,
                                                 command: str) -> None:
        bad = tmp_path / "bad.epg"
        bad.write_bytes(flip_exponent(small_map, "embedding/semantic", 3, fix_checksum=False))
        good = tmp_path / "good.epg"
        good.write_bytes(small_map)
        out = tmp_path / "out.epg"
        args = {"compress": ["compress", str(bad), "-o", str(out)], "index": ["index", str(bad)],
                "merge": ["merge", str(good), str(bad), "-o", str(out)]}[command]
        result = run_cli(*args)
        assert_clean(result.returncode, result.stderr, (2,))
        assert b"embedding/semantic" in result.stderr and b"checksum" in result.stderr, result.stderr
        assert not out.exists()
        assert not verify_catches(good) and verify_catches(bad)


def load_map_frame(data: bytes, tmp_path: Path) -> Path:
    path = tmp_path / "ok.epg"
    path.write_bytes(data)
    graph = load_map(path)
    return graph.image_path(0)


class TestVerify:
    def test_intact_map_verifies(self, small_map: bytes, tmp_path: Path) -> None:
        path = tmp_path / "ok.epg"
        path.write_bytes(small_map)
        result = run_cli("verify", str(path))
        assert result.returncode == 0 and b"ok" in result.stdout, result.stderr

    def test_damaged_embedding_fails_verify_in_one_line(self, small_map: bytes, tmp_path: Path) -> None:
        header, _, start = split(small_map)
        a, _ = header["embedding/localization"]["data_offsets"]
        data = bytearray(small_map)
        data[start + a + 3] ^= 0x10
        path = tmp_path / "bad.epg"
        path.write_bytes(bytes(data))
        result = run_cli("verify", str(path))
        assert_clean(result.returncode, result.stderr, (2,))
        assert b"checksum" in result.stderr

    def test_format_1_still_loads_and_verify_says_it_has_no_checksums(self, small_map: bytes,
                                                                       tmp_path: Path) -> None:
        current = tmp_path / "v3.epg"
        current.write_bytes(small_map)
        path = write_old_format(current, tmp_path / "v1.epg", 1)
        assert len(load_map(path)) > 0
        result = run_cli("verify", str(path))
        assert result.returncode == 0 and b"no checksums" in result.stderr, result.stderr

    def test_checksums_cover_every_tensor(self, small_map: bytes) -> None:
        header, meta, _ = split(small_map)
        assert meta["format_version"] == FORMAT_VERSION
        assert set(meta["checksums"]["tensors"]) == set(header) - {"__metadata__"}


def verify_catches(path: Path) -> bool:
    """Whether `epg verify` (the library call) finds the file damaged."""
    from epg.graph.storage import verify_map

    try:
        return not verify_map(path).ok
    except MapFileError:
        return True


SAME_JSON_EDITS = {
    "grid dl": (rb'\"dl\":0.5', rb'\"dl\":0.7'),
    "fx": (rb'\"fx\":40.0', rb'\"fx\":90.0'),
    "dataset root": (rb'/ds\"', rb'/dt\"'),
    "verdict threshold": (rb'\"simple\":0.', rb'\"simple\":1.'),
    "conse template": (rb"a photo of a {}", rb"a photo of A {}"),
    "encoder setting": (rb'\"clusters\":32', rb'\"clusters\":33'),
    "conse setting": (rb'\"top_k\":10', rb'\"top_k\":90'),
}


class TestEveryByteClass:
    """`epg verify` catches a change of any byte of the header (format 4 checksums it) and of
    any tensor."""

    def test_every_header_byte_flip_is_caught(self, small_map: bytes, tmp_path: Path) -> None:
        _, _, start = split(small_map)
        path = tmp_path / "h.epg"
        missed = []
        for offset in range(start):
            data = bytearray(small_map)
            data[offset] ^= 0x01
            path.write_bytes(bytes(data))
            if not verify_catches(path):
                missed.append(offset)
        assert not missed, f"{len(missed)} of {start} header flips pass verify, e.g. at {missed[:5]}"

    @pytest.mark.parametrize("what", list(SAME_JSON_EDITS))
    def test_metadata_edit_that_keeps_valid_json_is_caught(self, small_map: bytes, tmp_path: Path,
                                                           what: str) -> None:
        old, new = SAME_JSON_EDITS[what]
        _, _, start = split(small_map)
        assert small_map[:start].count(old) >= 1, what
        edited = small_map[:start].replace(old, new) + small_map[start:]
        split(edited)  # still valid JSON
        path = tmp_path / "e.epg"
        path.write_bytes(edited)
        assert verify_catches(path), f"a changed {what} passes verify"
        result = run_cli("info", str(path))
        assert_clean(result.returncode, result.stderr, (2,))
        assert b"header does not match its checksum" in result.stderr

    def test_every_tensor_flip_is_caught(self, small_map: bytes, tmp_path: Path) -> None:
        path = tmp_path / "t.epg"
        for name, (a, b) in regions(small_map).items():
            if name in ("size", "header"):
                continue
            for offset in sorted({a, (a + b) // 2, b - 1}):
                data = bytearray(small_map)
                data[offset] ^= 0x04
                path.write_bytes(bytes(data))
                assert verify_catches(path), f"a flip at byte {offset - a} of '{name}' passes verify"

    def test_format_3_without_header_checksum_still_loads(self, small_map: bytes, tmp_path: Path) -> None:
        current = tmp_path / "v4.epg"
        current.write_bytes(small_map)
        old = write_old_format(current, tmp_path / "v3.epg", 3)
        assert split(old.read_bytes())[1]["format_version"] == 3
        assert len(load_map(old)) == len(load_map(current))
        result = run_cli("verify", str(old))
        assert result.returncode == 0 and b"no header checksum" in result.stderr, result.stderr

    def test_a_format_4_header_without_its_checksum_is_refused(self, small_map: bytes,
                                                               tmp_path: Path) -> None:
        header, _, start = split(small_map)
        del header["__metadata__"]["epg_header_crc32"]
        text = json.dumps(header, separators=(",", ":")).encode()
        text += b" " * (-len(text) % 8)
        path = tmp_path / "n.epg"
        path.write_bytes(struct.pack("<Q", len(text)) + text + small_map[start:])
        with pytest.raises(MapFileError, match="no checksum"):
            load_map(path)


class TestMapPaths:
    def test_folder_as_map(self, tmp_path: Path) -> None:
        result = run_cli("info", str(tmp_path))
        assert_clean(result.returncode, result.stderr, (2,))
        assert b"folder" in result.stderr

    def test_symlink_loop_as_map(self, tmp_path: Path) -> None:
        loop = tmp_path / "loop.epg"
        os.symlink(loop, loop)
        result = run_cli("info", str(loop))
        assert_clean(result.returncode, result.stderr, (2,))
        assert b"no such map" not in result.stderr and b"symbolic links" in result.stderr

    def test_index_through_a_symlink_indexes_the_map_it_names(self, small_map: bytes,
                                                               tmp_path: Path) -> None:
        real = tmp_path / "real.epg"
        real.write_bytes(small_map)
        link = tmp_path / "link.epg"
        link.symlink_to(real)
        result = run_cli("index", str(link), "--kind", "exact")
        assert result.returncode == 0, result.stderr
        assert link.is_symlink()
        assert any(k.startswith("index/") for k in load_map(real).extras)

    def test_info_json_is_strict_json(self, small_map: bytes, tmp_path: Path) -> None:
        header, meta, start = split(small_map)
        meta["build"]["stats"]["odd"] = float("nan")
        meta["sequences"][0]["offset"] = [float("nan"), 0, 0]
        path = tmp_path / "j.epg"
        path.write_bytes(join(header, meta, small_map[start:]))
        result = run_cli("info", str(path), "--json")
        assert result.returncode == 0, result.stderr
        json.loads(result.stdout, parse_constant=lambda c: pytest.fail(f"bare {c} in JSON"))


def test_error_is_an_epg_error() -> None:
    assert issubclass(MapFileError, EpgError)
