"""`benchmarks/bench_storage.py --city N --serve` and `--city-map PATH`: the city benchmark's
code path on a street grid of 2,000 nodes, its map served by a real `epg serve` and asked over
HTTP (an image query end to end through the map's colour-histogram encoder, routes, the map's
info and nodes)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_storage

KINDS = ("maps", "map_info", "image_query", "navigate_corner", "navigate_near", "nodes", "nodes_box")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    folder = tmp_path_factory.mktemp("city")
    return folder / "city2000.epg", bench_storage.city_main(2000, folder, 10, code_model=True, serve=True,
                                                             requests=3)


@pytest.mark.slow
class TestCityServed:
    def test_every_answer_is_timed_over_http(self, city: tuple[Path, dict[str, Any]]) -> None:
        _, figures = city
        http = figures["http"]
        assert http["ready_s"] > 0 and http["rss_mb"] >= http["rss_ready_mb"] > 0
        assert http["peak_rss_mb"] >= http["rss_mb"]
        for kind in KINDS:
            assert "refused" not in http[kind], http[kind]
            assert http[kind]["errors"] == 0 and 0 < http[kind]["p50_ms"] <= http[kind]["p99_ms"], kind
        assert figures["localization"]["recall10"] >= 0.9

    def test_a_kept_map_is_measured_again_without_building(self, city: tuple[Path, dict[str, Any]]) -> None:
        path, figures = city
        again = bench_storage.city_figures(path, bench_storage.queries_file(path), False, 3, lambda _m: None,
                                           cold=True)
        assert "http" not in again and again["file_mb"] == figures["file_mb"] and again["cold"]
        assert again["route_graph"] == "stored" and again["route_first_s"] > 0
        assert again["localization"]["recall10"] == figures["localization"]["recall10"]

    def test_the_map_stores_the_thresholds_a_server_uses(self, city: tuple[Path, dict[str, Any]]) -> None:
        """As a built map does: `epg serve`'s warm-up does not calibrate the whole map."""
        from epg.graph.storage import load_map
        from epg.tasks.verdict import map_thresholds, stored_thresholds

        graph = load_map(city[0])
        assert stored_thresholds(graph) is not None and map_thresholds(graph) == stored_thresholds(graph)

    def test_a_map_without_thresholds_is_not_served(self, city: tuple[Path, dict[str, Any]],
                                                     tmp_path: Path) -> None:
        """A city map built before --serve: the server would calibrate all of it at warm-up."""
        from epg.graph.storage import load_map, save_map

        graph = load_map(city[0], mmap=False)
        graph.build = graph.uncalibrated_build()
        old = save_map(graph, tmp_path / "old.epg")
        with pytest.raises(SystemExit, match="no verdict thresholds"):
            bench_storage.city_figures(old, bench_storage.queries_file(old), True, 3, lambda _m: None)

    def test_the_localization_encoder_is_one_a_server_runs(self) -> None:
        from epg.encoders.base import encoder_from_saved

        record = bench_storage.city_encoders()["localization"]
        assert encoder_from_saved(record, {}).dim == bench_storage.CITY_DIMS["localization"]


@pytest.mark.slow
def test_city_compress_streams_the_fp16_map_and_compresses_it(tmp_path: Path) -> None:
    """`--city N --compress`: the fp16 city map (the build's embeddings, written chunk by chunk)
    compressed in a fresh process to codes only, its verdict calibrated on the whole map
    without decoding it, the output removed, the figures reported."""
    from epg.graph.storage import load_map

    nodes = 3000  # the smallest street grid whose codebooks save bytes (2,000 nodes keep fp16)
    figures = bench_storage.city_compress_main(nodes, tmp_path)
    written, compressed = figures["written"], figures["compress"]
    assert written["nodes"] == nodes and written["fp16_mb"] == nodes * (768 + 512) * 2 / 1e6
    assert compressed["codes_only"] and compressed["poses_as_stored"]
    assert compressed["codes_mb"] == nodes * 128 / 1e6 and compressed["output_mb"] < written["file_mb"]
    assert compressed["peak_rss_mb"] >= compressed["rss_mb"] > 0
    assert compressed["peak_rss_mb"] >= compressed["peak_verdict_rss_mb"] > 0
    verdict = compressed["thresholds"]  # calibrated on the whole map, as `epg compress` does
    assert verdict["nodes"] == nodes and verdict["simple"] is not None and verdict["bundle"] is not None
    assert compressed["decoded_whole"] == []
    fp16 = load_map(tmp_path / f"city{nodes}.fp16.epg", verify=True)
    lanes = bench_storage.city_lanes(bench_storage.city_blocks(nodes))
    np.testing.assert_array_equal(fp16.embedding("localization")[:2000], bench_storage.chunk_embeddings(
        lanes, 0, 512, bench_storage.city_basis(0)["localization"], 0)[:2000])
    assert not fp16.codes and sorted(p.name for p in tmp_path.iterdir()) == [f"city{nodes}.fp16.epg"]
