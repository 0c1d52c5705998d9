"""docs/ecosystem.md: every ``python`` block runs as a script (a fresh interpreter in an empty
folder) where its library is installed, and prints what it says."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

PAGE = Path(__file__).resolve().parents[1] / "docs" / "ecosystem.md"

#: page section -> the modules its snippet needs (skipped where one is missing)
REQUIRES: dict[str, tuple[str, ...]] = {
    "TorchRL": ("torchrl",),
    "BenchMARL": ("benchmarl",),
    "RLlib": ("ray.rllib",),
    "AgileRL": ("agilerl", "peft"),
    "Tianshou": ("tianshou",),
    "Gymnasium ids in worker processes": ("stable_baselines3",),
}


def snippets() -> dict[str, list[str]]:
    """Section title -> its ``python`` code blocks."""
    out: dict[str, list[str]] = {}
    section = ""
    for part in re.split(r"^(## .+)$", PAGE.read_text(), flags=re.MULTILINE):
        if part.startswith("## "):
            section = part[3:].strip()
            continue
        blocks = re.findall(r"^```python\n(.*?)^```", part, flags=re.MULTILINE | re.DOTALL)
        if blocks:
            out[section] = blocks
    return out


def installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # a missing parent package
        return False


def test_every_library_section_has_one_snippet() -> None:
    found = snippets()
    assert set(found) == set(REQUIRES)
    assert all(len(blocks) == 1 for blocks in found.values())


@pytest.mark.parametrize("section", list(REQUIRES))
def test_snippet_runs(section: str, tmp_path: Path) -> None:
    missing = [m for m in REQUIRES[section] if not installed(m)]
    if missing:
        pytest.skip(f"needs {', '.join(missing)}")
    (code,) = snippets()[section]
    script = tmp_path / "snippet.py"
    script.write_text(code)
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                         timeout=900)
    assert out.returncode == 0, out.stderr[-4000:]
    printed = out.stdout.strip().splitlines()
    assert printed, "the snippet printed nothing"
    expected = {"TorchRL": "torch.Size([64, 150, 10, 1])", "Tianshou": "8 (4, 10)",
                "Gymnasium ids in worker processes": "(2, 27)"}
    if section in expected:
        assert expected[section] in printed
