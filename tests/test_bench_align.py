"""`benchmarks/bench_align.py --kitti SEQUENCE_DIR`: the KITTI case's code path, on a KITTI
odometry folder written from a generated world's two walks (no real KITTI here)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from layouts import write_kitti_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_align


@pytest.fixture(scope="module")
def kitti(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Sequence 00: walk1 then walk2, every 2nd frame kept (a partial download: frame numbers
    with gaps, the full poses file)."""
    root = tmp_path_factory.mktemp("kitti")
    write_kitti_sequence([small_world / "walk1", small_world / "walk2"], root, "00")
    images = root / "sequences" / "00" / "image_2"
    for image in sorted(images.glob("*.png"))[1::2]:
        image.unlink()
    return root / "sequences" / "00"


@pytest.mark.slow
class TestKittiCase:
    def test_the_second_half_is_aligned_to_the_first_or_refused_with_a_reason(
            self, kitti: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        rows = bench_align.kitti_rows(tmp_path, kitti, 1, np.random.default_rng(0), dl=0.5)
        assert len(rows) == 1 and rows[0]["case"].startswith("KITTI 00 ") and rows[0]["clouds"] is False
        row = rows[0]
        if row["verdict"] == "known":
            assert row["error_m"] <= 0.25 and row["error_deg"] <= 3.0, row
        else:
            assert row["reason"], row
        assert (tmp_path / "kitti-00-a.epg").exists() and (tmp_path / "kitti-00-b.epg").exists()
        lines = bench_align.table(rows, [])
        assert any(line.startswith("| KITTI 00 ") for line in lines)
