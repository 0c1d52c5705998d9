"""The README and docs/ pages: every relative link, image and anchor resolves, every test they name
exists, the README stays small and shows CI's test command."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_BYTES = 25_000

FENCE = re.compile(r"^(```|~~~).*?^\1", re.M | re.S)
LINK = re.compile(r"!?\[([^\]]*)\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)
TEST_REF = re.compile(r"(test_\w+\.py)::(test_\w+)")


def prose(path: Path) -> str:
    """The page without its fenced code blocks (whose ``#`` lines are not headings)."""
    return FENCE.sub("", path.read_text(encoding="utf-8"))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for heading in HEADING.findall(prose(path)):
        base = slug(heading)
        k = seen.get(base, 0)
        seen[base] = k + 1
        out.add(base if k == 0 else f"{base}-{k}")
    return out


def relative_links(path: Path) -> list[tuple[str, str]]:
    return [(text, target) for text, target in LINK.findall(prose(path))
            if not re.match(r"[a-z][a-z0-9+.-]*:", target)]  # http:, https:, mailto:


def test_slug_follows_github() -> None:
    assert slug("The main job: consensus error on the paper's example") == \
        "the-main-job-consensus-error-on-the-papers-example"
    assert slug("Gymnasium: `gym.make` and the vector env") == "gymnasium-gymmake-and-the-vector-env"
    assert slug("Scale out with Ray (RLlib)") == "scale-out-with-ray-rllib"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_and_anchors_resolve(page: Path) -> None:
    broken = []
    for text, target in relative_links(page):
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.exists():
            broken.append(f"[{text}]({target}): no file {dest.relative_to(ROOT)}")
        elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
            broken.append(f"[{text}]({target}): no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not broken, "\n".join(broken)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_named_tests_exist(page: Path) -> None:
    missing = []
    for module, name in TEST_REF.findall(page.read_text(encoding="utf-8")):
        source = ROOT / "tests" / module
        text = source.read_text(encoding="utf-8") if source.is_file() else ""
        if not re.search(rf"^\s*def {name}\(", text, re.M):
            missing.append(f"{module}::{name}")
    assert not missing, f"{page.name} names tests that do not exist: {missing}"


def test_every_docs_page_is_linked_from_the_readme() -> None:
    linked = {(README.parent / t.partition("#")[0]).resolve() for _, t in relative_links(README)}
    unlinked = [p.name for p in PAGES[1:] if p.resolve() not in linked]
    assert not unlinked, f"docs pages not linked from README.md: {unlinked}"


def test_readme_is_small() -> None:
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, f"README.md: {size} bytes > {README_MAX_BYTES}; move detail to docs/"


def test_readme_shows_the_ci_test_command() -> None:
    """The install-and-test command of ``.ci/run``, less pip's ``-q`` (CI keeps its log short)."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    commands = [line.strip() for line in ci.splitlines()
                if line.strip().startswith("pip install") and "python -m pytest" in line]
    assert commands, ".ci/run has no 'pip install ... && python -m pytest' line"
    command = re.sub(r"^pip install -q ", "pip install ", commands[0])
    assert command in README.read_text(encoding="utf-8"), f"README.md does not show CI's command: {command}"


PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```\n\n?(.*?)(?=\n\n|\Z)", re.M | re.S)
#: A trailing comment that states a value (``# 3.598...``, ``# (1001,) (1001, 3)``, ``# [0.6 ...]``).
VALUE_COMMENT = re.compile(r"  # ([\[(\d].*)$")


def readme_python_blocks() -> list[tuple[str, str]]:
    """``(code, the paragraph after it)`` for every ``python`` block of the README."""
    return PYTHON_BLOCK.findall(README.read_text(encoding="utf-8"))


def shown(value: object) -> str:
    """How the README writes a value: a tuple's items separated by spaces, anything else by ``str``."""
    return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)


def matches(stated: str, actual: str) -> bool:
    """``stated`` equals ``actual``, or is its prefix where it ends in ``...``."""
    stated = stated.strip()
    head, dots, _ = stated.partition("...")
    return actual.strip().startswith(head) if dots else actual.strip() == stated


@pytest.mark.parametrize("code, after", readme_python_blocks(),
                         ids=[c.splitlines()[0][:40] for c, _ in readme_python_blocks()])
def test_readme_python_blocks_give_what_the_readme_says(code: str, after: str) -> None:
    """Each Python block of the README runs; what the paragraph after it says it prints (``prints
    `A` and `B```), and every value a trailing comment states of an expression or a print, is what
    the code gives."""
    import ast
    import contextlib
    import io

    if "stable_baselines3" in code:
        pytest.importorskip("stable_baselines3")
    lines = code.splitlines()
    ns: dict[str, object] = {}
    printed = io.StringIO()
    for stmt in ast.parse(code).body:
        src = ast.get_source_segment(code, stmt) or ""
        comment = VALUE_COMMENT.search(lines[stmt.end_lineno - 1]) if stmt.end_lineno else None
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            is_value = isinstance(stmt, ast.Expr) and not (
                isinstance(stmt.value, ast.Call) and getattr(stmt.value.func, "id", "") == "print")
            value = eval(src, ns) if is_value else None
            if not is_value:
                exec(src, ns)
        printed.write(out.getvalue())
        if comment and isinstance(stmt, ast.Expr):  # a value or a print, not an assignment's note
            actual = shown(value) if is_value else out.getvalue()
            note = comment.group(1)
            stated = note.partition("...")[0] + "..." if "..." in note else note  # "3.598..., max_i ..."
            assert matches(stated, actual), f"{src!r}: the README says {stated!r}, the code gives {actual!r}"
    said = re.match(r"prints ((?:`[^`]+`(?:, | and )?)+)", after)  # "prints `A` and `B`."
    if said:
        stated_outputs = re.findall(r"`([^`]+)`", said.group(1))
        lines_printed = printed.getvalue().splitlines()
        for stated in stated_outputs:
            assert any(matches(stated, line) for line in lines_printed), (stated, lines_printed)


#: Commands and modules that do not exist (the generalisation splits are tasks, the BenchMARL trainer is
#: training.benchmarl, training recipes are commands): no page may tell a reader to use them.
GONE = ("consensus_env.suites", "python -m training.tasks", "training.task_runs",
        "python -m consensus_env.benchmarl", "consensus_env.benchmarl.run", "consensus-eval --suite",
        "consensus-train --suite", "--test-seeds N")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_page_names_a_command_that_is_gone(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    assert [g for g in GONE if g in text] == []
