"""``docs/guarantees.md`` names the tests that hold its promises: every one it names exists.

Each ``file.py::test_name`` in the document must be a test function (or a parametrised one) defined
at the top level of ``tests/file.py``, so a renamed or removed test cannot leave a promise unheld.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "guarantees.md"


def test_every_test_the_guarantees_name_exists() -> None:
    text = DOC.read_text(encoding="utf-8")
    named = sorted(set(re.findall(r"`(test_[a-z0-9_]+\.py)::([A-Za-z0-9_]+)`", text)))
    assert len(named) > 50  # the document's tables were read
    defined: dict[str, set[str]] = {}
    missing = []
    for module, name in named:
        if module not in defined:
            path = ROOT / "tests" / module
            tree = ast.parse(path.read_text(encoding="utf-8")) if path.is_file() else ast.Module([], [])
            defined[module] = {n.name for n in tree.body
                               if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
        if name not in defined[module]:
            missing.append(f"{module}::{name}")
    assert not missing, f"docs/guarantees.md names tests that do not exist: {missing}"
