"""The package's import graph (``docs/design.md``, *Module graph*): floors, no cycles, no private imports.

Read from the source with ``ast`` (nothing is imported), counting the imports inside functions too: a
function-level import is still an arrow of the graph, only a later one. A module-name string
(``"torchrl_frmd.x"``, ``"torchrl_frmd.x:attr"``, ``"pkg.mod:attr"``) is an arrow as well, the one
``importlib.import_module`` follows at run time: only the dispatchers (:data:`DISPATCHERS`: the stage registry,
the CLI and the package's lazy API) may hold one or call ``import_module``, and their strings count as arrows of
the graph (so the registry sits on the stages' floor: consulting it reaches the stages).
"""

from __future__ import annotations

import ast
import pathlib
import re

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "torchrl_frmd"

#: floors, bottom first; a module may import from its own floor or a lower one, never from a higher one
FLOORS = [
    ("foundations", ["keys", "prodmp", "edm", "normalize", "metrics", "tasks", "files", "interrupt", "screen",
                     "checkpoint", "restore", "presets"]),
    ("models", ["encoders", "networks", "fastpath", "policy", "modules", "sequential", "teacher", "actor",
                "baselines"]),
    ("losses", ["losses"]),
    ("envs", ["envs"]),
    ("data", ["data"]),
    ("evaluation", ["evaluation"]),
    ("engine", ["engine"]),
    ("stages", ["stages", "registry"]),
    ("top", ["bench", "plots", "report", "suite_presets", "suite", "cli", ""]),  # "" is the package's own __init__
]
MAX_LINES = 600
#: the modules that resolve names to modules at run time (their tables of module-name strings are the point)
DISPATCHERS = {"registry", "cli", ""}
#: modules that may call ``import_module`` on third-party names only (no package module-name string is allowed
#: in them either: the string check below covers them)
THIRD_PARTY_IMPORTERS = {"data.importers"}  # the optional demo readers: h5py, mani_skill, minari, pyarrow
#: a string naming a module: ``torchrl_frmd[.x...][:attr]`` or ``pkg.mod[.x...]:attr``
MODULE_STRING = re.compile(r"^(torchrl_frmd(\.\w+)+(:\w+)?|torchrl_frmd:\w+|[A-Za-z_]\w*(\.\w+)+:[A-Za-z_]\w*)$")


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for f in sorted(PKG.rglob("*.py")):
        parts = f.relative_to(PKG).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


MODULES = _modules()


def _owner(dotted: str) -> str | None:
    """The package module that defines ``dotted`` (``torchrl_frmd.a.b.name`` -> ``a.b``), or None if external."""
    if dotted != "torchrl_frmd" and not dotted.startswith("torchrl_frmd."):
        return None
    name = dotted[len("torchrl_frmd."):] if dotted != "torchrl_frmd" else ""
    while name not in MODULES:
        name = name.rpartition(".")[0]
    return name


def _docstrings(tree: ast.AST) -> set[int]:
    """``id`` of every docstring constant (prose may name modules; only code strings are arrows)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def _imports(module: str):
    """``(target module, imported names, line, at function level, source line)`` of every package import.

    A module-name string naming a package module is yielded too (imported names ``[]``, at module level).
    """
    path = MODULES[module]
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source)
    is_pkg = path.name == "__init__.py"
    docs = _docstrings(tree)

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if (isinstance(child, ast.Constant) and isinstance(child.value, str) and id(child) not in docs
                    and MODULE_STRING.match(child.value)):
                target = _owner(child.value.partition(":")[0])
                if target is not None:
                    yield target, [], child.lineno, False, lines[child.lineno - 1]
            if isinstance(child, ast.Import):
                for alias in child.names:
                    target = _owner(alias.name)
                    if target is not None:
                        yield target, [], child.lineno, in_function, lines[child.lineno - 1]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    parts = ("torchrl_frmd." + module).rstrip(".").split(".")
                    parts = parts[: len(parts) - child.level + (1 if is_pkg else 0)]
                    base = ".".join(parts + ([base] if base else []))
                if _owner(base) is None:
                    continue
                for alias in child.names:  # `from pkg import submodule` imports the submodule
                    sub = _owner(f"{base}.{alias.name}")
                    target = sub if sub != _owner(base) else _owner(base)
                    yield target, [alias.name], child.lineno, in_function, lines[child.lineno - 1]
            yield from visit(child, nested)

    yield from visit(tree, False)


def _floor(module: str) -> int:
    top = module.split(".")[0]
    for i, (_, members) in enumerate(FLOORS):
        if top in members:
            return i
    raise AssertionError(f"module {module or '__init__'!r} has no floor: add it to FLOORS and docs/design.md")


EDGES = {m: {t for t, *_ in _imports(m) if t != m} for m in MODULES}


def test_every_module_has_a_floor():
    for m in MODULES:
        _floor(m)


def test_no_import_cycles_counting_function_level_imports():
    state: dict[str, int] = {}
    cycles = []

    def dfs(u, stack):
        state[u] = 1
        stack.append(u)
        for v in sorted(EDGES[u]):
            if state.get(v) == 1:
                cycles.append(" -> ".join(stack[stack.index(v):] + [v]))
            elif not state.get(v):
                dfs(v, stack)
        stack.pop()
        state[u] = 2

    for m in sorted(MODULES):
        if not state.get(m):
            dfs(m, [])
    assert cycles == [], f"import cycles: {cycles}"


def test_imports_point_down_the_floors():
    bad = [f"{m or '__init__'} ({FLOORS[_floor(m)][0]}) imports {t} ({FLOORS[_floor(t)][0]})"
           for m, targets in EDGES.items() for t in targets if _floor(t) > _floor(m)]
    assert bad == [], "imports from a higher floor:\n" + "\n".join(bad)


def test_no_private_names_are_imported_across_modules():
    bad = [f"{MODULES[m].relative_to(PKG.parent)}:{line}: {src.strip()}"
           for m in MODULES for t, names, line, _, src in _imports(m)
           if t != m and any(n.startswith("_") for n in names)]
    assert bad == [], "private imports:\n" + "\n".join(bad)


def _late_binding(module: str):
    """``(line, what)`` of every module-name string and ``import_module``/``__import__`` call in ``module``."""
    tree = ast.parse(MODULES[module].read_text())
    docs = _docstrings(tree)
    for node in ast.walk(tree):
        if (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
                and MODULE_STRING.match(node.value) and _owner(node.value.partition(":")[0]) != module):
            yield node.lineno, f"module-name string {node.value!r}"
        elif isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if name in ("import_module", "__import__") and module not in THIRD_PARTY_IMPORTERS:
                yield node.lineno, f"{name}(...) call"


def test_module_names_are_resolved_only_by_the_dispatchers():
    """A string that names a module is an import the AST cannot see: only the registry, the CLI and the lazy API."""
    bad = [f"{MODULES[m].relative_to(PKG.parent)}:{line}: {what}" for m in sorted(MODULES) if m not in DISPATCHERS
           for line, what in _late_binding(m)]
    assert bad == [], ("late-bound imports outside the dispatchers (import the module, or register it with "
                       "torchrl_frmd.registry):\n" + "\n".join(bad))


def test_function_level_imports_only_for_simulators_and_with_a_reason():
    lazy = [(m, t, line, src) for m in MODULES for t, names, line, in_fn, src in _imports(m) if in_fn]
    undocumented = [f"{MODULES[m].relative_to(PKG.parent)}:{line}: {src.strip()}" for m, t, line, src in lazy
                    if "# lazy:" not in src]
    assert undocumented == [], ("function-level imports without a '# lazy: <reason>' comment:\n"
                                + "\n".join(undocumented))
    assert {t for _, t, _, _ in lazy} <= {"envs.metaworld", "envs.maniskill"}  # the simulator adapters only


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_file_is_too_long(module):
    n = len(MODULES[module].read_text().splitlines())
    assert n <= MAX_LINES, f"{MODULES[module].name}: {n} lines (> {MAX_LINES}): split it by concept"


def test_the_checker_sees_cycles_and_upward_imports(tmp_path, monkeypatch):
    """The checks above can fail: a fake package with a function-level cycle is caught."""
    pkg = tmp_path / "torchrl_frmd"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "keys.py").write_text("def f():\n    from torchrl_frmd.evaluation import _x  # lazy: no reason\n")
    (pkg / "evaluation.py").write_text("from torchrl_frmd import keys\n_x = 1\n")
    (pkg / "prodmp.py").write_text('"""Docs may name torchrl_frmd.evaluation."""\nimport importlib\n\n\n'
                                   'def f():\n    return importlib.import_module("torchrl_frmd.engine.loop")\n')
    (pkg / "engine").mkdir()
    (pkg / "engine" / "__init__.py").write_text("")
    (pkg / "engine" / "loop.py").write_text('TARGET = "torchrl_frmd.prodmp:f"\n')
    monkeypatch.setattr(__import__(__name__), "PKG", pkg)
    monkeypatch.setattr(__import__(__name__), "MODULES", _modules())
    edges = {m: {t for t, *_ in _imports(m) if t != m} for m in MODULES}
    assert edges["keys"] == {"evaluation"} and edges["evaluation"] == {"keys"}  # a cycle, via a function's import
    assert _floor("evaluation") > _floor("keys")  # and an upward import
    assert any(n.startswith("_") for m in MODULES for _, names, *_ in _imports(m) for n in names)
    # a cycle closed by module-name strings only (the docstring is not an arrow), and both strings are flagged
    assert edges["prodmp"] == {"engine.loop"} and edges["engine.loop"] == {"prodmp"}
    assert sorted(w for _, w in _late_binding("prodmp")) == ["import_module(...) call",
                                                             "module-name string 'torchrl_frmd.engine.loop'"]
    assert [w for _, w in _late_binding("engine.loop")] == ["module-name string 'torchrl_frmd.prodmp:f'"]
