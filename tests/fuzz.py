"""Long property-based fuzzing of the environments: ``tests/test_fuzz_envs.py`` under the
``long`` hypothesis profile, repeated until a number of fuzzed env steps is reached.

Every view is fuzzed (PettingZoo parallel and AEC, Gymnasium, vector, SB3 adapter, the engine,
and the TorchRL env where ``torchrl`` is installed), and so is every action dtype numpy and torch
offer; the summary counts the steps of each (``dtypes=``, ``torchrl=``, ...), so a kind that did not
run (``torchrl`` missing) shows as absent.

A tool of the test suite (not installed with the package), run from a repository checkout::

    python tests/fuzz.py                          # >= 10^6 fuzzed env steps (about 1-2 h on 2 cores)
    python tests/fuzz.py --min-steps 200000 --profile default

Equivalent by hand: ``HYPOTHESIS_PROFILE=long FUZZ_REPORT=fuzz.json python -m pytest
tests/test_fuzz_envs.py`` (pytest's summary prints ``fuzz (...): N env steps fuzzed``). Every
round draws new random examples (the long profile is not derandomised); a falsifying example is
shrunk, printed by hypothesis and stored in ``.hypothesis/`` so the next run replays it first.
Exit status 0 when every round passed and the target was reached.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
FUZZ_TESTS = HERE / "test_fuzz_envs.py"


def run_round(profile: str, extra: Sequence[str]) -> tuple[int, dict[str, int]]:
    """One pytest run of the fuzz module; returns its exit status and step counters."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "fuzz.json"
        env = {**os.environ, "HYPOTHESIS_PROFILE": profile, "FUZZ_REPORT": str(report)}
        rc = subprocess.call(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(FUZZ_TESTS), *extra],
            cwd=ROOT,
            env=env,
        )
        stats = json.loads(report.read_text()) if report.is_file() else {}
    return rc, {k: int(v) for k, v in stats.items() if isinstance(v, int)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tests/fuzz.py", description=(__doc__ or "").split("\n\n")[0])
    p.add_argument(
        "--min-steps", type=int, default=1_000_000, help="fuzzed env steps to reach (default 10^6)"
    )
    p.add_argument("--profile", default="long", help="hypothesis profile of tests/conftest.py (default long)")
    p.add_argument("--max-rounds", type=int, default=20)
    p.add_argument("pytest_args", nargs="*", help="extra pytest arguments (e.g. -k views)")
    ns = p.parse_args(argv)
    total: dict[str, int] = {}
    t0 = time.perf_counter()
    for k in range(1, ns.max_rounds + 1):
        rc, stats = run_round(ns.profile, ns.pytest_args)
        for key, value in stats.items():
            if key != "exitstatus":
                total[key] = total.get(key, 0) + value
        steps = total.get("env_steps", 0)
        print(
            f"fuzz: round {k}: exit {rc}, {stats.get('env_steps', 0)} env steps; total {steps} "
            f"in {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
        if rc != 0:
            print("fuzz: FAILED (the falsifying example is printed above)")
            return 1
        if steps >= ns.min_steps:
            break
    detail = ", ".join(f"{k}={v}" for k, v in sorted(total.items()) if k != "env_steps")
    print(f"fuzz: {total.get('env_steps', 0)} env steps fuzzed ({detail}), no failure")
    return 0 if total.get("env_steps", 0) >= ns.min_steps else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
