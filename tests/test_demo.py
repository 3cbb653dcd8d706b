"""`epg demo` end to end, and its report.html in a real headless Chromium."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

pytest.importorskip("moderngl")

from browser import find_chromium, render_in_browser

from epg.cli.main import main


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "run"
    assert main(["demo", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.slow
class TestDemo:
    def test_every_capability_ran_and_was_right(self, demo: Path) -> None:
        facts = json.loads((demo / "demo.json").read_text())["facts"]
        assert facts["map"]["frames_encoded"] == facts["map"]["nodes"] < facts["map"]["frames_seen"] / 5
        assert facts["text_query"]["target_share"] > 0.05  # the top node really shows a sofa
        assert facts["disambiguation"]["groups"] >= 2
        assert sorted(set(facts["disambiguation"]["rooms"]))[:2] == [0, 2]  # the two cat photos
        assert facts["image_query"]["top1_distance_m"] < 1.0
        assert facts["navigation"]["reachable"] and facts["navigation"]["waypoints"] > 2
        reloc = facts["relocalization"]
        assert sum(r["icp_bundle_m"] < 0.3 for r in reloc) >= len(reloc) // 2
        assert {r["verdict"] for r in reloc} <= {"known", "unknown", "undetermined"}
        assert "<th>verdict</th>" in (demo / "report.html").read_text()
        record = json.loads((demo / "demo.json").read_text())
        assert record["cpu_s"].keys() == record["timings"].keys()
        assert record["cpu_s"]["world"] > 1.0  # the rendering child's CPU counts
        assert "<th>CPU seconds</th>" in (demo / "report.html").read_text()
        for name in ("report.html", "view.html", "map.epg", "route.png"):
            assert (demo / name).stat().st_size > 1000

    def test_a_second_run_reuses_the_world(self, demo: Path, capsys: pytest.CaptureFixture) -> None:
        before = (demo / "world" / "world.json").stat().st_mtime_ns
        assert main(["demo", "--out", str(demo), "--quiet"]) == 0
        assert (demo / "world" / "world.json").stat().st_mtime_ns == before
        assert "report.html" in capsys.readouterr().out

    @pytest.mark.skipif(find_chromium() is None, reason="Chromium not installed (apt-get install chromium)")
    def test_report_renders_in_chromium(self, demo: Path, tmp_path: Path) -> None:
        result = render_in_browser(
            demo / "report.html", tmp_path / "report.png", width=1200, height=2400, settle_s=2.0,
            evaluate={"images": "[...document.images].filter(i => i.complete && i.naturalWidth > 0).length",
                      "all_images": "document.images.length",
                      "iframe": "document.querySelector('iframe').getAttribute('src')"})
        assert result.console_errors == []
        assert result.network_requests == []
        assert result.evaluations["images"] == result.evaluations["all_images"] >= 8
        assert result.evaluations["iframe"] == "view.html"
        image = cv2.imread(str(result.screenshot_path))
        assert image.std() > 20
        # the 3-D view the report embeds (a file:// iframe is opaque to the page, so open it alone)
        view = render_in_browser(demo / "view.html", tmp_path / "view.png", settle_s=2.0,
                                 ready_js="document.querySelectorAll('canvas').length > 0")
        assert view.ready and view.console_errors == [] and view.network_requests == []
