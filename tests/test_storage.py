"""The .epg file: round trip, memory mapping, atomic writes, validation, size."""

from __future__ import annotations

import json
import struct
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hardening import assert_same_bytes
from safetensors.numpy import load_file, save_file

from epg.errors import MapFileError
from epg.geometry.grid import Grid, GridConfig
from epg.geometry.trajectory import random_walk
from epg.graph import storage
from epg.graph.edges import build_edges
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import FORMAT_VERSION, load_map, read_header, save_map


def make_graph(n: int = 50, dims: dict[str, int] | None = None, seed: int = 0) -> EmbeddingPoseGraph:
    dims = {"semantic": 768, "localization": 512} if dims is None else dims
    rng = np.random.default_rng(seed)
    poses, times = random_walk(n, seed=seed)
    grid_config = GridConfig()
    grid = Grid(grid_config)
    keys = grid.pose_keys(poses)
    emb = {}
    for m, d in dims.items():
        x = rng.normal(size=(n, d)).astype(np.float32)
        emb[m] = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float16)
    edges, kind, length = build_edges(np.zeros(n, np.int16), times, np.arange(n, dtype=float), keys,
                                      poses[:, :3, 3], poses[:, :3, 2], 60.0)
    return EmbeddingPoseGraph(
        grid=grid_config, poses=poses, keys=keys.astype(np.int32), timestamps=times,
        frame_index=np.arange(n, dtype=np.int32), sequence=np.zeros(n, np.int16),
        scores=grid.centering_scores(poses[:, :3, 3], poses[:, :3, 2]).astype(np.float32),
        frame_paths=[f"color/frame-{i:06d}.jpg" for i in range(n)], embeddings=emb,
        encoders={m: {"name": f"enc-{m}", "modality": m, "dim": d, "config": {"a": 1}}
                  for m, d in dims.items()},
        encoder_state={"localization": {"centroids": rng.normal(size=(4, 8)).astype(np.float32)}},
        edges=edges, edge_kind=kind, edge_length=length,
        sequences=[{"name": "walk", "format": "memory", "root": "/data/walk", "offset": [0, 0, 0]}],
        build={"config": {"policy": "latest"}, "stats": {"frames_seen": 10 * n, "frames_encoded": n}},
        extras={"scene_points": rng.normal(size=(100, 3)).astype(np.float32)}, software="epg test")


class TestRoundTrip:
    def test_everything_survives(self, tmp_path: Path) -> None:
        g = make_graph()
        g.frame_paths[3] = "ünïcode/é.png"
        path = save_map(g, tmp_path / "m.epg")
        h = load_map(path)
        np.testing.assert_array_equal(h.positions, g.positions)
        np.testing.assert_array_equal(h.poses[:, :3, :3], g.poses[:, :3, :3].astype(np.float32))
        np.testing.assert_array_equal(h.poses[:, 3], g.poses[:, 3])
        for name in ("keys", "timestamps", "frame_index", "sequence", "scores", "edges",
                     "edge_kind", "edge_length"):
            np.testing.assert_array_equal(getattr(h, name), getattr(g, name), err_msg=name)
        assert h.frame_paths == g.frame_paths
        for m in g.embeddings:
            np.testing.assert_array_equal(h.embeddings[m], g.embeddings[m])
        np.testing.assert_array_equal(h.encoder_state["localization"]["centroids"],
                                      g.encoder_state["localization"]["centroids"])
        np.testing.assert_array_equal(h.extras["scene_points"], g.extras["scene_points"])
        assert h.grid == g.grid and h.encoders == g.encoders and h.sequences == g.sequences
        assert h.build == g.build
        assert h.software.startswith("epg ")

    def test_arrays_are_memory_mapped_read_only(self, tmp_path: Path) -> None:
        h = load_map(save_map(make_graph(), tmp_path / "m.epg"))
        emb = h.embeddings["semantic"]
        assert isinstance(emb, np.memmap) and not emb.flags.writeable
        copy = load_map(tmp_path / "m.epg", mmap=False)
        np.testing.assert_array_equal(copy.embeddings["semantic"], emb)

    def test_same_graph_same_bytes(self, tmp_path: Path) -> None:
        assert_same_bytes(save_map(make_graph(), tmp_path / "a.epg"),
                          save_map(make_graph(), tmp_path / "b.epg"))

    def test_frame_paths_are_decoded_on_demand(self, tmp_path: Path) -> None:
        from epg.graph.epg import FramePaths

        g = make_graph()
        g.frame_paths = [f"seq/ünï/{i:06d}.png" for i in range(len(g))]
        h = load_map(save_map(g, tmp_path / "m.epg"))
        assert isinstance(h.frame_paths, FramePaths) and len(h.frame_paths) == len(g)
        assert h.frame_paths == g.frame_paths and list(h.frame_paths) == g.frame_paths
        assert h.frame_paths[-1] == g.frame_paths[-1] and h.frame_paths[3:5] == g.frame_paths[3:5]
        with pytest.raises(IndexError):
            h.frame_paths[len(g)]
        assert h.subset(np.array([2, 0])).frame_paths == [g.frame_paths[2], g.frame_paths[0]]

    def test_readable_by_the_safetensors_library(self, tmp_path: Path) -> None:
        g = make_graph()
        tensors = load_file(str(save_map(g, tmp_path / "m.epg")))
        np.testing.assert_array_equal(tensors["embedding/localization"], g.embeddings["localization"])
        position, rotation = tensors["node/position"], tensors["node/rotation"]
        assert position.shape == (len(g), 3) and position.dtype == np.float64
        assert rotation.shape == (len(g), 3, 3) and rotation.dtype == np.float32

    def test_empty_map(self, tmp_path: Path) -> None:
        g = make_graph(50).subset(np.zeros(0, np.int64))
        h = load_map(save_map(g, tmp_path / "e.epg"))
        assert len(h) == 0 and h.embeddings["semantic"].shape == (0, 768)


class TestAtomicWrite:
    def test_failure_leaves_nothing(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        def broken(tensors, filename, metadata=None, header_checksum=False):
            Path(filename).write_bytes(b"half a map")
            raise KeyboardInterrupt

        monkeypatch.setattr(storage, "save_file", broken)
        with pytest.raises(KeyboardInterrupt):
            save_map(make_graph(), tmp_path / "m.epg")
        assert list(tmp_path.iterdir()) == []

    def test_failure_keeps_the_previous_map(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        path = save_map(make_graph(seed=1), tmp_path / "m.epg")
        before = path.read_bytes()
        monkeypatch.setattr(storage, "save_file", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
        with pytest.raises(OSError):
            save_map(make_graph(seed=2), path)
        assert_same_bytes(path.read_bytes(), before)
        assert len(list(tmp_path.iterdir())) == 1

    def test_a_symlink_is_written_through(self, tmp_path: Path) -> None:
        real = save_map(make_graph(seed=1), tmp_path / "real.epg")
        (tmp_path / "maps").mkdir()
        link = tmp_path / "maps" / "link.epg"
        link.symlink_to(real)
        save_map(make_graph(30, seed=2), link)
        assert link.is_symlink() and link.resolve() == real.resolve()
        assert len(load_map(real)) == 30
        assert sorted(p.name for p in tmp_path.iterdir()) == ["maps", "real.epg"]
        assert [p.name for p in (tmp_path / "maps").iterdir()] == ["link.epg"]

    def test_a_dangling_symlink_is_refused(self, tmp_path: Path) -> None:
        from epg.io.atomic import OutputError

        link = tmp_path / "link.epg"
        link.symlink_to(tmp_path / "gone" / "m.epg")
        with pytest.raises(OutputError, match=r"symbolic link .* does not exist"):
            save_map(make_graph(), link)
        assert link.is_symlink() and not (tmp_path / "gone").exists()

    def test_missing_folder(self, tmp_path: Path) -> None:
        with pytest.raises(MapFileError, match="does not exist"):
            save_map(make_graph(), tmp_path / "nope" / "m.epg")


class TestValidation:
    def test_not_a_map(self, tmp_path: Path) -> None:
        junk = tmp_path / "junk.epg"
        junk.write_bytes(b"hello world, not a map at all")
        with pytest.raises(MapFileError, match="not an epg map"):
            load_map(junk)
        with pytest.raises(MapFileError, match="no such map"):
            load_map(tmp_path / "missing.epg")

    def test_plain_safetensors_file(self, tmp_path: Path) -> None:
        path = tmp_path / "weights.safetensors"
        save_file({"w": np.zeros(3, np.float32)}, str(path))
        with pytest.raises(MapFileError, match="without epg metadata"):
            load_map(path)

    def test_truncated(self, tmp_path: Path) -> None:
        path = save_map(make_graph(), tmp_path / "m.epg")
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        with pytest.raises(MapFileError, match="corrupt or truncated"):
            load_map(path)

    def rewrite_meta(self, path: Path, change) -> None:
        data = path.read_bytes()
        (size,) = struct.unpack("<Q", data[:8])
        header = json.loads(data[8:8 + size])
        meta = json.loads(header["__metadata__"]["epg"])
        change(meta)
        header["__metadata__"]["epg"] = json.dumps(meta)
        path.write_bytes(storage.encode_header(header, header_checksum=True) + data[8 + size:])

    def test_other_format_version_is_refused(self, tmp_path: Path) -> None:
        path = save_map(make_graph(), tmp_path / "m.epg")
        self.rewrite_meta(path, lambda m: m.update(format_version=FORMAT_VERSION + 1))
        with pytest.raises(MapFileError, match=f"format version {FORMAT_VERSION + 1}"):
            load_map(path)

    def test_a_format_2_map_with_float64_poses_still_loads(self, tmp_path: Path) -> None:
        from hardening import write_old_format

        path = save_map(make_graph(), tmp_path / "m.epg")
        old = write_old_format(path, tmp_path / "v2.epg", 2)
        h = load_map(old)
        np.testing.assert_array_equal(h.poses, load_map(path).poses)
        assert storage.verify_map(old).ok
        assert_same_bytes(save_map(h, tmp_path / "again.epg"), path)

    def test_dimension_mismatch_is_refused(self, tmp_path: Path) -> None:
        path = save_map(make_graph(), tmp_path / "m.epg")
        self.rewrite_meta(path, lambda m: m["encoders"]["semantic"].update(dim=1024))
        with pytest.raises(MapFileError, match="768-d but the encoder"):
            load_map(path)

    def test_header_only_read(self, tmp_path: Path) -> None:
        _, meta, _ = read_header(save_map(make_graph(), tmp_path / "m.epg"))
        assert meta["nodes"] == 50 and meta["format"] == "epg"

    def test_in_memory_validation(self) -> None:
        g = make_graph()
        g.embeddings["semantic"] = g.embeddings["semantic"].astype(np.float32)
        with pytest.raises(MapFileError, match="expected float16"):
            g.validate()


class TestSize:
    def test_node_table_is_within_5_percent_of_the_embeddings_plus_poses(self, tmp_path: Path) -> None:
        n = 1200
        g = make_graph(n)
        path = save_map(g, tmp_path / "big.epg")
        embeddings_and_poses = n * (768 + 512) * 2 + n * (3 * 8 + 9 * 4)
        assert g.node_table_bytes() <= 1.05 * embeddings_and_poses
        stored = g.node_table_bytes() + g.edge_bytes() + g.model_state_bytes() + g.extras_bytes()
        overhead = path.stat().st_size - stored
        assert 0 < overhead < 20_000

    def test_a_loaded_maps_node_table_is_counted_without_decoding_its_paths(
            self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        """GET /api/maps/NAME and `epg info` at 10 M nodes: the paths' bytes come from the file's
        path table (decoding each path made the answer 0.27 s at 100 k); the count is the same."""
        from epg.graph.epg import FramePaths

        g = make_graph(300)
        loaded = load_map(save_map(g, tmp_path / "m.epg"))
        assert isinstance(loaded.frame_paths, FramePaths)
        expected = g.node_table_bytes()
        monkeypatch.setattr(FramePaths, "_one", lambda self, i: pytest.fail("a path was decoded"))
        assert loaded.node_table_bytes() == expected


class TestSubset:
    def test_subset_drops_the_stored_index_of_the_full_map(self, tmp_path: Path) -> None:
        from epg.tasks.index import store_indexes
        from epg.tasks.query import MapSearch

        g = make_graph(50)
        store_indexes(g, "exact")
        sub = load_map(save_map(g, tmp_path / "m.epg")).subset(np.arange(10))
        assert not any(k.startswith("index/") for k in sub.extras)
        q = np.asarray(g.embeddings["semantic"][30:40], np.float32)
        ids = MapSearch(sub).index("semantic").search(q, 5).ids
        assert ids.max() < 10 and ids.min() >= 0
        assert len(load_map(save_map(sub, tmp_path / "s.epg"))) == 10


def mapped_resident_bytes(array: np.ndarray) -> int:
    """Resident bytes of the memory mapping holding `array` (/proc/self/smaps `Rss`)."""
    address = array.ctypes.data
    inside = False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()[0]
            if "-" in head and not head.endswith(":"):
                lo, hi = (int(x, 16) for x in head.split("-"))
                inside = lo <= address < hi
            elif inside and head == "Rss:":
                return int(line.split()[1]) * 1024
    raise AssertionError("array is not in a mapping")


class TestPageRelease:
    """A map's checks read every byte once; the pages they read must not stay resident."""

    @pytest.fixture
    def mapped(self, tmp_path: Path) -> np.memmap:
        path = tmp_path / "bytes.bin"
        np.random.default_rng(0).integers(0, 255, 48 << 20, dtype=np.uint8).tofile(path)
        return np.memmap(path, dtype=np.uint8, mode="r", offset=4099, shape=((48 << 20) - 4099,))

    def test_checksum_keeps_at_most_a_chunk(self, mapped: np.memmap) -> None:
        want = f"{__import__('zlib').crc32(bytes(mapped)):08x}"
        from epg.io.pages import release

        release(mapped)
        assert mapped_resident_bytes(mapped) < 1 << 20
        assert storage.tensor_checksum(mapped) == want
        assert mapped_resident_bytes(mapped) <= (16 << 20) + 8192
        np.asarray(mapped).sum()
        assert mapped_resident_bytes(mapped) > 40 << 20, "touching a mapping makes it resident"

    def test_finite_scan_releases_and_still_finds_the_row(self, tmp_path: Path) -> None:
        from epg.graph.epg import first_non_finite_row

        rows = np.ones((1 << 16, 128), np.float32)
        rows[60_000, 7] = np.nan
        rows.tofile(tmp_path / "rows.bin")
        mapped = np.memmap(tmp_path / "rows.bin", dtype=np.float32, mode="r", shape=rows.shape)
        assert first_non_finite_row(mapped) == 60_000
        assert mapped_resident_bytes(mapped) <= (1 << 14) * 128 * 4 + 8192
        finite = np.memmap(tmp_path / "rows.bin", dtype=np.float32, mode="r", shape=(50_000, 128))
        assert first_non_finite_row(finite) is None
        assert mapped_resident_bytes(finite) < 1 << 16, "the last chunk's pages stayed mapped"

    def test_a_large_maps_nodes_answer_leaves_its_arrays_unmapped(self, tmp_path: Path) -> None:
        """GET /nodes of a city-scale map reads a sample or a box, not its node table's pages."""
        import sys

        from epg.io.pages import release
        from epg.tasks.answers import nodes_answer
        from epg.tasks.query import MapSearch

        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
        from bench_storage import synthetic_map

        graph = load_map(storage.save_map(synthetic_map(300_000, {"localization": 4}), tmp_path / "big.epg"))
        arrays = (graph.positions, graph.rotations, graph.timestamps, graph.edges)
        inside = int((np.abs(np.asarray(graph.positions[:, :2])) <= 5.0).all(axis=1).sum())
        for array in arrays:
            release(array)
        sample = nodes_answer(MapSearch(graph), limit=1000)
        assert sample["sampled"] and len(sample["nodes"]) == 1000 and sample["total"] == len(graph)
        box = nodes_answer(MapSearch(graph), (-5.0, -5.0, 5.0, 5.0))
        assert box["total"] == inside > 0 and box["edges"] and not box["sampled"]
        resident = [mapped_resident_bytes(a) for a in arrays]
        assert all(r < 1 << 20 for r in resident), resident

    def test_gathered_rows_leave_nothing_mapped(self, mapped: np.memmap) -> None:
        from epg.io.pages import gather_rows

        table = mapped[:(len(mapped) // 64) * 64].reshape(-1, 64)
        rows = np.random.default_rng(1).integers(0, len(table), 2000)
        np.testing.assert_array_equal(gather_rows(table, rows), np.asarray(table)[rows])
        np.asarray(table).sum()
        assert mapped_resident_bytes(table) > 40 << 20
        gather_rows(table, rows)
        assert mapped_resident_bytes(table) < 1 << 20

    def test_spread_rows_are_gathered_a_span_at_a_time(self, mapped: np.memmap,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
        """A codec's training sample: a read fault may map a whole folio around a row, so rows
        spread over the tensor are read span by span, each span released before the next."""
        from epg.io import pages

        table = mapped[:(len(mapped) // 1024) * 1024].reshape(-1, 1024)
        rows = np.unique(np.linspace(0, len(table) - 1, 3000).astype(np.int64))[::-1].copy()
        resident: list[int] = []
        real = pages.release

        def measured(array: np.ndarray, begin: int = 0, end: int | None = None) -> None:
            resident.append(mapped_resident_bytes(array))
            real(array, begin, end)

        monkeypatch.setattr(pages, "release", measured)
        got = pages.gather_rows(table, rows, 1 << 20)
        assert len(resident) >= 40 and max(resident) <= 4 << 20 < table.nbytes // 8
        assert mapped_resident_bytes(table) < 1 << 20
        np.testing.assert_array_equal(got, np.asarray(table)[rows])
        np.testing.assert_array_equal(pages.gather_rows(np.asarray(table)[:100], np.array([-1, 3]), 1 << 20),
                                      np.asarray(table)[[99, 3]])

    def test_writable_and_in_memory_arrays_are_left_alone(self, mapped: np.memmap, tmp_path: Path) -> None:
        from epg.io.pages import file_mapping, scan_chunks

        private = np.memmap(mapped.filename, dtype=np.uint8, mode="c", shape=(1 << 20,))
        private[:10] = 7
        assert file_mapping(private) is None
        for _ in scan_chunks(private, 4096):
            pass
        assert (private[:10] == 7).all(), "a copy-on-write page was dropped with its edit"
        assert file_mapping(np.zeros(10)) is None and file_mapping(mapped) is not None
        assert list(map(len, scan_chunks(np.arange(10), 4))) == [4, 4, 2]


class TestStreamedEmbeddings:
    """`save_map(..., streamed=...)`: fp16 rows written chunk by chunk as they are made."""

    def test_same_bytes_as_the_held_embeddings(self, tmp_path: Path) -> None:
        g = make_graph(70)
        held = save_map(g, tmp_path / "held.epg")
        made: list[int] = []

        def rows(modality: str) -> storage.ChunkedRows:
            emb = g.embeddings[modality]
            return storage.ChunkedRows(len(g), emb.shape[1], 16,
                                       lambda i: made.append(i) or emb[16 * i:16 * (i + 1)])

        streamed = {m: rows(m) for m in g.embeddings}
        bare = replace(g, embeddings={})
        path = save_map(bare, tmp_path / "streamed.epg", streamed=streamed)
        assert path.read_bytes() == held.read_bytes()
        assert made == [0, 1, 2, 3, 4] * 2, "each chunk is made once, in order"
        loaded = load_map(path, verify=True)
        np.testing.assert_array_equal(loaded.embedding("semantic"), g.embeddings["semantic"])

    def test_a_wrong_chunk_leaves_no_map(self, tmp_path: Path) -> None:
        g = make_graph(40, {"semantic": 8})
        rows = storage.ChunkedRows(40, 8, 16, lambda i: np.zeros((16, 8), np.float16))
        with pytest.raises(MapFileError, match=r"chunk 2 .* shape"):
            save_map(replace(g, embeddings={}), tmp_path / "bad.epg", streamed={"semantic": rows})
        assert list(tmp_path.iterdir()) == []

    def test_streamed_rows_must_fit_the_map(self, tmp_path: Path) -> None:
        g = make_graph(40, {"semantic": 8})
        with pytest.raises(MapFileError, match="both held and streamed"):
            save_map(g, tmp_path / "x.epg", streamed={"semantic": storage.ChunkedRows(40, 8, 16, np.zeros)})
        with pytest.raises(MapFileError, match="rows of 40 nodes"):
            save_map(replace(g, embeddings={}), tmp_path / "x.epg",
                     streamed={"semantic": storage.ChunkedRows(39, 8, 16, np.zeros)})
        with pytest.raises(MapFileError, match="encoder gives 8-d"):
            save_map(replace(g, embeddings={}), tmp_path / "x.epg",
                     streamed={"semantic": storage.ChunkedRows(40, 9, 16, np.zeros)})

    def test_saving_a_mapped_map_keeps_at_most_a_chunk_resident(self, tmp_path: Path) -> None:
        """`save_file` writes a memory-mapped tensor in chunks and releases their pages."""
        g = make_graph(30_000, {"semantic": 768})
        loaded = load_map(save_map(g, tmp_path / "a.epg"))
        emb = loaded.embeddings["semantic"]
        from epg.io.pages import release

        release(emb)
        save_map(loaded, tmp_path / "b.epg")
        assert mapped_resident_bytes(emb) <= (16 << 20) + 8192 < emb.nbytes // 2
        assert (tmp_path / "b.epg").read_bytes() == (tmp_path / "a.epg").read_bytes()


class TestFramePaths:
    """A 10 M-node map's paths are never all Python strings at once when it is saved."""

    def test_iteration_decodes_blocks_as_indexing_does(self, monkeypatch: pytest.MonkeyPatch) -> None:
        from epg.graph import epg as epg_module
        from epg.graph.epg import FramePaths

        monkeypatch.setattr(epg_module, "_ITER_BLOCK", 3)
        texts = ["a", "é/ü", "", "frame-0001.jpg", "b", "c", "dd"]
        raw = b"".join(t.encode() for t in texts)
        ends = np.cumsum([len(t.encode()) for t in texts])
        paths = FramePaths(np.frombuffer(raw, np.uint8), ends.astype(np.int32), "root/", ".x")
        assert list(paths) == [paths[i] for i in range(len(texts))] == [f"root/{t}.x" for t in texts]
        assert list(FramePaths(b"", np.zeros(0, np.int32))) == []

    def test_affixes_hold_no_list_of_the_paths(self) -> None:
        import os
        import random
        import tracemalloc

        from epg.graph.epg import FramePaths, path_affixes

        def listed(paths: list[str]) -> tuple[str, str]:  # the definition: all paths at once
            prefix = os.path.commonprefix(paths) if paths else ""
            return prefix, os.path.commonprefix([p[len(prefix):][::-1] for p in paths])[::-1]

        rng = random.Random(0)
        pool = ["", "a", "ab", "b", "color/frame-1.jpg", "color/frame-12.jpg", ".jpg", "é.png"]
        for _ in range(2000):
            paths = [rng.choice(pool) + rng.choice(pool) for _ in range(rng.randint(0, 5))]
            assert path_affixes(paths) == listed(paths), paths
        n = 200_000
        raw = "".join(f"color/frame-{i:06d}.jpg" for i in range(n)).encode()
        many = FramePaths(raw, np.arange(1, n + 1, dtype=np.int64) * 22)
        tracemalloc.start()
        try:
            assert path_affixes(many) == ("color/frame-", ".jpg")
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 10 << 20, f"{peak / 1e6:.1f} MB traced: the paths were listed (one block: ~5)"


class TestStoredPoses:
    """A loaded map keeps its poses as stored and makes [N, 4, 4] matrices only when read."""

    def test_loaded_map_answers_without_matrices(self, tmp_path: Path) -> None:
        from epg.graph.epg import StoredPoses
        from epg.tasks.navigate import nearest_node, shortest_route
        from epg.tasks.query import MapSearch

        g = make_graph(200)
        h = load_map(save_map(g, tmp_path / "m.epg"))
        assert isinstance(h.__dict__["_poses"], StoredPoses)
        search = MapSearch(h)
        hits = search.search("localization", np.asarray(g.embeddings["localization"][:2], np.float32), 5)
        shortest_route(h, 0, len(h) - 1)
        start = nearest_node(search, g.positions[10], 30.0)
        assert isinstance(h.__dict__["_poses"], StoredPoses), "answering made the [N, 4, 4] poses"
        assert start == nearest_node(MapSearch(g), g.positions[10], 30.0)
        from epg.geometry.poses import pose_yaw_pitch

        yaw, pitch = pose_yaw_pitch(h.poses, h.grid.up)
        for hit in hits[0]:
            assert hit.yaw_deg == float(np.degrees(yaw[hit.node]))
            assert hit.pitch_deg == float(np.degrees(pitch[hit.node]))
        np.testing.assert_array_equal(h.positions, g.positions)
        np.testing.assert_array_equal(h.directions, g.poses[:, :3, 2].astype(np.float32))
        assert len(h) == len(g) and h.node_list()[5]["yaw_deg"] == g.node_list()[5]["yaw_deg"]

    def test_a_subset_or_a_compressed_copy_makes_no_matrices(self, tmp_path: Path) -> None:
        """At 10 M nodes the matrices are 1.28 GB: a sub-map (calibration, a split) and
        `compress_graph` keep the stored arrays."""
        from epg.graph.codec import CodecSpec
        from epg.graph.compress import compress_graph
        from epg.graph.epg import StoredPoses

        g = make_graph(300, {"semantic": 32})
        h = load_map(save_map(g, tmp_path / "m.epg"))
        nodes = np.arange(0, 300, 7)
        sub = h.subset(nodes)
        small = compress_graph(h, CodecSpec(True, 8), force=True)
        for made in (h, sub, small):
            assert isinstance(made.__dict__["_poses"], StoredPoses)
        np.testing.assert_array_equal(sub.poses, h.poses[nodes])
        assert_same_bytes(save_map(sub, tmp_path / "s.epg"), save_map(g.subset(nodes), tmp_path / "t.epg"))

    def test_matrices_made_once_and_edits_kept(self, tmp_path: Path) -> None:
        path = save_map(make_graph(), tmp_path / "m.epg")
        h = load_map(path)
        poses = h.poses
        assert poses is h.poses and poses.shape == (len(h), 4, 4) and poses.flags.writeable
        np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(h), 1)))
        poses[0, :3, 3] += 1.0
        np.testing.assert_array_equal(h.positions[0], poses[0, :3, 3])
        assert load_map(save_map(h, tmp_path / "n.epg")).positions[0, 0] == poses[0, 0, 3]

    def test_resaved_map_keeps_its_bytes(self, tmp_path: Path) -> None:
        path = save_map(make_graph(), tmp_path / "m.epg")
        assert_same_bytes(path, save_map(load_map(path), tmp_path / "again.epg"))

    def test_damaged_rotation_refused(self, tmp_path: Path) -> None:
        g = make_graph()
        g.poses[4, 1, 1] = np.inf
        tensors = storage._tensors(g, ("", ""))
        assert not np.isfinite(tensors["node/rotation"]).all()
        with pytest.raises(MapFileError, match="node/rotation holds non-finite"):
            storage._check_node_arrays(tensors, len(g), FORMAT_VERSION, tmp_path / "m.epg")
