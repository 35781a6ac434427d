"""The package's docstrings, strings and comments say what and why; measured results and project history live in
``docs/`` (a number measured on one machine, or a date, goes stale in code where no one re-measures it)."""

from __future__ import annotations

import ast
import io
import pathlib
import re
import tokenize

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "torchrl_frmd"
STALE = {
    "a date": re.compile(r"\b20\d\d-\d\d-\d\d\b"),
    "a time measured on some machine": re.compile(r"(?<![\w.])\d+(\.\d+)? ?(ms|s/step)\b"
                                                  r"|\bon this (CPU|machine|box)\b|2-core"),
    # a percentage is a measured rate, except the conventional 95 % of a confidence interval
    "a measured percentage": re.compile(r"(?<![\w.])(?!95 ?%)\d+(\.\d+)? ?%(?!\d)"),
    "project history": re.compile(r"\bthe behaviour before\b|\bcost this (teacher|student)\b"),
}
#: the paper's own numbers, cited as such, and a simulator constant
ALLOWED = ("FRMD's 64.8 % convention", "frame_skip 5 x 2.5 ms")


def _texts(path: pathlib.Path):
    src = path.read_text()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.lineno, node.value
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string


def test_no_measured_numbers_or_history_in_the_package_text():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for line, text in _texts(path):
            for allowed in ALLOWED:
                text = text.replace(allowed, "")
            for what, pattern in STALE.items():
                for m in pattern.finditer(text):
                    found.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {what}: {m.group(0)!r}")
    assert found == [], "move these to docs/ (the code may cite the page):\n" + "\n".join(found)
