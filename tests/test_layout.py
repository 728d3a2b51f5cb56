"""The package's layout holds: no import circles, no module far over 600 lines, and a
lazy ``import capper_tune`` (issue 11). Read from the source with ``ast``, not imported."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import capper_tune

PKG = Path(capper_tune.__file__).resolve().parent
#: "no module much over 600 lines": the bound a split is due at
MAX_LINES = 650


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        name = "capper_tune." + ".".join(p.relative_to(PKG).with_suffix("").parts)
        out[name.removesuffix(".__init__")] = p
    return out


def _imports(path: Path, mods: dict[str, Path]) -> set[str]:
    """The package's modules that ``path`` imports anywhere (top level, functions and
    TYPE_CHECKING blocks alike: a circle through a lazy import is still a circle)."""
    deps = set()
    for n in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("capper_tune"):
            deps.add(n.module)
            deps.update(f"{n.module}.{a.name}" for a in n.names if f"{n.module}.{a.name}" in mods)
        elif isinstance(n, ast.Import):
            deps.update(a.name for a in n.names if a.name.startswith("capper_tune"))
    return {d for d in deps if d in mods}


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
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circles() -> None:
    mods = _modules()
    # a package's __init__ re-exports its modules lazily; importing a submodule imports
    # its package first, which is not an edge of the data flow
    graph = {m: {d for d in _imports(p, mods) if not m.startswith(d + ".")} for m, p in mods.items()}
    assert len(graph) > 40  # the walk saw the subpackages
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_circle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_far_over_600_lines() -> None:
    sizes = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in _modules().items()}
    assert {m: n for m, n in sizes.items() if n > MAX_LINES} == {}


def test_stages_are_subpackages() -> None:
    for stage in ("io", "twin", "identify", "sweep"):
        assert (PKG / stage / "__init__.py").is_file(), stage
    assert not any((PKG / f"{old}.py").exists() for old in ("lab", "sweep", "diagnose", "align", "synthetic", "fit"))


def test_import_is_lazy_and_the_api_resolves() -> None:
    code = ("import sys, capper_tune as ct; heavy = [m for m in ('numpy', 'optuna', 'matplotlib', 'capper_tune._core') "
            "if m in sys.modules]; print(heavy); "
            "assert all(callable(getattr(ct, n)) for n in ('load_lab', 'config_for_test', 'simulate', 'simulate_batch', "
            "'design_speed_pi', 'load_config'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
