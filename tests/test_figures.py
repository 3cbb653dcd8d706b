"""The figures README.md and docs/design.md quote are what epg gives today.

Each checked figure is declared once in `FIGURES`: the page, the exact text it appears in
(whitespace as Markdown reflows it does not count), the value that text states, the function
that recomputes it and the noise it may drift by. The checks: the text is still on its page and
states that value, and the function still gives it. Only figures that recompute in a few
seconds belong here (pose passes, counts, files); a figure that needs encoders, an evaluation or
a timing names its command on the page, with when and on what it was measured.

`CITED_NAME` citations (`` `io/images.py: MAX_IMAGE_PIXELS` ``) on both pages must name
something that file defines.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest
from conftest import REPO_ROOT, dataset_path

from epg.data.detect import detect_format, open_sequence
from epg.mapping.builder import NodePlan, SequenceInput, default_build_config, inputs_scene_cloud, plan_nodes
from epg.mapping.heldout import pick_held_out

PAGES = ("README.md", "docs/design.md")
CITED_NAME = re.compile(r"`((?:[\w-]+/)*[\w-]+\.py): ([A-Za-z_]\w*)(?:\.([A-Za-z_]\w*))?")
CODE_FOLDERS = ("src", "tests", "benchmarks")


@dataclass(frozen=True)
class Figure:
    """One figure of a page and how to recompute it."""

    page: str
    text: str
    """Exact text on the page that states the figure (in words around it, so it is found once)."""
    stated: float
    recompute: Callable[[], float]
    tolerance: float = 0.0
    """How far the recomputed value may be from `stated` (the figure's stated noise)."""

    @property
    def label(self) -> str:
        return f"{self.page}: {self.text[:60]}"


def page_text(page: str) -> str:
    return " ".join((REPO_ROOT / page).read_text(encoding="utf-8").split())


@cache
def redkitchen_plan(start: int, stop: int) -> NodePlan:
    """The pose pass `epg build` runs on RedKitchen frames start:stop (no image is decoded)."""
    root = dataset_path("7scenes-redkitchen")
    inputs = [SequenceInput(open_sequence(root, detect_format(root)), frames=slice(start, stop))]
    return plan_nodes(inputs, default_build_config(inputs))


def redkitchen_nodes(start: int, stop: int) -> int:
    """Nodes of `epg build ../shared/data/7scenes-redkitchen --frames start:stop`."""
    return len(redkitchen_plan(start, stop).frame_index)


def redkitchen_held_out(start: int, stop: int) -> int:
    """Held-out frames that build encodes (`epg info --json`: stats.frames_encoded_held_out)."""
    root = dataset_path("7scenes-redkitchen")
    plan = redkitchen_plan(start, stop)
    runs = pick_held_out([(open_sequence(root, detect_format(root)), slice(start, stop), (0.0, 0.0, 0.0))],
                         plan.sequence, plan.frame_index)
    return sum(len(run.frame_index) for run in runs)


def redkitchen_cloud_kpoints() -> float:
    """Thousands of points of `epg build ../shared/data/7scenes-redkitchen --scene-cloud` (0.05 m)."""
    root = dataset_path("7scenes-redkitchen")
    cloud = inputs_scene_cloud([SequenceInput(open_sequence(root, detect_format(root)))])
    return len(cloud.points) / 1000


def constraints_pins() -> int:
    """`grep -vc '^#' constraints.txt`."""
    lines = (REPO_ROOT / "constraints.txt").read_text(encoding="utf-8").splitlines()
    return sum(1 for line in lines if not line.startswith("#"))


FIGURES = [
    Figure("README.md", "RedKitchen 1000 frames give 36 nodes (3.6 % encoded)", 36,
           lambda: redkitchen_nodes(0, 1000)),
    Figure("README.md", "1000 frames give 36 nodes (3.6 % encoded)", 3.6,
           lambda: round(100 * redkitchen_nodes(0, 1000) / 1000, 1)),
    Figure("README.md", "RedKitchen's 1000 frames give 36 nodes", 36, lambda: redkitchen_nodes(0, 1000)),
    Figure("README.md", "36 nodes and 30 held-out frames (6 runs)", 30, lambda: redkitchen_held_out(0, 1000)),
    Figure("docs/design.md", "RedKitchen's 1000 frames: 36 nodes, 30 held-out frames", 30,
           lambda: redkitchen_held_out(0, 1000)),
    Figure("docs/design.md", "frames 0:600: 20 nodes, 15", 15, lambda: redkitchen_held_out(0, 600)),
    Figure("docs/design.md", "frames 0:600: 20 nodes", 20, lambda: redkitchen_nodes(0, 600)),
    Figure("docs/design.md", "frames 0:250: 12 nodes, 10", 10, lambda: redkitchen_held_out(0, 250)),
    Figure("docs/design.md", "RedKitchen 0:300 (12 nodes) keeps 10 held-out frames", 10,
           lambda: redkitchen_held_out(0, 300)),
    Figure("docs/design.md", "RedKitchen 0:300 (12 nodes)", 12, lambda: redkitchen_nodes(0, 300)),
    Figure("README.md", "35 held-out frames live, 30 built", 30, lambda: redkitchen_held_out(0, 1000)),
    Figure("docs/design.md", "(0.4 m, 30 deg, 30 deg) gives 36 nodes", 36, lambda: redkitchen_nodes(0, 1000)),
    Figure("docs/design.md", "on RedKitchen 18.8 k points", 18.8, redkitchen_cloud_kpoints, tolerance=0.05),
    Figure("docs/design.md", "`constraints.txt` (150 packages on", 150, constraints_pins),
]


def stated_in(figure: Figure) -> bool:
    """Whether the figure's text states its value (as a whole number where it is one)."""
    value = f"{figure.stated:g}"
    return re.search(rf"(?<![\d.]){re.escape(value)}(?![\d])", figure.text) is not None


def drift(figure: Figure) -> str | None:
    """Why the page and the code disagree on `figure`, or None."""
    if figure.text not in page_text(figure.page):
        return f"{figure.page} no longer says {figure.text!r}"
    if not stated_in(figure):
        return f"{figure.text!r} does not state {figure.stated:g}"
    value = figure.recompute()
    if abs(value - figure.stated) > figure.tolerance:
        return f"{figure.page} says {figure.stated:g} ({figure.text!r}); it is {value:g} now"
    return None


def defines(path: Path, name: str, member: str | None) -> bool:
    text = path.read_text(encoding="utf-8")
    top = re.search(rf"^(?:\s*(?:async def|def|class) {name}\b|{name}\s*[:=])", text, re.MULTILINE)
    if top is None or member is None:
        return top is not None
    return re.search(rf"^\s+(?:def {member}\b|{member}\s*[:=])", text[top.start():], re.MULTILINE) is not None


def broken_names(pages: tuple[str, ...] = PAGES) -> list[str]:
    """`page: file.py: NAME` for each citation whose file does not define NAME (or holds no such file)."""
    files = [p for folder in CODE_FOLDERS for p in (REPO_ROOT / folder).rglob("*.py")]
    broken = []
    for page in pages:
        for cited, name, member in sorted(set(CITED_NAME.findall(page_text(page)))):
            candidates = [p for p in files if p.as_posix().endswith("/" + cited)]
            if not any(defines(p, name, member or None) for p in candidates):
                broken.append(f"{page}: {cited}: {name}{'.' + member if member else ''}")
    return broken


class TestFigures:
    @pytest.mark.parametrize("figure", FIGURES, ids=lambda f: f.label)
    def test_the_page_states_it_and_the_code_gives_it(self, figure: Figure) -> None:
        assert drift(figure) is None, drift(figure)

    def test_a_drifted_or_reworded_figure_is_caught(self) -> None:
        pins = "`constraints.txt` (150 packages on"
        assert drift(Figure("docs/design.md", pins, 150, lambda: 151)) == (
            f"docs/design.md says 150 ({pins!r}); it is 151 now")
        assert "does not state 149" in str(drift(Figure("docs/design.md", pins, 149, lambda: 149)))
        assert "no longer says" in str(drift(Figure("README.md", "a figure nobody wrote 7", 7, lambda: 7)))
        assert drift(Figure("docs/design.md", pins, 150, lambda: 152, tolerance=2)) is None


class TestCitedNames:
    def test_every_cited_name_is_defined_where_cited(self) -> None:
        assert broken_names() == []

    def test_the_checker_sees_a_wrong_name(self, tmp_path: Path) -> None:
        page = tmp_path / "page.md"
        page.write_text("capped (`serve/service.py: MAX_PIXELS`), (`io/images.py: MAX_IMAGE_PIXELS`), "
                        "(`service.py: ServedMap.lock`), (`service.py: ServedMap.nothing`)")
        assert broken_names((str(page),)) == [f"{page}: serve/service.py: MAX_PIXELS",
                                              f"{page}: service.py: ServedMap.nothing"]
