"""The package's layers point down only: readers -> grid/builder -> graph -> tasks -> eval -> cli.

Every `import epg.X` / `from epg.X import` in a module (function-local imports included) is
checked against the layer order below. A module may import its own subpackage and anything in
a lower layer; nothing outside `epg.cli` imports `epg.cli`.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "epg"

LAYERS: list[set[str]] = [
    {"__init__", "errors"},
    {"io", "presets"},
    {"geometry"},
    {"data"},
    {"encoders"},
    {"graph"},
    {"mapping"},
    {"world"},
    {"tasks"},
    {"viz"},
    {"eval"},
    {"demo"},
    {"serve"},
    {"cli"},
    {"__main__"},
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}


def _unit(parts: tuple[str, ...]) -> str:
    """The layer unit of a module path inside epg: its subpackage, or the top-level module."""
    return parts[0].removesuffix(".py")


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] if node.module != "epg" else [f"epg.{a.name}" for a in node.names]
            found += [(node.lineno, n) for n in names]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
    return [(line, name.split(".")[1]) for line, name in sorted(found)
            if name.startswith("epg.") and len(name.split(".")) > 1]


def _modules() -> list[Path]:
    return sorted(SRC.rglob("*.py"))


class TestLayers:
    def test_every_unit_has_a_layer(self) -> None:
        units = {_unit(p.relative_to(SRC).parts) for p in _modules()}
        assert units <= set(RANK), f"add these to LAYERS: {sorted(units - set(RANK))}"

    @pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(SRC)))
    def test_imports_point_down(self, path: Path) -> None:
        own = _unit(path.relative_to(SRC).parts)
        bad = []
        for line, target in _imports(path):
            if target == own or target not in RANK:
                continue
            if RANK[target] >= RANK[own]:
                bad.append(f"line {line}: epg.{own} imports epg.{target} "
                           f"(layer {RANK[target]} >= {RANK[own]})")
        assert not bad, "\n".join(bad)

    def test_no_two_units_import_each_other(self) -> None:
        edges = set()
        for path in _modules():
            own = _unit(path.relative_to(SRC).parts)
            edges |= {(own, t) for _, t in _imports(path) if t != own}
        cycles = sorted({tuple(sorted(e)) for e in edges if (e[1], e[0]) in edges})
        assert not cycles, f"mutual imports: {cycles}"

    def test_argparse_lives_in_cli(self) -> None:
        users = [str(p.relative_to(SRC)) for p in _modules()
                 if _unit(p.relative_to(SRC).parts) != "cli" and any(
                     isinstance(n, (ast.Import, ast.ImportFrom)) and "argparse" in
                     ([a.name for a in n.names] if isinstance(n, ast.Import) else [n.module or ""])
                     for n in ast.walk(ast.parse(p.read_text())))]
        assert not users, f"argparse outside epg.cli: {users}"

    def test_checker_sees_violations(self, tmp_path: Path) -> None:
        module = tmp_path / "m.py"
        module.write_text("def f():\n    from epg.cli.args import print_json\n\nimport epg.tasks.query\n")
        assert _imports(module) == [(2, "cli"), (4, "tasks")]
