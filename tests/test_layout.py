"""The package layout (docs/architecture.md): no import cycles, small modules, stages free of I/O, thin faces.

The import graph is read from the source (every ``import`` and ``from ... import`` of a ``replay`` module, at any
depth in a module, including lazy imports in functions), so a cycle that only shows at run time in some path is
found too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "replay"
STAGES = ("frenet", "calibration", "reliability", "align", "scenarios", "metrics")
IO_LIBRARIES = ("mcap", "mcap_ros2", "rerun", "click")
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    mods = {}
    for f in ROOT.rglob("*.py"):
        if "__pycache__" in f.parts:
            continue
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = f
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> tuple[set[str], set[str]]:
    """The replay modules ``name`` imports, and the top-level names of everything it imports."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    deps: set[str] = set()
    tops: set[str] = set()

    def resolve(mod: str) -> str | None:
        while mod and mod not in mods:
            mod = mod.rpartition(".")[0]
        return mod or None

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                tops.add(a.name.split(".")[0])
                if a.name.startswith("replay"):
                    deps.add(resolve(a.name))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name if is_pkg else name.rpartition(".")[0]
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            tops.add(mod.split(".")[0])
            if not mod.startswith("replay"):
                continue
            for a in node.names:
                full = f"{mod}.{a.name}"
                if full in mods:
                    deps.add(full)
                    # a package is imported before its submodule; an ancestor of the importer is already running
                    if not (name == mod or name.startswith(mod + ".")):
                        deps.add(resolve(mod))
                else:
                    deps.add(resolve(mod))
    deps.discard(None)
    deps.discard(name)
    return deps, tops


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


@pytest.fixture(scope="module")
def layout() -> tuple[dict[str, Path], dict[str, set[str]], dict[str, set[str]]]:
    mods = _modules()
    graph, tops = {}, {}
    for name, path in mods.items():
        graph[name], tops[name] = _imports(name, path, mods)
    return mods, graph, tops


def test_cycle_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles(layout) -> None:
    _, graph, _ = layout
    assert len(graph) > 50
    assert _cycles(graph) == []


def test_no_module_over_600_lines(layout) -> None:
    mods, _, _ = layout
    long = {name: n for name, path in mods.items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_stage_packages_import_no_io_library(layout) -> None:
    mods, _, tops = layout
    stage_mods = [m for m in mods if m.split(".")[1:2] and m.split(".")[1] in STAGES]
    assert len(stage_mods) > 15
    bad = {m: sorted(tops[m] & set(IO_LIBRARIES)) for m in stage_mods if tops[m] & set(IO_LIBRARIES)}
    assert bad == {}
    # nor anything of io/, export/ or the CLI
    bad = {m: sorted(d for d in layout[1][m] if d.split(".")[1:2] and d.split(".")[1] in ("io", "export", "cli"))
           for m in stage_mods}
    assert {m: d for m, d in bad.items() if d} == {}


def test_package_faces_define_nothing(layout) -> None:
    """A package's ``__init__.py`` is a docstring, imports and ``__all__``: nothing defined there."""
    mods, _, _ = layout
    offenders = {}
    for name, path in mods.items():
        if path.name != "__init__.py" or name == "replay":
            continue
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):  # docstring
                continue
            if isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["__all__"]:
                continue
            if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
                continue
            offenders.setdefault(name, []).append(type(node).__name__ + f"@{node.lineno}")
    assert offenders == {}


def test_the_main_job_starts_without_the_evaluation_or_scipy() -> None:
    """The CLI and the main job's module import neither the evaluation nor scipy (0.3 s and more): they load when
    the calibration runs, after the streaming pass. The discriminator's package itself imports without scipy."""
    import subprocess
    import sys

    code = ("import sys, replay.cli, replay.pipeline.main_job, replay.reliability; "
            "print(sorted({m.split('.')[0] for m in sys.modules if m.startswith('scipy')} "
            "| {m for m in sys.modules if m == 'replay.pipeline.evaluate'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "[]"
    from replay.reliability.logistic import expit  # and the function is scipy's, once called

    assert expit(0.0) == 0.5 and expit(-800.0) == 0.0
