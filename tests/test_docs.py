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
