"""A small mutation tester for the Python statistics (mutmut's operators, in one process).

    PYTHONPATH=python python scripts/mutate_py.py capper_tune.identify.metrics tests/test_metrics.py [...]
        [--module capper_tune.sweep.stats --module capper_tune.sweep.report] [--out FILE.json]

For each mutable point of the modules' source (arithmetic and comparison operators, boolean
operators, unary minus and ``not``, number and boolean constants, ``min``/``max`` and
``np.minimum``/``np.maximum`` swaps), one mutant is made: the mutated module source is
compiled and the code objects and defaults of its functions are swapped into the loaded
functions (``__code__``, ``__defaults__``, so names the tests imported see the mutant too), changed module-level
constants are set; then the tests run in-process (``pytest -x``). A mutant is killed when
a test fails or errors (or it times out), and survives when they all pass. Docstrings,
annotations, ``__all__`` and error messages (strings) are not mutated.

mutmut 3.10 was tried first (``[tool.mutmut]`` in a scratch copy's pyproject, the package and
the tests in ``also_copy``): it generates the mutants but then stops with "could not find any
test case for any mutant", because it names the mutated module after its path
(``python.capper_tune...``; it strips only a ``src/`` prefix), so the trampolines never match
the ``capper_tune`` the tests import. This layout (``python/`` as the source root, for
maturin) would need moving the package.
"""

from __future__ import annotations

import argparse
import ast
import copy
import functools
import importlib
import inspect
import json
import signal
import sys
import time
import types
from pathlib import Path

import pytest

BINOPS = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.Pow: ast.Mult, ast.FloorDiv: ast.Div,
          ast.Mod: ast.Mult}
CMPOPS = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq, ast.NotEq: ast.Eq,
          ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}
NAME_SWAPS = {"max": "min", "min": "max", "maximum": "minimum", "minimum": "maximum", "any": "all", "all": "any"}


def _skip_nodes(tree: ast.AST) -> set[int]:
    """ids of nodes never mutated: docstrings, annotations, __all__, strings in raises."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
            skip.update(id(n) for n in ast.walk(body[0]))
        if isinstance(node, ast.AnnAssign):
            skip.update(id(n) for n in ast.walk(node.annotation))
        if isinstance(node, ast.arg) and node.annotation is not None:
            skip.update(id(n) for n in ast.walk(node.annotation))
        if isinstance(node, ast.FunctionDef) and node.returns is not None:
            skip.update(id(n) for n in ast.walk(node.returns))
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            skip.update(id(n) for n in ast.walk(node))
        if isinstance(node, ast.Raise | ast.Import | ast.ImportFrom):
            skip.update(id(n) for n in ast.walk(node))
    return skip


def mutation_points(tree: ast.AST) -> list[tuple[int, str, str]]:
    """(index of the node in ast.walk order, kind, description) of every mutation."""
    skip = _skip_nodes(tree)
    out = []
    for i, node in enumerate(ast.walk(tree)):
        if id(node) in skip:
            continue
        ln = getattr(node, "lineno", 0)
        if isinstance(node, ast.BinOp) and type(node.op) in BINOPS:
            out.append((i, "binop", f"L{ln}: {type(node.op).__name__} -> {BINOPS[type(node.op)].__name__}"))
        elif isinstance(node, ast.AugAssign) and type(node.op) in BINOPS:
            out.append((i, "binop", f"L{ln}: {type(node.op).__name__}= -> {BINOPS[type(node.op)].__name__}="))
        elif isinstance(node, ast.Compare):
            for k, op in enumerate(node.ops):
                if type(op) in CMPOPS:
                    out.append((i, f"cmp{k}", f"L{ln}: {type(op).__name__} -> {CMPOPS[type(op)].__name__}"))
        elif isinstance(node, ast.BoolOp):
            out.append((i, "boolop", f"L{ln}: {type(node.op).__name__} -> {'Or' if isinstance(node.op, ast.And) else 'And'}"))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.Not | ast.Invert):
            out.append((i, "unary", f"L{ln}: drop {type(node.op).__name__}"))
        elif isinstance(node, ast.Constant) and type(node.value) in (int, float) and not isinstance(node.value, bool):
            out.append((i, "num", f"L{ln}: {node.value!r} -> {_num(node.value)!r}"))
        elif isinstance(node, ast.Constant) and isinstance(node.value, bool):
            out.append((i, "bool", f"L{ln}: {node.value} -> {not node.value}"))
        elif isinstance(node, ast.Name) and node.id in NAME_SWAPS and isinstance(node.ctx, ast.Load):
            out.append((i, "name", f"L{ln}: {node.id} -> {NAME_SWAPS[node.id]}"))
        elif isinstance(node, ast.Attribute) and node.attr in NAME_SWAPS:
            out.append((i, "attr", f"L{ln}: .{node.attr} -> .{NAME_SWAPS[node.attr]}"))
    return out


def _num(v: int | float) -> int | float:
    return v + 1 if v == 0 or isinstance(v, int) else v * 1.5 if abs(v) < 1e300 else 0.0


def mutate(tree: ast.AST, index: int, kind: str) -> ast.AST:
    t = copy.deepcopy(tree)
    node = list(ast.walk(t))[index]
    if kind == "binop":
        node.op = BINOPS[type(node.op)]()
    elif kind.startswith("cmp"):
        k = int(kind[3:])
        node.ops[k] = CMPOPS[type(node.ops[k])]()
    elif kind == "boolop":
        node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
    elif kind == "unary":
        parent = next(p for p in ast.walk(t) for f, v in ast.iter_fields(p)
                      if v is node or (isinstance(v, list) and any(x is node for x in v)))
        for f, v in ast.iter_fields(parent):
            if v is node:
                setattr(parent, f, node.operand)
            elif isinstance(v, list):
                for j, x in enumerate(v):
                    if x is node:
                        v[j] = node.operand
    elif kind == "num":
        node.value = _num(node.value)
    elif kind == "bool":
        node.value = not node.value
    elif kind == "name":
        node.id = NAME_SWAPS[node.id]
    elif kind == "attr":
        node.attr = NAME_SWAPS[node.attr]
    return ast.fix_missing_locations(t)


def _functions(ns: dict, modname: str) -> dict[str, types.FunctionType]:
    """Qualified name -> function of the module's own functions, methods and properties."""
    out: dict[str, types.FunctionType] = {}
    for k, v in ns.items():
        if isinstance(v, types.FunctionType) and v.__module__ == modname:
            out[k] = v
        elif inspect.isclass(v) and v.__module__ == modname:
            for a, m in vars(v).items():
                f = m.fget if isinstance(m, property) else m
                if isinstance(f, types.FunctionType):
                    out[f"{k}.{a}"] = f
    return out


class _Timeout(Exception):
    pass


def _alarm(*_: object) -> None:
    raise _Timeout


def run(modules: list[str], tests: list[str], timeout: int) -> dict:
    mods = {m: importlib.import_module(m) for m in modules}
    base_args = ["-q", "-x", "-p", "no:cacheprovider", "--no-header", "-o", "addopts=", "-W", "ignore", *tests]
    t0 = time.perf_counter()
    assert pytest.main(base_args) == 0, "the tests fail without mutants"
    t_clean = time.perf_counter() - t0
    results = []
    signal.signal(signal.SIGALRM, _alarm)
    for modname, mod in mods.items():
        src = Path(mod.__file__).read_text()
        tree = ast.parse(src)
        orig_funcs = _functions(vars(mod), modname)
        orig_code = {k: (f.__code__, f.__defaults__, f.__kwdefaults__) for k, f in orig_funcs.items()}
        orig_vals = {k: v for k, v in vars(mod).items() if not k.startswith("__")}
        for index, kind, desc in mutation_points(tree):
            mt = mutate(tree, index, kind)
            ns: dict = {"__name__": modname, "__file__": mod.__file__}
            try:
                exec(compile(mt, mod.__file__, "exec"), ns)  # noqa: S102
            except Exception as e:  # a mutant that cannot even be defined is killed
                results.append({"module": modname, "mutant": desc, "status": "killed", "by": f"definition: {type(e).__name__}"})
                continue
            new_funcs = _functions(ns, modname)
            changed = []
            for k, f in orig_funcs.items():
                nf = new_funcs.get(k)
                # code objects compare by value (bytecode, constants, names, nested code)
                if nf is not None and (nf.__code__ != f.__code__ or repr(nf.__defaults__) != repr(f.__defaults__)
                                       or repr(nf.__kwdefaults__) != repr(f.__kwdefaults__)):
                    if nf.__code__.co_freevars == f.__code__.co_freevars:
                        f.__code__, f.__defaults__, f.__kwdefaults__ = nf.__code__, nf.__defaults__, nf.__kwdefaults__
                        changed.append(k)
            consts = []
            for k, v in ns.items():
                if k in orig_vals and not callable(v) and not isinstance(v, types.ModuleType) and not k.startswith("__"):
                    try:
                        same = bool(v == orig_vals[k]) if not isinstance(v, dict) else v == orig_vals[k]
                    except Exception:
                        same = True
                    if not same:
                        setattr(mod, k, v)
                        consts.append(k)
            if not changed and not consts:
                results.append({"module": modname, "mutant": desc, "status": "no-op"})
                continue
            status, by = "survived", ""
            signal.alarm(timeout)
            try:
                rc = pytest.main(base_args)
                if rc != 0:
                    status, by = "killed", f"pytest exit {rc}"
            except _Timeout:
                status, by = "killed", "timeout"
            finally:
                signal.alarm(0)
                for k in changed:
                    fn = orig_funcs[k]
                    fn.__code__, fn.__defaults__, fn.__kwdefaults__ = orig_code[k]
                for k in consts:
                    setattr(mod, k, orig_vals[k])
            results.append({"module": modname, "mutant": desc, "status": status, "by": by, "in": changed + consts})
            print(f"[{len(results)}] {modname} {desc}: {status}", file=sys.stderr, flush=True)
    scored = [r for r in results if r["status"] != "no-op"]
    killed = sum(r["status"] == "killed" for r in scored)
    return {"modules": modules, "tests": tests, "clean_run_s": t_clean, "total_s": time.perf_counter() - t0,
            "mutants": len(scored), "killed": killed, "score": killed / max(len(scored), 1), "results": results}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--module", action="append", required=True)
    ap.add_argument("tests", nargs="+")
    ap.add_argument("--timeout", type=int, default=300)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    import capper_tune as ct

    ct.load_lab = functools.lru_cache(maxsize=None)(ct.load_lab)  # the tests' lab, parsed once
    rep = run(a.module, a.tests, a.timeout)
    text = json.dumps(rep, indent=1)
    if a.out:
        Path(a.out).write_text(text)
    print(f"{rep['killed']}/{rep['mutants']} killed ({rep['score']:.1%}) in {rep['total_s']:.0f} s")
    for r in rep["results"]:
        if r["status"] == "survived":
            print(f"  survived: {r['module']} {r['mutant']}")


if __name__ == "__main__":
    main()
