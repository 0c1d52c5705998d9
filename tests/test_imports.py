"""The packages' import graph: acyclic, and every module imports on its own in any order.

* Static: every ``import`` of ``consensus_env``, ``baselines`` and ``training`` (module level and
  inside functions, ``if TYPE_CHECKING:`` blocks aside) is parsed with :mod:`ast`; the graph of
  project modules has no cycle. Inside ``training`` a function-local import is allowed only for
  a module that needs an optional third-party package (which the project imports lazily), never
  to get around a cycle.
* Dynamic: fresh interpreters import every module in random orders; a module may only fail for
  a missing optional third-party package.
"""

from __future__ import annotations

import ast
import json
import random
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("consensus_env", "baselines", "training")
#: Third-party packages every install has (pyproject's ``dependencies``) plus the standard library.
CORE = {"numpy", "scipy", "networkx", "gymnasium", "pettingzoo"}


def project_modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = project_modules()


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def imports_of(name: str) -> list[tuple[str, bool]]:
    """``(imported module, inside a function)`` for every runtime import of module ``name``
    (``from A import b`` counts as ``A.b`` when that is a module, else ``A``)."""
    path = MODULES[name]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.orelse:
                    visit(sub, in_function)
                continue
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                found.extend((a.name, inner) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                for a in child.names:
                    sub = f"{base}.{a.name}"
                    found.append((sub if sub in MODULES else base, inner))
            visit(child, inner)

    visit(tree, False)
    return found


def project_target(imported: str) -> str | None:
    """The project module an import runs (the longest known prefix), or ``None`` (third party)."""
    parts = imported.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in MODULES:
            return cand
    return None


def import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for m in MODULES:
        for imported, _ in imports_of(m):
            target = project_target(imported)
            if target is not None and target != m:
                graph[m].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of nodes (first == last), or ``None``."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def dfs(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state:
                cycle = dfs(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = dfs(node)
            if cycle:
                return cycle
    return None


def test_the_cycle_finder_finds_cycles() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_import_parser_sees_function_local_and_relative_imports() -> None:
    got = dict(imports_of("training.train"))
    assert got["training.evaluation.report"] is False  # module level
    assert got["stable_baselines3.common.vec_env"] is True  # inside a function
    assert project_target("consensus_env.errors") == "consensus_env.errors"
    assert project_target("numpy.random") is None


def test_no_import_cycle_among_project_modules() -> None:
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def _needs_optional_dependency(module: str) -> bool:
    """Whether ``module`` imports (at module level) a third-party package outside :data:`CORE`."""
    for imported, inside in imports_of(module):
        top = imported.split(".")[0]
        if inside or project_target(imported) is not None or top in CORE:
            continue
        if top not in sys.stdlib_module_names and top != "__future__":
            return True
    return False


#: Function-local imports of project modules still to be moved to the top of their module.
PENDING: set[tuple[str, str]] = set()


def test_training_imports_project_modules_lazily_only_for_optional_dependencies() -> None:
    lazy = sorted({(m, target) for m in MODULES if m.startswith("training")
                   for imported, inside in imports_of(m) if inside
                   and (target := project_target(imported)) is not None
                   and not _needs_optional_dependency(target)} - PENDING)
    assert lazy == [], f"function-local imports of project modules (import them at the top): {lazy}"


SCRIPT = """
import importlib, json, sys
failed = {}
for name in json.loads(sys.argv[1]):
    try:
        importlib.import_module(name)
    except ImportError as exc:  # only a missing optional third-party package may stop a module
        cause, missing = exc, None
        while cause is not None and missing is None:  # (a wrapper may re-raise with install advice)
            missing = getattr(cause, "name", None)
            cause = cause.__cause__ or cause.__context__
        if not missing or missing.split(".")[0] in ("consensus_env", "baselines", "training"):
            raise
        failed[name] = missing
print(json.dumps(failed))
"""


@pytest.mark.parametrize("order", ["reversed", "random-1", "random-2"])
def test_every_module_imports_in_a_fresh_interpreter_in_any_order(order: str) -> None:
    names = sorted(MODULES)
    if order == "reversed":
        names.reverse()
    elif order.startswith("random"):
        random.Random(order).shuffle(names)
    proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(names)], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    skipped = json.loads(proc.stdout.strip().splitlines()[-1])
    for module, missing in skipped.items():  # each for a package the install does not have
        assert missing.split(".")[0] not in CORE, (module, missing)
