"""The README runs as written: every ```bash and ```python block, in order, in one folder.

On 7-Scenes RedKitchen when $EPG_DATA has it (the README's own dataset), otherwise on a small
generated world (the `small_world` fixture) with the README's dataset paths replaced by the
world's; EPG_README_WORLD=1 picks the world even when RedKitchen is there (faster). A block
opts out with a marker comment on the line before its fence, giving a reason:

    <!-- readme-test: skip (needs a Ray cluster) -->

Blocks in other languages (json, csv, text...) are documentation and are not run. The Python
snippet must write the same map, byte for byte, as the first block's `epg build`.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import REPO_ROOT, data_root
from hardening import assert_same_bytes

import epg

README = REPO_ROOT / "README.md"
RUN_LANGUAGES = ("bash", "python")
MARKER = re.compile(r"<!--\s*readme-test:\s*(?P<kind>[\w-]+)\s*(?:\((?P<reason>[^)]*)\))?\s*-->")
FENCE = re.compile(r"^```(?P<lang>[\w+-]*)\s*$")
README_DATASET = "../shared/data/7scenes-redkitchen"
SAME_MAPS = ("rk.epg", "rk-py.epg")
"""The Python snippet's map and the command's: byte-identical."""
BLOCK_TIMEOUT_S = 1800
BASH_PRELUDE = 'set -euo pipefail\nepg() { "$EPG_PYTHON" -m epg.cli.main "$@"; }\n'


@dataclass(frozen=True)
class Block:
    language: str
    text: str
    line: int
    """1-based line of the opening fence."""
    skip: str | None = None
    """Why the block is not run (its marker's reason), or None."""

    @property
    def id(self) -> str:
        return f"line{self.line}-{self.language}"


def readme_blocks(text: str) -> list[Block]:
    """Fenced code blocks with their language and the `readme-test` marker before them."""
    blocks: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        start, language = i, match.group("lang")
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), None)
        if end is None:
            raise ValueError(f"README.md line {start + 1}: code block is not closed")
        previous = next((lines[j] for j in range(start - 1, -1, -1) if lines[j].strip()), "")
        marker = MARKER.search(previous)
        skip = None
        if marker:
            if marker.group("kind") != "skip" or not (marker.group("reason") or "").strip():
                raise ValueError(f"README.md line {start}: expected '<!-- readme-test: skip "
                                 f"(reason) -->', got {marker.group(0)!r}")
            skip = marker.group("reason").strip()
        blocks.append(Block(language, "\n".join(lines[start + 1:end]) + "\n", start + 1, skip))
        i = end + 1
    return blocks


def substitutions(world: Path | None) -> dict[str, str]:
    """README text -> what runs here: the shared data folder, or the generated world."""
    if world is None:
        return {"../shared/data/": f"{data_root()}/"}
    walk = str(world / "walk1")
    return {"--protocol 7scenes-redkitchen": f"--protocol world --root {world}",
            README_DATASET + "/frame-000000.color.jpg": f"{walk}/images/000000.jpg",
            README_DATASET + "/frame-000001.color.jpg": f"{walk}/images/000001.jpg",
            README_DATASET: walk,
            "the kitchen cabinet": "the cat"}  # a goal the generated world holds (navigate exits 3 otherwise)


def substitute(text: str, table: dict[str, str]) -> str:
    for old in sorted(table, key=len, reverse=True):
        text = text.replace(old, table[old])
    return text


BLOCKS = readme_blocks(README.read_text(encoding="utf-8"))
RUN = [b for b in BLOCKS if b.language in RUN_LANGUAGES and b.skip is None]


@dataclass
class Outcome:
    returncode: int
    output: str
    seconds: float


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
               ) -> dict[str, Outcome]:
    """Run every README block in order in one temporary folder; outcomes by block id."""
    on_redkitchen = (data_root() / "7scenes-redkitchen").is_dir() and not os.environ.get("EPG_README_WORLD")
    world = None if on_redkitchen else request.getfixturevalue("small_world")
    table = substitutions(world)
    cwd = tmp_path_factory.mktemp("readme")
    src = str(Path(epg.__file__).resolve().parents[1])
    env = os.environ | {"EPG_PYTHON": sys.executable, "EPG_DATA": str(data_root()),
                        "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]),
                        "PYTHONUNBUFFERED": "1"}
    outcomes: dict[str, Outcome] = {}
    for block in RUN:
        code = substitute(block.text, table)
        if world is not None and "../shared/data" in code:
            outcomes[block.id] = Outcome(-1, "the block names a shared dataset that has no "
                                         "stand-in in the generated world (see substitutions)", 0.0)
            continue
        command = (["bash", "-c", BASH_PRELUDE + code] if block.language == "bash"
                   else [sys.executable, "-c", code])
        start = time.perf_counter()
        try:
            done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True,
                                  stdin=subprocess.DEVNULL, timeout=BLOCK_TIMEOUT_S)
            outcome = Outcome(done.returncode, done.stdout + done.stderr, time.perf_counter() - start)
        except subprocess.TimeoutExpired as exc:
            outcome = Outcome(-9, f"timed out after {exc.timeout} s", time.perf_counter() - start)
        outcomes[block.id] = outcome
    outcomes["_cwd"] = Outcome(0, str(cwd), 0.0)
    return outcomes


class TestBlocks:
    def test_markers_parse_and_skips_give_reasons(self) -> None:
        blocks = readme_blocks("<!-- readme-test: skip (needs a Ray cluster) -->\n```bash\nray up\n```\n"
                               "text\n```bash\necho hi\n```\n```json\n{}\n```\n")
        assert [(b.language, b.skip) for b in blocks] == [("bash", "needs a Ray cluster"),
                                                         ("bash", None), ("json", None)]
        with pytest.raises(ValueError, match="expected"):
            readme_blocks("<!-- readme-test: skip -->\n```bash\nx\n```\n")
        with pytest.raises(ValueError, match="not closed"):
            readme_blocks("```bash\nx\n")

    def test_the_readme_has_runnable_blocks(self) -> None:
        assert len(RUN) >= 5 and any(b.language == "python" for b in RUN)
        text = "".join(b.text for b in RUN)
        for name in ("frame.png", "q.jpg", "q.png"):
            assert name not in text

    def test_world_substitutions_cover_the_readme(self, tmp_path: Path) -> None:
        table = substitutions(tmp_path)
        for block in RUN:
            assert "../shared/data" not in substitute(block.text, table), block.id


@pytest.mark.slow
@pytest.mark.parametrize("block", RUN, ids=[b.id for b in RUN])
def test_block_runs(block: Block, readme_run: dict[str, Outcome]) -> None:
    outcome = readme_run[block.id]
    assert outcome.returncode == 0, f"README.md line {block.line}:\n{block.text}\n{outcome.output[-3000:]}"


@pytest.mark.slow
def test_python_snippet_builds_the_same_map_as_the_command(readme_run: dict[str, Outcome]) -> None:
    cwd = Path(readme_run["_cwd"].output)
    first, second = (cwd / name for name in SAME_MAPS)
    assert first.is_file() and second.is_file()
    assert_same_bytes(first, second)


@pytest.mark.slow
def test_ask_says_the_backpack_is_not_there(readme_run: dict[str, Outcome]) -> None:
    ask = next(b for b in RUN if "red backpack" in b.text)
    assert "I did not find a red backpack in this map" in readme_run[ask.id].output
