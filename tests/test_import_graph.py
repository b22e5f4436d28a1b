"""The import graph of tessera's packages (read from the sources, nothing imported).

- no import cycle between modules, counting the imports inside functions too (a cycle hidden in a
  function is still two modules that cannot be understood apart);
- no private name (``_x``) imported from another module;
- no module in ``workers/`` over about 400 lines;
- no module of any floor over about 500 lines, and no function over 80 lines except a numba kernel
  that its module's docstring names (splitting it would cost speed), for every module but the
  known offenders listed in ``SIZE_OFFENDERS``;
- imports at the top of a module: one inside a function says why on its own line (``# lazy: ...``,
  e.g. ``# lazy: matplotlib, loaded when write_histogram_png() runs``: what is loaded, and when),
  and quotes no timing (timings rot; what the command line's start costs is measured by
  ``tests/workers/test_startup.py``);
- the layering of docs/ARCHITECTURE.md: ``pipeline`` < ``storage`` < ``stitching`` < ``workers`` <
  ``api``, each importing only from its own floor and those below (the one stated exception: the
  command line's ``serve`` starts the service); ``pipeline`` imports no dask either.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "storage", "stitching", "workers", "api")
"""The floors, lowest first: a module imports from its own floor and those below."""
#: (module, floor it may import from although it is above it): the command line starting the service
UPWARD_ALLOWED = {("workers.cli.serve", "api")}
#: "about 400": a module of workers/ may run a little over while it reads as one subject
MAX_WORKER_LINES = 430
#: the reason a function-level import gives, on one of its lines
LAZY = re.compile(r"#\s*lazy:\s*\S")
#: a measured time quoted in a lazy import's reason
QUOTED_TIME = re.compile(r"#\s*lazy:.*?(?<![\w.])[+~]?\d+(\.\d+)?\s*(ms|s)\b")
#: "about 500" lines a module, 80 a function (issue 30)
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
#: Modules still over the limits, left for the work on their subjects (issue 30); every other module
#: is held to them. Remove an entry when its module complies (a test says when).
SIZE_OFFENDERS = {
}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


MODULES = _modules()


@functools.cache
def _parse(source: str) -> ast.Module:
    """The syntax tree of ``source``, parsed once for every check that reads it (none changes it)."""
    return ast.parse(source)


def _target(module: str, node: ast.ImportFrom) -> str | None:
    if not node.level:
        return node.module
    base = module.split(".")
    if MODULES[module].name != "__init__.py":
        base = base[:-1]
    base = base[:len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _owner(name: str) -> str | None:
    """The tessera module ``name`` is, or is in (a name imported from a module)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str):
    """(imported module, name imported from it or None, line) for every import of ``module``."""
    tree = _parse(MODULES[module].read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            target = _target(module, node)
            for alias in node.names:
                yield target, alias.name, node.lineno


def _unexplained_lazy_imports(source: str) -> list[int]:
    """Lines of the imports inside functions of ``source`` that give no ``# lazy:`` reason."""
    lines = source.splitlines()
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                if not any(LAZY.search(lines[i - 1]) for i in range(child.lineno, child.end_lineno + 1)):
                    found.append(child.lineno)
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(_parse(source), False)
    return found


def _graph() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for m in MODULES:
        for target, name, _ in _imports(m):
            if target is None or target.split(".")[0] not in PACKAGES:
                continue
            dest = _owner(f"{target}.{name}") if name else _owner(target)
            if dest and dest != m:
                edges[m].add(dest)
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_cycles_are_found():
    """The check itself: a two-module cycle is reported."""
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    assert _cycles(_graph()) == []


def test_no_private_name_imported_from_another_module():
    found = []
    for m in MODULES:
        for target, name, line in _imports(m):
            if target is None or target.split(".")[0] not in PACKAGES or name is None:
                continue
            private = name.startswith("_") and not name.startswith("__")
            if private and _owner(f"{target}.{name}") != m:
                found.append(f"{MODULES[m].relative_to(ROOT)}:{line}: from {target} import {name}")
    assert found == []


def test_lazy_imports_are_found():
    """The check itself: an import in a function (nested too) without its reason is reported."""
    source = ("import os\n"
              "def f():\n"
              "    import json  # lazy: +1 ms, needed by f() only\n"
              "    import csv\n"
              "    def g():\n"
              "        from pathlib import (\n"
              "            Path,\n"
              "        )  # lazy: a reason on the statement's last line counts\n"
              "        from re import compile  # the reason must say lazy:\n")
    assert _unexplained_lazy_imports(source) == [4, 9]


def test_imports_inside_functions_say_why():
    found = []
    for m, path in MODULES.items():
        rel = str(path.relative_to(ROOT))
        found += [f"{rel}:{line}" for line in _unexplained_lazy_imports(path.read_text(encoding="utf-8"))]
    assert found == [], "move these imports to the top, or say why not: `# lazy: MODULE, loaded when f() runs`"


def test_quoted_timings_are_found():
    """The check itself: a reason quoting a time is found, one naming what is loaded is not."""
    assert QUOTED_TIME.search("import x  # lazy: +0.3 s to every command's start")
    assert QUOTED_TIME.search("import x  # lazy: numba's import takes ~0.8 s")
    assert QUOTED_TIME.search("import x  # lazy: 20 ms, and the command line imports it")
    assert not QUOTED_TIME.search("import x  # lazy: scipy.stats, loaded when _lts() runs")
    assert not QUOTED_TIME.search("import x  # lazy: h5py, for the v2 files only")


def test_lazy_reasons_quote_no_timing():
    found = [f"{path.relative_to(ROOT)}:{i}" for path in MODULES.values()
             for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1) if QUOTED_TIME.search(line)]
    assert found == [], "name what is loaded and when, not how long it takes (timings rot)"


@pytest.mark.parametrize("path", sorted(str(p.relative_to(ROOT)) for p in (ROOT / "workers").rglob("*.py")))
def test_workers_modules_are_about_400_lines_at_most(path):
    lines = len((ROOT / path).read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_WORKER_LINES, f"{path}: {lines} lines; split it by subject"


def test_kernels_do_not_import_workers_api_stitching_or_dask():
    found = []
    for m, path in MODULES.items():
        if not m.startswith("pipeline"):
            continue
        for target, _, line in _imports(m):
            top = (target or "").split(".")[0]
            if top in ("workers", "api", "stitching", "dask", "distributed"):
                found.append(f"{path.relative_to(ROOT)}:{line}: imports {target}")
    allowed = [f for f in found if f.startswith("pipeline/blockwise.py")]  # the dask wrappers' own module
    assert sorted(set(found) - set(allowed)) == []


def _upward(edges: dict[str, set[str]]) -> list[str]:
    floor = {p: i for i, p in enumerate(PACKAGES)}
    return sorted(f"{m} -> {d}" for m, ds in edges.items() for d in ds
                  if floor[d.split(".")[0]] > floor[m.split(".")[0]] and (m, d.split(".")[0]) not in UPWARD_ALLOWED)


def test_upward_imports_are_found():
    """The check itself: an import from a higher floor is reported, the stated exception is not."""
    edges = {"storage.store": {"pipeline.errors"}, "workers.fit.run": {"api.jobs", "storage.store"},
             "workers.cli.serve": {"api.main"}, "api.jobs": {"workers.fit.run"}}
    assert _upward(edges) == ["workers.fit.run -> api.jobs"]


def test_no_floor_imports_from_a_floor_above():
    assert _upward(_graph()) == []


def _is_jitted(node: ast.FunctionDef) -> bool:
    """Decorated by numba (``numba.njit``, ``@jit(...)``, a module's own ``_jit`` wrapper...)."""
    return any("jit" in ast.unparse(d).lower() for d in node.decorator_list)


def _oversized(source: str) -> list[str]:
    """What in ``source`` is over the limits: the module's length, and each function over 80 lines
    (nested ones too) but a numba kernel that the module docstring names."""
    tree = _parse(source)
    doc = ast.get_docstring(tree) or ""
    found = []
    lines = len(source.splitlines())
    if lines > MAX_MODULE_LINES:
        found.append(f"{lines} lines")
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            documented_kernel = _is_jitted(node) and re.search(rf"\b{re.escape(node.name)}\b", doc)
            if length > MAX_FUNCTION_LINES and not documented_kernel:
                found.append(f"{node.name}: {length} lines")
    return found


def test_oversized_modules_and_functions_are_found():
    """The check itself: an 81-line function and a long kernel the docstring does not name are
    reported; an 80-line function and a named kernel are not."""
    def function(name, length, decorator=""):
        return decorator + f"def {name}():\n" + "    x = 1\n" * (length - 2) + "    return x\n"

    source = ('"""Kernels. ``named`` stays one loop: splitting it would cost speed."""\n'
              + function("short", 80) + function("long", 81)
              + function("named", 120, "@numba.njit\n") + function("unnamed", 120, "@_jit\n"))
    assert _oversized(source) == ["long: 81 lines", "unnamed: 120 lines"]
    assert _oversized("x = 1\n" * 501) == ["501 lines"]
    assert _oversized("x = 1\n" * 500) == []


SIZED = sorted(str(p.relative_to(ROOT)) for p in MODULES.values())


@pytest.mark.parametrize("path", [p for p in SIZED if p not in SIZE_OFFENDERS])
def test_modules_and_functions_keep_their_size(path):
    found = _oversized((ROOT / path).read_text(encoding="utf-8"))
    assert found == [], f"{path}: {', '.join(found)}; split by subject, into functions that read as their steps"


def test_known_size_offenders_still_offend():
    """An offender that now complies leaves ``SIZE_OFFENDERS``, so the size test guards it too."""
    mended = [p for p in SIZE_OFFENDERS if not _oversized((ROOT / p).read_text(encoding="utf-8"))]
    assert mended == [], f"these comply now: remove them from SIZE_OFFENDERS: {mended}"
