"""``consensus-bench`` as a smoke test: it runs end to end and reports sane figures.

No timing is asserted (the CI machines are shared): only that every figure is there, finite and
positive, that the ratios and targets are computed from the rows, and the traffic model.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
from pathlib import Path
from typing import Any

import pytest

from training.perf import bench, throughput, timing
from training.perf.bench import DEFAULT_BENCH_SECTIONS


@pytest.mark.slow  # every kernel compiles on a cold numba cache: minutes on 2 cores
def test_smoke_run_writes_every_section(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.json"
    assert bench.main(["--smoke", "--json", str(out), "--repeats", "1", "--targets"]) == 0
    printed = capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["bandwidth_GBps"] > 0
    assert data["machine"]["cores"] >= 1
    rows = data["rows"]
    sections = {r["section"] for r in rows}
    assert sections == set(DEFAULT_BENCH_SECTIONS)  # training: only when asked for
    for r in rows:
        if r["note"].startswith("skipped"):
            continue
        assert r["rate"] is not None and r["rate"] > 0 and math.isfinite(r["rate"]), r
        assert r["step_s"] > 0 and r["cpu_s"] is not None and r["cpu_s"] >= 0
        assert r["rate"] == pytest.approx(r["agents"] / r["step_s"])
    vec = [r for r in rows if r["section"] == "vector"]
    assert {(r["params"]["B"], r["params"]["n"], r["params"]["coefficients"]) for r in vec} >= {
        (b, n, c) for b in (1, 4) for n in (3, 10) for c in ("constant", "time-varying")}
    assert any(r["note"] == "numpy fallback" for r in vec)
    core = [r for r in rows if r["section"] == "core"]
    assert any("cost_per_10x_edges" in r["extra"] for r in core)
    assert not any("diverged" in r["note"] for r in rows if r["section"] in ("core", "torch"))
    assert "Targets:" in printed and "memory bandwidth" in printed
    names = {t["target"].split(",")[0] for t in data["targets"]}
    assert any(n.startswith("SB3 adapter") for n in names)
    has = {m: importlib.util.find_spec(m) is not None for m in ("mpe2", "supersuit")}
    mpe = [r for r in rows if r["name"].startswith("mpe2")]
    assert len(mpe) == 1 and (mpe[0]["rate"] is not None) == has["mpe2"]
    if has["mpe2"]:
        assert "MPE2" in printed
        ours = next(r for r in rows if r["section"] == "parallel" and r["params"]["n"] == 3)
        goal = next(t for t in data["targets"] if t["target"].startswith("parallel env"))
        assert goal["value"] == pytest.approx(ours["rate"] / mpe[0]["rate"])
        assert goal["status"] in ("met", "MISSED")
    ss = [r for r in rows if r["name"].startswith("supersuit")]
    assert all((r["rate"] is not None) == has["supersuit"] for r in ss) and len(ss) == 2


def test_no_compare_and_sections(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    bench.main(["--smoke", "--sections", "core", "--no-compare", "--repeats", "1", "--json", str(out)])
    data = json.loads(out.read_text())
    assert {r["section"] for r in data["rows"]} == {"core"}
    for argv in (["--sections", "gpu"], ["--quick", "--smoke"]):  # argparse's usage errors
        with pytest.raises(SystemExit):
            bench.main(argv)


def test_traffic_model_by_hand() -> None:
    # ring of 10 (E = 20), constant, float64, B = 1: state 5*10*8 + t 16 + coefficients 30*8 = 656
    # per row, graph arrays 8*11 + 8*20 + 20*8 + 10*8 = 488 shared: (656 + 488) / 10 per agent-step
    assert timing.core_bytes(10, 20, method="rk4", modes=0, itemsize=8, batch=1) == pytest.approx(114.4)
    # sinusoidal adds cos/sin of 30 phases and one weight + omega: 2*30*8 + 16 = 496 per row
    assert timing.core_bytes(10, 20, method="rk4", modes=1, itemsize=8, batch=1) == pytest.approx(164.0)
    # exact: Phi, Gamma 2*100*8 + state 400 + 16 = 2016 per row, Psi 800 shared over B = 4
    assert timing.core_bytes(10, 20, method="exact", modes=0, itemsize=8, batch=4) == pytest.approx(221.6)


def test_measure_and_bandwidth_are_positive() -> None:
    calls = []
    rate, sec, _cpu = timing.measure(lambda: calls.append(1), 7, 0.01, 2)
    assert rate > 0 and sec > 0 and rate == pytest.approx(7 / sec) and len(calls) >= 3
    assert timing.bandwidth_probe(4, repeats=2) > 0.01


@pytest.mark.skipif("CONSENSUS_BENCH_JSON" not in os.environ,
                    reason="CONSENSUS_BENCH_JSON: the --json of a `consensus-bench --quick` run (.ci/run)")
def test_quick_run_json() -> None:
    """The JSON of a real ``consensus-bench --quick`` run (CI runs it, then this): every section and
    every benchmarked size is there, each figure finite and positive; no timing is asserted."""
    data = json.loads(Path(os.environ["CONSENSUS_BENCH_JSON"]).read_text())
    assert data["args"]["quick"] is True
    rows = [r for r in data["rows"] if not r["note"].startswith("skipped")]
    assert {r["section"] for r in rows} == set(DEFAULT_BENCH_SECTIONS)
    for r in rows:
        assert r["rate"] > 0 and math.isfinite(r["rate"]) and r["step_s"] > 0, r
    grid = {(b, n, c) for b in (1, 64) for n in (3, 10, 100) for c in ("constant", "time-varying")}
    for name in ("ConsensusVectorEnv", "SharedPolicyVecEnv"):
        got = {(r["params"]["B"], r["params"]["n"], r["params"]["coefficients"]) for r in rows
               if r["name"] == name and "coefficients" in r["params"]}
        assert got >= grid, (name, grid - got)
    core = {r["params"]["n"] for r in rows if r["section"] == "core"}
    assert core == {1000, 10000, 100000}
    assert {t["status"] for t in data["targets"]} <= {"met", "MISSED", "n/a", "info"}


@pytest.mark.parametrize("backend", ["numpy", "numba"] if bench.kernels.AVAILABLE else ["numpy"])
def test_bounded_stepper_keeps_the_timed_steps_out_of_the_guard(backend: str) -> None:
    """Under ``u = 0`` the core section's plant leaves the divergence bound after ~10^3 steps; the
    stepper puts the initial state back every RESTORE_EVERY calls, so no row ever diverges, and its
    state is always the plain trajectory's state ``calls mod RESTORE_EVERY`` steps in."""
    import numpy as np

    period = timing.RESTORE_EVERY
    _, plain = bench._core(100, 0, backend)
    _, timed = bench._core(100, 0, backend)
    step = timing.bounded_stepper(timed, np.zeros((1, 100)))
    u = np.zeros((1, 100))
    states = [plain.x]
    for _ in range(period):
        plain.step(u)
        states.append(plain.x)
    for k in range(1, 3 * period + 8):
        step()
        np.testing.assert_array_equal(timed.x, states[k % period])
    while not plain.any_diverged and plain.t[0] < 100.0:  # the plain trajectory does diverge ...
        plain.step(u)
    assert plain.any_diverged
    for _ in range(round(float(plain.t[0]) / plain.dt) + period):  # ... the timed one never
        step()
    assert not timed.any_diverged and timing.diverged_note(timed) == ""
    assert timing.diverged_note(plain) != ""


# ---------------------------------------------------------------------------- the MPE2 comparison
def fake_mpe2(monkeypatch: pytest.MonkeyPatch, versions: dict[str, Any]) -> None:
    """An ``mpe2`` package with the given ``simple_spread_vN`` modules (``parallel_env`` factories)."""
    import sys
    import types

    pkg = types.ModuleType("mpe2")
    pkg.__version__ = "9.9"  # type: ignore[attr-defined]
    pkg.__path__ = []  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "mpe2", pkg)
    for name in ("simple_spread_v3", "simple_spread_v4"):
        monkeypatch.delitem(sys.modules, f"mpe2.{name}", raising=False)
    for name, factory in versions.items():
        mod = types.ModuleType(f"mpe2.{name}")
        mod.parallel_env = factory  # type: ignore[attr-defined]
        monkeypatch.setitem(sys.modules, f"mpe2.{name}", mod)


def stand_in(**kw: Any) -> Any:
    """A PettingZoo parallel env standing in for MPE2's (the loop measured is the same)."""
    import consensus_env as ce

    return ce.parallel_env("paper-a", max_cycles=kw["max_cycles"])


@pytest.mark.parametrize("present", [["simple_spread_v4"], ["simple_spread_v3"],
                                     ["simple_spread_v3", "simple_spread_v4"]])
def test_mpe2_spread_v4_of_new_releases_else_v3(present: list[str], monkeypatch: pytest.MonkeyPatch,
                                                tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fake_mpe2(monkeypatch, {name: stand_in for name in present})
    name, _ = bench.mpe_spread()
    assert name == ("simple_spread_v4" if "simple_spread_v4" in present else "simple_spread_v3")
    out = tmp_path / "b.json"
    argv = ["--smoke", "--sections", "parallel", "--repeats", "1", "--compare", "--json", str(out)]
    assert bench.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    mpe = [r for r in rows if r["name"].startswith("mpe2")]
    assert [r["name"] for r in mpe] == [f"mpe2 {name}"] and mpe[0]["rate"] > 0
    assert f"MPE2 {name}" in capsys.readouterr().out


@pytest.mark.parametrize("case", ["neither version", "the env fails"])
def test_mpe2_comparison_that_cannot_run_is_loud(case: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    def broken(**kw: Any) -> Any:
        raise RuntimeError("no renderer")

    fake_mpe2(monkeypatch, {} if case == "neither version" else {"simple_spread_v4": broken})
    why = "neither simple_spread_v4 nor simple_spread_v3" if case == "neither version" else "no renderer"
    out = tmp_path / "b.json"
    argv = ["--smoke", "--sections", "parallel", "--repeats", "1", "--json", str(out)]
    assert bench.main(argv) == 0  # by default: a row "skipped: reason", printed
    printed = capsys.readouterr().out
    row = next(r for r in json.loads(out.read_text())["rows"] if r["name"].startswith("mpe2"))
    assert row["note"].startswith("skipped: ") and why in row["note"] and row["rate"] is None
    assert "Not measured:" in printed and why in printed
    assert bench.main([*argv, "--compare"]) == 1  # asked for explicitly: exit status 1, one line why
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("consensus-bench: error: --compare: mpe2") and why in err[0]


needs_learners = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("benchmarl", "stable_baselines3")),
    reason="the training section's learners need the benchmarl and train extras")


@needs_learners
def test_training_section_rows_ratios_and_targets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "train.json"
    argv = ["--smoke", "--sections", "training", "--repeats", "1", "--targets", "--json", str(out)]
    assert bench.main(argv) == 0
    printed = capsys.readouterr().out
    rows = json.loads(Path(out).read_text())["rows"]
    assert {r["section"] for r in rows} == {"training"}
    by_name = {r["name"]: r for r in rows}
    learners = [n for n in throughput.LEARNERS if n != "bound"]
    assert set(by_name) >= {"learner bound", "zero input", *learners}
    for name in ["learner bound", *learners]:
        r = by_name[name]
        assert r["rate"] > 0 and r["rate"] == pytest.approx(r["agents"] / r["step_s"]), r
        assert (r["extra"]["test_return"] is None) == (name == "learner bound")
    assert math.isfinite(by_name["zero input"]["extra"]["test_return"])
    rate = {n: by_name["learner bound" if n == "bound" else n]["rate"] for n in throughput.LEARNERS}
    for _key, top, bottom in throughput.RATIOS:
        assert by_name[f"{top} / {bottom}"]["extra"]["ratio"] == pytest.approx(rate[top] / rate[bottom])
    for native in ("native-mappo", "native-ippo", "native-mappo-sb3ppo", "native-ippo-sb3ppo"):
        score = by_name[f"{native} - sb3-ppo"]["extra"]["ratio"]
        assert score == pytest.approx(by_name[native]["extra"]["test_return"]
                                      - by_name["sb3-ppo"]["extra"]["test_return"])
    goals = [t for t in json.loads(Path(out).read_text())["targets"] if t["target"].startswith("training")]
    assert len(goals) == 9 and {t["status"] for t in goals} <= {"met", "MISSED"}
    assert "learner bound" in printed and "training native-mappo / bound" in printed
    assert "[test return" in printed


def test_training_section_without_benchmarl_is_skipped_rows(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")  # the learner bound runs
    monkeypatch.setattr(throughput, "missing_libraries",
                        lambda learners: {n: "benchmarl not installed (pip install consensus_env[benchmarl])"
                                          for n in learners if n != "bound"})
    out = tmp_path / "b.json"
    argv = ["--smoke", "--sections", "training", "--repeats", "1", "--json", str(out)]
    assert bench.main(argv) == 0
    assert "Not measured:" in capsys.readouterr().out
    rows = {r["name"]: r for r in json.loads(out.read_text())["rows"]}
    for name in throughput.LEARNERS[1:]:
        assert rows[name]["note"] == "skipped: benchmarl not installed (pip install consensus_env[benchmarl])"
        assert rows[name]["rate"] is None
    assert rows["learner bound"]["rate"] > 0
    assert bench.main([*argv, "--compare"]) == 1  # asked for explicitly: exit status 1
    assert capsys.readouterr().err.startswith("consensus-bench: error: --compare: native-mappo skipped")
