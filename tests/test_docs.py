"""The pages under docs/ stay true to the code.

- docs/design.md: its sections are numbered once each, and every citation of it in the
  repository (`docs/design.md section N`, or a `design.md#anchor` link) names a section that
  exists; nothing cites the design notes outside the repository any more.
- docs/api.md: exactly what `python -m epg.serve.openapi_doc docs/api.md` writes now.
- docs/format.md: every tensor and header field a saved map holds is documented, and every
  format version this epg reads has its section.
"""

from __future__ import annotations

import re
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from epg.graph import storage
from epg.graph.codec import CodecSpec
from epg.graph.compress import compress_graph
from epg.graph.epg import HELD_OUT_BUNDLE, HELD_OUT_EMBEDDING, HELD_OUT_POSE
from epg.graph.scene import SCENE_VOXEL_KEY
from epg.tasks.index import store_indexes

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DESIGN = DOCS / "design.md"
SECTION_HEADING = re.compile(r"^## (\d+)\. (.+)$", re.MULTILINE)
SECTION_CITATION = re.compile(r"docs/design\.md,? section (\d+)")
ANCHOR_LINK = re.compile(r"design\.md#([A-Za-z0-9_-]+)")
OUTSIDE_NOTES = "DESIGN" + ".md"


def heading_anchor(title: str) -> str:
    """The anchor GitHub gives a Markdown heading: lower case, punctuation dropped, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", title.strip().lower()).replace(" ", "-")


def design_sections(text: str) -> dict[int, str]:
    """Section number -> its heading's anchor (`## 4. The 5-D grid` -> 4: `4-the-5-d-grid`)."""
    return {int(n): heading_anchor(f"{n}. {title}") for n, title in SECTION_HEADING.findall(text)}


def cited_files() -> list[Path]:
    """Every file of the repository that may cite docs/design.md (but this one's examples)."""
    files = [p for folder in ("src", "tests", "benchmarks") for p in (ROOT / folder).rglob("*.py")
             if p != Path(__file__)]
    return sorted([*files, ROOT / "README.md", *DOCS.glob("*.md")])


def broken_citations(files: list[Path], sections: dict[int, str]) -> list[str]:
    """`file:line: ...` for each citation of a section number or anchor that does not exist."""
    anchors = set(sections.values())
    broken = []
    for path in files:
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{number}"
            broken += [f"{where}: section {n}" for n in SECTION_CITATION.findall(line)
                       if int(n) not in sections]
            broken += [f"{where}: #{a}" for a in ANCHOR_LINK.findall(line) if a not in anchors]
    return broken


class TestDesignRecord:
    def test_sections_are_numbered_once_in_order(self) -> None:
        numbers = [int(n) for n, _ in SECTION_HEADING.findall(DESIGN.read_text(encoding="utf-8"))]
        assert numbers == list(range(1, len(numbers) + 1)), numbers

    def test_every_citation_names_a_section(self) -> None:
        sections = design_sections(DESIGN.read_text(encoding="utf-8"))
        assert not broken_citations(cited_files(), sections)

    def test_the_code_cites_it(self) -> None:
        citing = [p for p in cited_files() if p.suffix == ".py"
                  and SECTION_CITATION.search(p.read_text(encoding="utf-8"))]
        assert len(citing) >= 4, citing

    def test_nothing_cites_the_notes_outside_the_repository(self) -> None:
        stale = [f"{p.relative_to(ROOT)}:{i}" for p in cited_files()
                 for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
                 if OUTSIDE_NOTES in line]
        assert not stale, f"cite docs/design.md sections instead: {stale}"

    def test_checker_sees_a_broken_citation(self, tmp_path: Path) -> None:
        sections = design_sections("## 1. What an EPG is\n\n## 2. The 5-D grid\n")
        assert sections == {1: "1-what-an-epg-is", 2: "2-the-5-d-grid"}
        module = tmp_path / "m.py"
        module.write_text('"""See docs/design.md section 2 and docs/design.md section 9."""\n'
                          "# [grid](design.md#2-the-5-d-grid), [gone](design.md#7-old)\n")
        assert broken_citations([module], sections) == [f"{module}:1: section 9", f"{module}:2: #7-old"]


@pytest.fixture(scope="module")
def openapi_doc() -> ModuleType:
    """`epg.serve.openapi_doc` (skips without the serve extra)."""
    pytest.importorskip("fastapi")
    from epg.serve import openapi_doc

    return openapi_doc


class TestApiPage:
    def test_committed_page_is_what_the_generator_writes(self, openapi_doc: ModuleType) -> None:
        committed = (DOCS / "api.md").read_text(encoding="utf-8")
        assert committed == openapi_doc.api_markdown(), (
            f"docs/api.md is stale: run `{openapi_doc.REGENERATE}` and commit it")

    def test_every_endpoint_and_schema_is_on_the_page(self, openapi_doc: ModuleType) -> None:
        schema = openapi_doc.api_schema()
        page = openapi_doc.api_markdown(schema)
        for path, methods in schema["paths"].items():
            for method in methods:
                assert f"### `{method.upper()} {path}`" in page
        for name in schema["components"]["schemas"]:
            assert f"\n### {name}\n" in page

    def test_main_writes_the_file_and_refuses_bad_arguments(self, openapi_doc: ModuleType, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "api.md"
        assert openapi_doc.main([str(out)]) == 0
        assert out.read_text(encoding="utf-8") == openapi_doc.api_markdown()
        assert openapi_doc.main(["a.md", "b.md"]) == 2
        assert "usage" in capsys.readouterr().err
        assert not list(tmp_path.glob(".epg-tmp-*"))

    def test_type_names(self, openapi_doc: ModuleType) -> None:
        type_name = openapi_doc.type_name
        assert type_name({"$ref": "#/components/schemas/Hit"}) == "[Hit](#hit)"
        assert type_name({"anyOf": [{"type": "integer"}, {"type": "null"}]}) == "integer | null"
        assert type_name({"type": "array", "items": {"type": "array", "items": {"type": "number"}}}) \
            == "list[list[number]]"
        assert type_name({"type": "string", "format": "binary"}) == "file"
        assert type_name({"enum": ["simple", "icp"]}) == '`"simple"` | `"icp"`'
        assert type_name({"type": "object", "additionalProperties": {"type": "integer"}}) \
            == "dict[string, integer]"


def documented_name(name: str) -> str:
    """A tensor name as format.md writes it, with `<modality>` and `<name>` placeholders."""
    parts = name.split("/")
    if parts[0] in ("embedding", "code", "codec", "state"):
        parts[1] = "<modality>"
    if parts[0] == "state":
        parts[2:] = ["<name>"]
    if parts[:2] == ["extra", "index"]:
        parts[2:] = ["<modality>"]
    if parts[:2] == ["extra", "route"]:
        parts[2:] = ["<name>"]
    return "/".join(parts)


@pytest.fixture(scope="module")
def full_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A map with every kind of tensor: nodes, edges, fp16 and coded embeddings, encoder state,
    scene cloud, held-out frames and a stored index."""
    from test_storage import make_graph

    graph = make_graph(n=40)
    held = np.random.default_rng(0).normal(size=(10, 512)).astype(np.float16)
    graph.extras.update({SCENE_VOXEL_KEY: np.array([0.05], np.float32), HELD_OUT_EMBEDDING: held,
                         HELD_OUT_POSE: np.tile(np.eye(4), (10, 1, 1)),
                         HELD_OUT_BUNDLE: np.repeat(np.arange(2, dtype=np.int32), 5)})
    store_indexes(graph, "exact")
    graph = compress_graph(graph, CodecSpec(m=16), keep_fp16=True, modalities=["localization"],
                           force=True)
    return storage.save_map(graph, tmp_path_factory.mktemp("format") / "full.epg")


class TestFormatPage:
    def test_every_tensor_is_documented(self, full_map: Path) -> None:
        header, _, _ = storage.read_header(full_map)
        documented = set(re.findall(r"^\| `([^`]+)` \|", (DOCS / "format.md").read_text(), re.MULTILINE))
        names = {documented_name(n) for n in header}
        assert {"code/<modality>", "codec/<modality>/rotation", "extra/index/<modality>"} <= names
        assert not names - documented, f"add to docs/format.md: {sorted(names - documented)}"

    def test_every_header_field_is_documented(self, full_map: Path) -> None:
        _, meta, _ = storage.read_header(full_map)
        text = (DOCS / "format.md").read_text()
        missing = [k for k in meta if f"| `{k}` |" not in text]
        missing += [k for record in meta["codecs"].values() for k in record if f"`{k}`" not in text]
        assert not missing, f"add to docs/format.md: {missing}"

    def test_every_readable_version_has_its_section(self) -> None:
        text = (DOCS / "format.md").read_text()
        missing = [v for v in storage.READABLE_VERSIONS
                   if not re.search(rf"^### Format {v}\b", text, re.MULTILINE)]
        assert not missing, f"describe format versions {missing} in docs/format.md"
        assert f"writes **format {storage.FORMAT_VERSION}**" in text
