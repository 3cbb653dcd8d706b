"""The package's layers point down only: readers -> grid/builder -> graph -> tasks -> eval -> cli.

Every `import epg.X` / `from epg.X import` in a module (function-local imports included) is
checked against the layer order below. A module may import its own subpackage and anything in
a lower layer; nothing outside `epg.cli` imports `epg.cli`. Inside one subpackage the modules
import each other without a circle (function-local and `TYPE_CHECKING` imports count: a circle
hidden in a function is still two modules that cannot be understood one without the other).

No function in `src/` is longer than `MAX_FUNCTION_LINES` unless its docstring has a line
starting with `LONG_MARKER` that says why (docs/design.md section 3).
"""

from __future__ import annotations

import ast
import functools
import graphlib
import textwrap
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "epg"

LAYERS: list[set[str]] = [
    {"__init__", "errors"},
    {"checks"},
    {"io", "presets"},
    {"flags"},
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
    {"ros2"},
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


def _module_imports(path: Path, src: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every epg module `path` imports; `from epg.a import b` names
    the module `epg.a.b` when b is one under `src`, else `epg.a`."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                child = f"{node.module}.{alias.name}"
                found.append((node.lineno, child if _module_path(child, src) else node.module))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
    return sorted((line, name) for line, name in found if name.startswith("epg."))


def _module_path(dotted: str, src: Path) -> Path | None:
    """The source file of the epg module `dotted` under `src`, or None when there is none."""
    base = src.joinpath(*dotted.split(".")[1:])
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _dotted(path: Path, src: Path) -> str:
    parts = path.relative_to(src).with_suffix("").parts
    return ".".join(("epg", *(parts[:-1] if parts[-1] == "__init__" else parts)))


def package_circles(modules: list[Path], src: Path = SRC) -> list[list[str]]:
    """One import circle per subpackage that has any, among `modules` of the package at `src`,
    as `module:line` steps where each module imports the next (`a:3 -> b:9 -> a`), starting at
    the alphabetically first module."""
    packages: dict[str, dict[str, dict[str, int]]] = {}
    for path in modules:
        own = _dotted(path, src)
        package = own.rsplit(".", 1)[0]
        packages.setdefault(package, {})[own] = {
            target: line for line, target in reversed(_module_imports(path, src))
            if target != own and target.rsplit(".", 1)[0] == package}
    circles = []
    for graph in packages.values():
        try:
            graphlib.TopologicalSorter(graph).prepare()
        except graphlib.CycleError as error:
            loop = list(reversed(error.args[1]))[:-1]
            first = loop.index(min(loop))
            loop = loop[first:] + loop[:first]
            circles.append([f"{m}:{graph[m][n]}" for m, n in zip(loop, loop[1:] + loop[:1])]
                           + [loop[0]])
    return sorted(circles)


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

    def test_no_import_circle_inside_a_package(self) -> None:
        circles = package_circles(_modules())
        assert not circles, "import circles: " + "; ".join(" -> ".join(c) for c in circles)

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

    def test_circle_checker_sees_hidden_circles(self, tmp_path: Path) -> None:
        root = tmp_path / "epg"
        package = root / "pkg"
        package.mkdir(parents=True)
        (root / "__init__.py").write_text("")
        (package / "__init__.py").write_text("")
        (package / "a.py").write_text("from epg.pkg.b import thing\n")
        (package / "b.py").write_text("from typing import TYPE_CHECKING\n"
                                      "if TYPE_CHECKING:\n    from epg.pkg import c\n")
        (package / "c.py").write_text("def f():\n    import epg.pkg.a\n")
        (package / "d.py").write_text("from epg.pkg.a import thing\n")
        circles = package_circles(sorted(root.rglob("*.py")), root)
        assert circles == [["epg.pkg.a:1", "epg.pkg.b:3", "epg.pkg.c:2", "epg.pkg.a"]]



MAX_FUNCTION_LINES = 60
"""From the `def` line to the function's last line (decorators not counted; a nested function
counts in the one that holds it and on its own)."""
LONG_MARKER = "Long because"
"""A docstring line starting with this says why its function may be longer."""
LONG_ALLOWED: dict[str, str] = {}
"""Functions over the limit without a `LONG_MARKER` line, each with its reason; remove an entry
when its function is split (the test fails on an entry that is no longer long)."""


def long_functions(path: Path, limit: int = MAX_FUNCTION_LINES) -> list[tuple[str, int, bool]]:
    """(qualified name, lines, whether its docstring says why) of every function in `path`
    longer than `limit` lines, methods and nested functions included."""
    found = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = f"{prefix}{child.name}" if isinstance(
                child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) else None
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) and name:
                lines = (child.end_lineno or child.lineno) - child.lineno + 1
                if lines > limit:
                    doc = ast.get_docstring(child) or ""
                    said = any(line.strip().startswith(LONG_MARKER) for line in doc.splitlines())
                    found.append((name, lines, said))
            visit(child, f"{name}." if name else prefix)

    visit(ast.parse(path.read_text(), filename=str(path)), "")
    return found


@functools.cache
def _long_in_src() -> dict[str, tuple[int, bool]]:
    """`path::qualified name` -> (lines, whether its docstring says why) of every long function
    in src."""
    return {f"{p.relative_to(SRC).as_posix()}::{name}": (lines, said)
            for p in _modules() for name, lines, said in long_functions(p)}


class TestFunctionLength:
    def test_long_functions_say_why(self) -> None:
        bad = [f"{key} is {lines} lines (limit {MAX_FUNCTION_LINES}): cut it along its steps "
               f"or start a docstring line with '{LONG_MARKER}'"
               for key, (lines, said) in _long_in_src().items() if not said and key not in LONG_ALLOWED]
        assert not bad, "\n".join(bad)

    def test_allowed_functions_are_still_long(self) -> None:
        stale = sorted(key for key in LONG_ALLOWED if _long_in_src().get(key, (0, True))[1])
        assert not stale, f"no longer over {MAX_FUNCTION_LINES} lines without a reason (or gone): " \
                          f"remove {stale} from LONG_ALLOWED"

    def test_a_reason_is_given_only_where_a_function_is_long(self) -> None:
        """The exceptions are exactly the functions over the limit: a `Long because` line left on
        a function that was cut (or never was long) fails, so the list docs/design.md gives of
        them (section 34) is complete when this passes."""
        stale = [f"{p.relative_to(SRC).as_posix()}::{name} is {lines} lines: remove its '{LONG_MARKER}' line"
                 for p in _modules() for name, lines, said in long_functions(p, 0)
                 if said and lines <= MAX_FUNCTION_LINES]
        assert not stale, "\n".join(stale)

    def test_checker_counts_nested_and_reads_the_marker(self, tmp_path: Path) -> None:
        module = tmp_path / "m.py"
        module.write_text(textwrap.dedent('''\
            @decorator
            def decorated():
                x = 1
                return x


            class C:
                def method(self):
                    def inner():
                        x = 1
                        y = 2
                        return x + y
                    return inner


            def said():
                """What.

                Long because one table.
                """
                return 1
            '''))
        assert long_functions(module, limit=3) == [
            ("C.method", 6, False), ("C.method.inner", 4, False), ("said", 6, True)]
