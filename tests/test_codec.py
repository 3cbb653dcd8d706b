"""OPQ/PQ codecs: round trip, recall against exact search, maps with codes on disk, multi-map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hardening import assert_same_bytes
from safetensors.numpy import load_file
from test_storage import make_graph

from epg.cli.main import main
from epg.errors import EpgError, MapFileError
from epg.graph import storage
from epg.graph.codec import MIN_CODEC_NODES, CodecError, CodecSpec, train_codec
from epg.graph.compress import compress_graph
from epg.graph.storage import load_map, read_header, save_map
from epg.tasks.index import EmbeddingIndex, PQIndex
from epg.tasks.query import MapHit, MapSearch, MultiMapSearch, QueryHit


def structured(n: int, d: int, seed: int = 0, rank: int = 12) -> np.ndarray:
    """Unit rows: cluster centres plus a low-rank within-place variation and a little noise
    (what image embeddings of a map look like; i.i.d. noise is incompressible by design)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(max(n // 100, 4), d))
    basis = rng.normal(size=(rank, d)) / np.sqrt(rank)
    x = (centres[rng.integers(0, len(centres), n)] + 0.6 * rng.normal(size=(n, rank)) @ basis
         + 0.05 * rng.normal(size=(n, d)))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def recall_at(truth: np.ndarray, got: np.ndarray) -> float:
    return float(np.mean([len(set(t) & set(g)) / len(t) for t, g in zip(truth, got)]))


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    x = structured(2100, 96, seed=3)
    return x[100:], x[:100]


class TestCodec:
    def test_spec_parsing(self) -> None:
        assert CodecSpec.parse("opq64") == CodecSpec(True, 64, 8)
        assert CodecSpec.parse("pq16x6") == CodecSpec(False, 16, 6)
        assert CodecSpec.parse("OPQ32").name == "opq32"
        for bad in ("zip", "opq", "opq0", "pq8x9"):
            with pytest.raises(CodecError):
                CodecSpec.parse(bad)

    def test_round_trip_and_recall_against_exact(self, data: tuple[np.ndarray, np.ndarray]) -> None:
        base, queries = data
        codec = train_codec(base, CodecSpec(True, 16, 8))
        codes = codec.encode(base)
        assert codes.dtype == np.uint8 and codes.shape == (len(base), 16)
        decoded = codec.decode(codes)
        rel = np.linalg.norm(decoded - base) / np.linalg.norm(base)
        assert rel < 0.35
        np.testing.assert_array_equal(codec.encode(decoded), codec.encode(codec.decode(codes)))
        truth = EmbeddingIndex(base, "exact").search(queries, 10).ids
        pq = PQIndex(codec, codes).search(queries, 10)
        assert recall_at(truth, pq.ids) >= 0.6
        reranked = PQIndex(codec, codes, base.astype(np.float16), rerank=100).search(queries, 10)
        assert recall_at(truth, reranked.ids) >= 0.95
        assert np.all(np.diff(reranked.scores, axis=1) <= 1e-6)
        plain = train_codec(base, CodecSpec(False, 16, 8))
        assert recall_at(truth, PQIndex(plain, plain.encode(base)).search(queries, 10).ids) >= 0.5

    def test_deterministic(self, data: tuple[np.ndarray, np.ndarray]) -> None:
        base = data[0][:300]
        a, b = train_codec(base, CodecSpec(True, 8)), train_codec(base, CodecSpec(True, 8))
        np.testing.assert_array_equal(a.encode(base), b.encode(base))

    def test_small_sets_use_fewer_bits_and_odd_dims_pad(self) -> None:
        x = structured(36, 35, seed=1)
        codec = train_codec(x, CodecSpec(True, 64, 8))
        assert codec.nbits == 5 and codec.m == 35 and codec.code_size == 22
        assert np.linalg.norm(codec.decode(codec.encode(x)) - x) / np.linalg.norm(x) < 0.2
        odd = train_codec(structured(64, 100), CodecSpec(True, 16))
        assert odd.d_out == 112 and odd.m == 16 and odd.nbits == 6 and not odd.opq
        with pytest.raises(CodecError, match="at least"):
            train_codec(x[: MIN_CODEC_NODES - 1])

    def test_bad_queries(self, data: tuple[np.ndarray, np.ndarray]) -> None:
        codec = train_codec(data[0][:500], CodecSpec(True, 8))
        with pytest.raises(EpgError, match="96-d"):
            PQIndex(codec, codec.encode(data[0][:500])).search(np.zeros(5, np.float32))


class TestMappedInput:
    """A map's fp16 rows, memory-mapped, are read in chunks whose pages are released: training
    and encoding hold one chunk of them, not the map (10 M nodes: 25.6 GB)."""

    def test_encode_and_train_keep_at_most_a_chunk_resident(self, tmp_path: Path) -> None:
        from test_storage import mapped_resident_bytes

        x = structured(40_000, 128, seed=6).astype(np.float16)
        x.tofile(tmp_path / "rows.bin")
        mapped = np.memmap(tmp_path / "rows.bin", dtype=np.float16, mode="r", shape=x.shape)
        codec = train_codec(mapped, CodecSpec(False, 16))
        assert mapped_resident_bytes(mapped) < 1 << 20, "training left the sampled rows' pages mapped"
        codes = codec.encode(mapped, chunk=4096)
        assert mapped_resident_bytes(mapped) < 1 << 20, "encoding left the rows' pages mapped"
        np.testing.assert_array_equal(codes, codec.encode(x))
        np.testing.assert_array_equal(codec.encode(x.tolist()[:10]), codes[:10])

    def test_compressing_a_loaded_map_reads_its_rows_once(self, tmp_path: Path) -> None:
        from test_storage import mapped_resident_bytes

        g = make_graph(40_000, {"semantic": 128})
        g.embeddings = {"semantic": structured(40_000, 128, 7).astype(np.float16)}
        h = load_map(save_map(g, tmp_path / "m.epg"), verify=True)
        small = compress_graph(h, CodecSpec(True, 16))
        assert mapped_resident_bytes(h.embeddings["semantic"]) < 1 << 20
        in_memory = compress_graph(g, CodecSpec(True, 16))
        np.testing.assert_array_equal(small.codes["semantic"], in_memory.codes["semantic"])


class TestCompressedMap:
    def graph(self) -> object:
        g = make_graph(600, {"semantic": 96, "localization": 64})
        g.embeddings = {"semantic": structured(600, 96, 4).astype(np.float16),
                        "localization": structured(600, 64, 5).astype(np.float16)}
        return g

    def test_saved_loaded_and_searched(self, tmp_path: Path) -> None:
        g = self.graph()
        small = compress_graph(g, CodecSpec(True, 16), force=True)
        assert set(small.codes) == {"semantic", "localization"} and not small.embeddings
        path = save_map(small, tmp_path / "small.epg")
        h = load_map(path)
        assert h.codecs["semantic"].record() == small.codecs["semantic"].record()
        np.testing.assert_array_equal(h.codes["semantic"], small.codes["semantic"])
        assert isinstance(h.codes["semantic"], np.memmap)
        assert h.summary()["codecs"]["semantic"]["fp16_kept"] is False
        assert h.node_table_bytes() < g.node_table_bytes()
        search = MapSearch(h)
        assert search.index("semantic").kind == "pq"
        query = np.asarray(g.embeddings["semantic"][7], np.float32)
        assert search.search("semantic", query[None], 1)[0][0].node == 7
        assert h.embedding("semantic").shape == (600, 96)
        assert_same_bytes(save_map(h, tmp_path / "again.epg"), path)

    def test_compressed_maps_merge_into_decoded_fp16(self) -> None:
        from epg.mapping.merge import merge_maps

        small = compress_graph(self.graph(), CodecSpec(True, 16), force=True)
        other = compress_graph(self.graph(), CodecSpec(True, 8), force=True)
        merged = merge_maps(small, other, offset_b=(100.0, 0.0, 0.0))
        assert set(merged.embeddings) == {"semantic", "localization"} and not merged.codes
        assert set(merged.sequence.tolist()) == {0, 1}
        row_of = {int(f): r for r, f in enumerate(small.frame_index.tolist())}
        for modality in ("semantic", "localization"):
            rows = [row_of[int(f)] for f in merged.frame_index]
            a, b = small.embedding(modality)[rows], other.embedding(modality)[rows]
            np.testing.assert_array_equal(merged.embeddings[modality],
                                          np.where((merged.sequence == 0)[:, None], a, b))

    def test_maps_of_one_codec_merge_their_codes(self) -> None:
        from epg.mapping.merge import merge_maps

        small = compress_graph(self.graph(), CodecSpec(True, 16), force=True)
        merged = merge_maps(small, small, offset_b=(100.0, 0.0, 0.0))
        assert set(merged.codes) == {"semantic", "localization"} and not merged.embeddings
        assert not small._decoded and set(merged.sequence.tolist()) == {0, 1}
        row_of = {int(f): r for r, f in enumerate(small.frame_index.tolist())}
        rows = [row_of[int(f)] for f in merged.frame_index]
        np.testing.assert_array_equal(merged.codes["semantic"], small.codes["semantic"][rows])
        assert merged.codecs["semantic"] is small.codecs["semantic"]

    def test_kept_fp16_reranks_exactly(self, tmp_path: Path) -> None:
        g = self.graph()
        coded = compress_graph(g, CodecSpec(True, 8), keep_fp16=True, force=True)
        both = load_map(save_map(coded, tmp_path / "b.epg"))
        assert set(both.embeddings) == set(both.codes) == {"semantic", "localization"}
        q = structured(20, 96, 9)
        exact = EmbeddingIndex(g.embeddings["semantic"], "exact").search(q, 5).ids
        assert recall_at(exact, MapSearch(both, index_kind="pq").index("semantic").search(q, 5).ids) >= 0.95

    def test_unknown_codec_is_refused(self, tmp_path: Path) -> None:
        path = save_map(compress_graph(self.graph(), CodecSpec(True, 8), force=True), tmp_path / "m.epg")
        tensors = load_file(str(path))
        meta = read_header(path)[1]
        meta["codecs"]["semantic"]["kind"] = "lattice-vq"
        storage.save_file(tensors, tmp_path / "bad.epg", metadata={"epg": json.dumps(meta)},
                          header_checksum=True)
        with pytest.raises(MapFileError, match="codec 'lattice-vq', unknown"):
            load_map(tmp_path / "bad.epg")
        meta["codecs"]["semantic"] |= {"kind": "opq-pq", "format": 99}
        storage.save_file(tensors, tmp_path / "bad.epg", metadata={"epg": json.dumps(meta)},
                          header_checksum=True)
        with pytest.raises(MapFileError, match="format 99"):
            load_map(tmp_path / "bad.epg")
        del meta["codecs"]["semantic"]
        storage.save_file(tensors, tmp_path / "bad.epg", metadata={"epg": json.dumps(meta)},
                          header_checksum=True)
        with pytest.raises(MapFileError, match="without a codec record"):
            load_map(tmp_path / "bad.epg")

    def test_small_maps_keep_fp16_unless_forced(self) -> None:
        g = make_graph(10, {"semantic": 32})
        assert compress_graph(g, CodecSpec(), force=True) is g
        g = self.graph()
        said: list[str] = []
        kept = compress_graph(g, CodecSpec(True, 16), log=said.append)
        assert not kept.codes and set(kept.embeddings) == set(g.embeddings)
        assert "outweighs" in said[0]
        assert set(compress_graph(g, CodecSpec(True, 4, 4)).codes) == {"semantic", "localization"}

    def test_compress_command(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        src = save_map(self.graph(), tmp_path / "m.epg")
        out = tmp_path / "s.epg"
        assert main(["compress", str(src), "-o", str(out), "--bytes", "16", "--force"]) == 0
        assert load_map(out).node_table_bytes() < load_map(src).node_table_bytes() / 2
        assert "16 B/node instead of 192 B" in capsys.readouterr().err
        with pytest.raises(SystemExit) as refused:  # the shared number check, at parse time
            main(["compress", str(src), "-o", str(out), "--bytes", "0"])
        assert refused.value.code == 2 and "--bytes" in capsys.readouterr().err
        assert main(["info", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["codecs"]["localization"]["code_size"] == 16


    def test_compressing_a_compressed_map_is_refused(self, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
        src = save_map(self.graph(), tmp_path / "m.epg")
        once = tmp_path / "once.epg"
        assert main(["compress", str(src), "-o", str(once), "--bytes", "16", "--force"]) == 0
        capsys.readouterr()
        rc = main(["compress", str(once), "-o", str(tmp_path / "twice.epg"), "--force"])
        err = capsys.readouterr().err
        assert rc == 2 and "already compressed" in err and "opq16" in err, err
        assert not (tmp_path / "twice.epg").exists()

    def test_compressing_onto_the_input_is_refused(self, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
        src = save_map(self.graph(), tmp_path / "m.epg")
        before = src.read_bytes()
        rc = main(["compress", str(src), "-o", str(src), "--bytes", "16", "--force"])
        err = capsys.readouterr().err
        assert rc == 2 and "also an input" in err, err
        assert_same_bytes(src.read_bytes(), before)

    @pytest.mark.parametrize("quiet", [False, True])
    def test_the_message_names_the_codec_really_used(self, tmp_path: Path, quiet: bool,
                                                     capsys: pytest.CaptureFixture) -> None:
        src = save_map(self.graph(), tmp_path / "m.epg")
        out = tmp_path / "s.epg"
        assert main(["compress", str(src), "-o", str(out), "--bytes", "1024", "--force",
                     *(["--quiet"] if quiet else [])]) == 0
        err = capsys.readouterr().err
        last = err.strip().splitlines()[-1]
        used = {m: c.name for m, c in load_map(out).codecs.items()}
        assert used == {"semantic": "opq96", "localization": "opq64"}
        assert "semantic opq96" in last and "localization opq64" in last and "(opq1024" not in last, last
        assert "96 B instead of 1024: one sub-quantiser per dimension" in err, err

    def test_nothing_compressed_says_so(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        src = save_map(make_graph(30, {"semantic": 96}), tmp_path / "m.epg")
        assert main(["compress", str(src), "-o", str(tmp_path / "s.epg")]) == 0
        assert "nothing compressed" in capsys.readouterr().err.strip().splitlines()[-1]


class TestMultiMap:
    @staticmethod
    def hit(node: int, score: float) -> QueryHit:
        return QueryHit(node, score, (0.0, 0.0, 0.0), 0.0, 0.0, f"{node}.png")

    def test_merge_order_by_score_with_map_names(self, tmp_path: Path) -> None:
        a = make_graph(40, {"semantic": 16}, seed=1)
        b = make_graph(30, {"semantic": 16}, seed=2)
        q = np.asarray(b.embeddings["semantic"][4], np.float32)[None]
        multi = MultiMapSearch({"a": MapSearch(a), "b": MapSearch(b)})
        hits = multi.embeddings("semantic", q, 6)[0]
        assert isinstance(hits[0], MapHit) and (hits[0].map, hits[0].hit.node) == ("b", 4)
        scores = [h.score for h in hits]
        assert scores == sorted(scores, reverse=True) and len(hits) == 6
        every = sorted([(s.score, "a") for s in MapSearch(a).search("semantic", q, 6)[0]]
                       + [(s.score, "b") for s in MapSearch(b).search("semantic", q, 6)[0]], reverse=True)
        assert [h.map for h in hits] == [m for _, m in every[:6]]
        assert hits[0].to_json()["map"] == "b" and hits[0].to_json()["node"] == 4

    def test_ties_keep_map_order_and_encoders_must_match(self) -> None:
        a = make_graph(20, {"semantic": 16}, seed=1)
        q = np.asarray(a.embeddings["semantic"][0], np.float32)[None]
        hits = MultiMapSearch({"x": MapSearch(a), "y": MapSearch(a)}).embeddings("semantic", q, 2)[0]
        assert [(h.map, h.hit.node) for h in hits] == [("x", 0), ("y", 0)]
        other = make_graph(20, {"semantic": 8}, seed=1)
        with pytest.raises(MapFileError, match="different semantic encoders"):
            MultiMapSearch({"x": MapSearch(a), "y": MapSearch(other)}).embeddings("semantic", q, 2)

    def test_query_command_over_two_maps(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        from test_cli_build import write_folder_dataset

        data = write_folder_dataset(tmp_path / "d", n=120)
        for name, frames in (("one", "0:60"), ("two", "60:120")):
            assert main(["build", str(data), "-o", str(tmp_path / f"{name}.epg"), "--quiet",
                         "--frames", frames]) == 0
        image = str(load_map(tmp_path / "two.epg").image_path(2))
        capsys.readouterr()
        assert main(["query", str(tmp_path / "one.epg"), str(tmp_path / "two.epg"), "--image", image,
                     "-k", "4", "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["maps"] == ["one", "two"] and out["results"][0]["map"] == "two"
        assert out["results"][0]["node"] == 2
        assert [r["score"] for r in out["results"]] == sorted((r["score"] for r in out["results"]),
                                                              reverse=True)


@pytest.fixture(scope="module")
def coded() -> object:
    """A codes-only map of 2,500 nodes (plain PQ: OPQ training would cost the test 30 s)."""
    g = make_graph(2500, {"semantic": 64, "localization": 32})
    g.embeddings = {"semantic": structured(2500, 64, 6).astype(np.float16),
                    "localization": structured(2500, 32, 7).astype(np.float16)}
    return compress_graph(g, CodecSpec(False, 16), force=True)


class TestCodesOnlyAtScale:
    """Maps that keep only codes (what 10 M nodes fit in): a fast-scan index built from the
    codes in chunks, stored in the map, re-scored by the codes; nothing decodes a whole map."""

    def test_stored_fastscan_matches_the_codes_ranking(self, coded: object, tmp_path: Path) -> None:
        from epg.tasks.index import ROUTES, CodeScanIndex, store_indexes

        stored = store_indexes(coded, "fastscan")  # type: ignore[arg-type]
        assert {s.modality: s.kind for s in stored if s.modality != ROUTES} == {
            "semantic": "fastscan", "localization": "fastscan"}
        h = load_map(save_map(coded, tmp_path / "indexed.epg"))  # type: ignore[arg-type]
        search = MapSearch(h)
        assert isinstance(search.index("semantic").index, CodeScanIndex)
        q = structured(30, 64, 8)
        pq = PQIndex(h.codecs["semantic"], h.codes["semantic"]).search(q, 10)
        got = search.index("semantic").search(q, 10)
        assert recall_at(pq.ids, got.ids) >= 0.95
        same = got.ids[:, 0] == pq.ids[:, 0]
        np.testing.assert_allclose(got.scores[same, 0], pq.scores[same, 0], rtol=1e-4, atol=1e-5)
        assert not h._decoded  # the search read candidates' codes, never all of them decoded

    def test_built_in_chunks(self, coded: object, monkeypatch: pytest.MonkeyPatch) -> None:
        from epg.graph.codec import PQCodec
        from epg.tasks import index

        rows: list[int] = []
        real = PQCodec.decode_rotated

        def counted(self: PQCodec, codes: np.ndarray) -> np.ndarray:
            rows.append(len(codes))
            return real(self, codes)

        monkeypatch.setattr(index, "_ADD_CHUNK", 512)
        monkeypatch.setattr(index, "FASTSCAN_TRAIN", 1000)
        monkeypatch.setattr(PQCodec, "decode_rotated", counted)
        built = index.CodeScanIndex(coded.codecs["localization"], coded.codes["localization"])  # type: ignore[attr-defined]
        assert built.index.ntotal == 2500 and max(rows) <= 1000 and sum(rows) == 1000 + 2500

    def test_rows_decode_only_what_is_asked(self, coded: object) -> None:
        from dataclasses import replace

        fresh = replace(coded)  # type: ignore[type-var]
        rows = np.array([5, 3, 2400])
        got = fresh.embedding_rows("semantic", rows)
        assert not fresh._decoded
        np.testing.assert_array_equal(got, fresh.embedding("semantic")[rows].astype(np.float32))

    def test_a_stored_index_of_other_codes_is_refused(self, coded: object) -> None:
        from epg.tasks.index import CodeScanIndex

        data = CodeScanIndex(coded.codecs["semantic"], coded.codes["semantic"]).to_bytes()  # type: ignore[attr-defined]
        with pytest.raises(MapFileError, match="does not match the map's codes"):
            CodeScanIndex.from_bytes(data, coded.codecs["semantic"], coded.codes["semantic"][:100])  # type: ignore[attr-defined]
        with pytest.raises(MapFileError, match="corrupt"):
            CodeScanIndex.from_bytes(data[:50], coded.codecs["semantic"], coded.codes["semantic"])  # type: ignore[attr-defined]


class TestFastScanShards:
    """One query's fast scan split over the cores (`FastScanShards`): the same candidates,
    ranking and stored bytes as the whole index, and the same errors for damaged data."""

    def test_same_candidates_and_ranking_as_the_whole_index(self, coded: object) -> None:
        from epg.tasks.index import CodeScanIndex, FastScanShards

        codec, codes = coded.codecs["semantic"], coded.codes["semantic"]  # type: ignore[attr-defined]
        whole = CodeScanIndex(codec, codes, shards=1)
        split = CodeScanIndex(codec, codes, shards=3)
        assert isinstance(split.index, FastScanShards) and len(split.index.shards) == 3
        assert sum(s.ntotal for s in split.index.shards) == 2500
        q = codec.rotate(structured(30, 64, 8))
        s1, i1 = whole.index.search(q, 100)
        s3, i3 = split.index.search(q, 100)
        np.testing.assert_array_equal(s1, s3)
        for scores, a, b in zip(s1, i1, i3):  # ties at the 100th score may pick either node
            above = scores > scores[-1]
            assert set(a[above]) == set(b[above])
        a, b = whole.search(structured(30, 64, 8), 10), split.search(structured(30, 64, 8), 10)
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.scores, b.scores)

    def test_stores_the_bytes_of_the_whole_index(self, coded: object) -> None:
        from epg.tasks.index import CodeScanIndex, FastScanShards

        codec, codes = coded.codecs["localization"], coded.codes["localization"]  # type: ignore[attr-defined]
        data = CodeScanIndex(codec, codes, shards=1).to_bytes()
        split = CodeScanIndex.from_bytes(data, codec, codes, shards=2)
        assert isinstance(split.index, FastScanShards)
        np.testing.assert_array_equal(split.to_bytes(), data)

    @pytest.mark.parametrize("shards", [1, 3])
    def test_damaged_or_mismatched_data_is_refused_as_before(self, coded: object, shards: int) -> None:
        from epg.tasks.index import CodeScanIndex

        codec, codes = coded.codecs["semantic"], coded.codes["semantic"]  # type: ignore[attr-defined]
        data = CodeScanIndex(codec, codes, shards=1).to_bytes()
        with pytest.raises(MapFileError, match="does not match the map's codes"):
            CodeScanIndex.from_bytes(data, codec, codes[:100], shards=shards)
        with pytest.raises(MapFileError, match="corrupt"):
            CodeScanIndex.from_bytes(data[:50], codec, codes, shards=shards)

    def test_shards_follow_the_cores_above_the_floor(self, monkeypatch: pytest.MonkeyPatch) -> None:
        from epg.tasks import index

        monkeypatch.setattr(index.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
        assert [index.scan_shards(n * index.SHARD_MIN) for n in (0, 1, 2, 3, 10)] == [1, 1, 2, 3, 3]

    def test_a_stored_map_searches_split_by_default(self, coded: object, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
        from epg.tasks import index

        index.store_indexes(coded, "fastscan")  # type: ignore[arg-type]
        h = load_map(save_map(coded, tmp_path / "indexed.epg"))  # type: ignore[arg-type]
        whole = MapSearch(h).index("semantic").search(structured(20, 64, 9), 10)
        monkeypatch.setattr(index, "SHARD_MIN", 1000)
        monkeypatch.setattr(index.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
        search = MapSearch(load_map(tmp_path / "indexed.epg"))
        assert len(search.index("semantic").index.index.shards) == 2  # type: ignore[union-attr]
        split = search.index("semantic").search(structured(20, 64, 9), 10)
        np.testing.assert_array_equal(whole.ids, split.ids)


def test_the_verdict_fingerprint_of_codes_decodes_nothing_whole() -> None:
    """`epg verify` compares the stored thresholds' fingerprint: on a codes-only map its CRC-32
    is of the decode made chunk by chunk (10 M nodes: 10 GB of fp16 never made), the same bytes
    as the whole decode's, across a chunk boundary."""
    from epg.graph.codec import DECODE_CHUNK
    from epg.tasks.verdict import embedding_fingerprint, localization_dim

    codec = train_codec(structured(2000, 64, seed=8), CodecSpec(False, 8))
    n = DECODE_CHUNK + 1000
    g = make_graph(n, {})
    g.codes = {"localization": np.random.default_rng(0).integers(0, 256, (n, 8), dtype=np.uint8)}
    g.codecs = {"localization": codec}
    fingerprint = embedding_fingerprint(g)
    assert localization_dim(g) == 64 and not g._decoded
    assert fingerprint == f"{n}:{storage.tensor_checksum(g.embedding('localization'))}:none"
