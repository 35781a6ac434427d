"""Tests share their fixtures and data builders through ``conftest.py`` instead of re-defining them per file."""

from __future__ import annotations

import ast
import pathlib

TESTS = pathlib.Path(__file__).resolve().parent
#: what conftest.py provides besides the ``one_thread`` fixture: the toy demo datasets (toy_episodes, toy_dataset)
SHARED_CALLS = {"episodes_to_tensordict"}


def test_no_test_file_redefines_a_shared_fixture_or_builder():
    found = []
    for path in sorted(TESTS.glob("test_*.py")):
        for fn in ast.walk(ast.parse(path.read_text())):
            if not isinstance(fn, ast.FunctionDef) or fn.name.startswith("test_"):
                continue
            calls = {n.func.attr if isinstance(n.func, ast.Attribute) else getattr(n.func, "id", "")
                     for n in ast.walk(fn) if isinstance(n, ast.Call)}
            if "one_thread" in fn.name or calls & SHARED_CALLS:
                found.append(f"{path.name}:{fn.lineno} {fn.name}")
    assert found == [], "use the conftest.py fixtures (one_thread, toy_episodes, toy_dataset):\n" + "\n".join(found)
