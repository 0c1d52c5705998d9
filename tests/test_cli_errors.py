"""Every CLI answers bad input with one line and exit status 2, and Ctrl-C with one line and 130;
nothing is measured, trained or evaluated before the input is known to be good."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from training.evaluation import evaluate
from training.perf import bench, soak

ROOT = Path(__file__).resolve().parents[1]


def one_line(capsys: pytest.CaptureFixture[str], prog: str) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: ") and "Traceback" not in err
    return lines[0]


# ---------------------------------------------------------------------------- consensus-eval
@pytest.mark.parametrize(("argv", "words"), [
    (["--set", "x0={[1]:2}"], ("--set x0", "unhashable")),
    (["--policy", "adaptive", "--k", "{[1]:2}"], ("--k", "unhashable")),
    (["--set", "x0=" + "(" * 5000 + ")" * 5000], ("--set x0",)),
    (["--dt", "1e-300"], ("dt", "more than the limit")),
    (["--horizon", "1e300"], ("horizon", "more than the limit")),
    (["--seeds", "100000000000"], ("seeds", "100000000000 rows", "more than the limit")),
    (["--dt", "1e300", "--horizon", "1e300"], ("dt", "exceeds 1e+06")),  # refused when the core is built
    (["--seed", "99999999999999999999"], ("seed", "2**63 - 1")),
])
def test_consensus_eval_refuses_with_one_line(argv: list[str], words: tuple[str, ...],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    rc = evaluate.main(["--scenario", "paper-a", "--policy", "zero", "--no-progress", *argv])
    line = one_line(capsys, "consensus-eval")
    assert rc == 2
    for w in words:
        assert w in line, (w, line)


def test_consensus_eval_memory_estimate_counts_the_recorded_arrays(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """One memory check (consensus_env.limits): x, r, u (3 n) and two link statistics per step and
    seed, float64, counted here by hand; a run just past the limit is refused before it runs."""
    need = 8 * (10_000 + 1) * 10 * (3 * 3 + 2)  # paper-a: 3 agents; 10,000 steps of 0.01 s; 10 seeds
    argv = ["--scenario", "paper-a", "--policy", "zero", "--seeds", "10", "--horizon", "100", "--no-progress"]
    monkeypatch.setenv("CONSENSUS_ENV_MEMORY_LIMIT", str(need))
    assert evaluate.main(argv) == 0
    capsys.readouterr()
    monkeypatch.setenv("CONSENSUS_ENV_MEMORY_LIMIT", str(need - 1))
    assert evaluate.main(argv) == 2
    line = one_line(capsys, "consensus-eval")
    assert "seeds, horizon, dt" in line and "10001 steps x 10 rows x 3 agents" in line
    assert not hasattr(evaluate, "check_memory") and not hasattr(evaluate, "memory_limit")


def test_deeply_nested_policy_json_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "policy.json").write_text("[" * 200_000 + "]" * 200_000)
    (bundle / "model.zip").write_bytes(b"PK")
    rc = evaluate.main(["--scenario", "paper-a", "--policy", f"sb3:{bundle}", "--horizon", "0.1",
                        "--no-progress"])
    assert rc == 2
    one_line(capsys, "consensus-eval")


def test_ctrl_c_in_consensus_eval_is_one_line_and_exit_130(tmp_path: Path) -> None:
    target = tmp_path / "out.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "training.evaluation.evaluate", "--scenario", "paper-a", "--policy",
         "adaptive", "--seeds", "2", "--horizon", "1000", "--dt", "0.001", "--no-progress", "--json",
         str(target)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # as from a terminal, even under nohup
    time.sleep(10.0)  # inside the evaluation (imports take seconds on a loaded machine)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert err.strip() == "consensus-eval: interrupted"
    assert not target.exists() and list(tmp_path.iterdir()) == []  # nothing half-written, no probe left


# ---------------------------------------------------------------------------- consensus-train
@pytest.mark.parametrize(("argv", "words"), [
    (["--learning-rate", "nan"], ("--learning-rate", "finite")),
    (["--ent-coef", "nan"], ("--ent-coef", "finite")),
    (["--gamma", "nan"], ("--gamma",)),
    (["--seed", "99999999999999999999"], ("--seed", "2**63 - 1")),
    (["--device", "nonsense"], ("--device", "'nonsense'")),
    (["--heldout-set", "bogus=1"], ("--heldout-set", "bogus")),
    (["--heldout-scenario", "nope"], ("--heldout-scenario", "'nope'")),
    (["--set", "x0={[1]:2}"], ("--set x0", "unhashable")),
])
def test_consensus_train_refuses_before_training(argv: list[str], words: tuple[str, ...], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("stable_baselines3")
    from training import train

    monkeypatch.setattr(train, "make_vec_env", lambda *a: pytest.fail("training started"))
    rc = train.main(["--out", str(tmp_path / "run"), "--timesteps", "64", "--no-progress-bar", *argv])
    line = one_line(capsys, "consensus-train")
    assert rc == 2
    for w in words:
        assert w in line, (w, line)
    assert not (tmp_path / "run" / "args.json").exists()


@pytest.mark.parametrize("content", ["[" * 100_000 + "]" * 100_000, '{"seed": "zero"}', '{"warp": 9}',
                                     "[1]"])
def test_resume_with_a_bad_args_json_is_one_line(content: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("stable_baselines3")
    from training import train

    (tmp_path / "args.json").write_text(content)
    assert train.main(["--resume", str(tmp_path)]) == 2
    assert "--resume" in one_line(capsys, "consensus-train")


def test_ctrl_c_in_consensus_train_is_one_line_and_exit_130(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from training import train

    def learn(self: Any, *a: Any, **k: Any) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(PPO, "learn", learn)
    rc = train.main(["--scenario", "paper-a", "--out", str(tmp_path / "run"), "--timesteps", "64",
                     "--num-envs", "1", "--n-steps", "8", "--no-progress-bar", "--no-tensorboard"])
    assert rc == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "consensus-train: interrupted"
    assert not list((tmp_path / "run").glob(".*tmp"))


# ---------------------------------------------------------------------------- bench, soak
@pytest.mark.parametrize("argv", [["--seed", "-1"], ["--repeats", "0"], ["--seconds", "nan"],
                                  ["--sections", "gpu"], ["--quick", "--smoke"]])
def test_consensus_bench_usage_errors_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    try:
        rc = bench.main(argv)
    except SystemExit as info:  # argparse's own usage errors
        rc = info.code
    assert rc == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("consensus-bench: error: ")


@pytest.mark.parametrize("bad", ["FILE/x.json", "DIR"])
def test_consensus_bench_unwritable_json_fails_before_measuring(
        bad: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "FILE").write_text("a file, not a folder")
    (tmp_path / "DIR").mkdir()
    monkeypatch.setattr(bench, "run", lambda *a: pytest.fail("measuring started"))
    assert bench.main(["--smoke", "--json", str(tmp_path / bad)]) == 2
    assert "--json" in one_line(capsys, "consensus-bench")


def test_soak_bad_input_is_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert soak.main(["--steps", "0", "--no-progress"]) == 2
    assert "--steps" in one_line(capsys, "python -m training.perf.soak")
    assert soak.main(["--steps", "10", "--set", "x0={[1]:2}", "--no-progress"]) == 2
    assert "unhashable" in one_line(capsys, "python -m training.perf.soak")
    assert soak.main(["--steps", "10", "--no-progress", "--json", str(tmp_path)]) == 2
    assert "directory" in one_line(capsys, "python -m training.perf.soak")


def test_report_of_a_damaged_run_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from training.evaluation.report import __main__ as report

    (tmp_path / "args.json").write_text(json.dumps({"scenario": 3}))
    assert report.main([str(tmp_path)]) == 2
    assert "scenario" in one_line(capsys, "python -m training.evaluation.report")


# ---------------------------------------------------------------------------- every entry point
#: Every console entry point and module command, by the module whose ``main`` it runs.
ENTRY_POINTS = {
    "consensus-eval": "training.evaluation.evaluate", "consensus-train": "training.train",
    "consensus-bench": "training.perf.bench", "consensus-tune": "training.tune",
    "consensus-benchmark": "training.benchmark", "consensus-export": "training.export",
    "python -m training.benchmarl": "training.benchmarl.run",
    "python -m training.perf.throughput": "training.perf.throughput",
    "python -m training.perf.time_to_score": "training.perf.time_to_score",
    "python -m training.perf.soak": "training.perf.soak",
    "python -m training.evaluation.report": "training.evaluation.report.__main__",
    "python -m training.evaluation.beyond_figures": "training.evaluation.beyond_figures",
}


def test_pyproject_scripts_are_the_entry_points_listed_here() -> None:
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {name: target.split(":")[0] for name, target in scripts.items()} == {
        k: v for k, v in ENTRY_POINTS.items() if not k.startswith("python -m")}


@pytest.mark.parametrize("prog", list(ENTRY_POINTS))
def test_every_entry_point_says_how_to_set_torch_threads(prog: str, capsys: pytest.CaptureFixture[str],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Every command parses through training.args (its --help ends with the torch-threads note) and
    runs through training.cli (which sets the threads)."""
    import importlib

    monkeypatch.setenv("COLUMNS", "2000")
    module = importlib.import_module(ENTRY_POINTS[prog])
    argv = ["run", "--help"] if prog == "consensus-benchmark" else ["--help"]
    with pytest.raises(SystemExit) as info:
        module.main(argv)
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "torch threads: $CONSENSUS_ENV_TORCH_THREADS or $OMP_NUM_THREADS" in out, prog
    assert "cli.main(" in Path(module.__file__).read_text() or "cli.run(" in Path(module.__file__).read_text()


def test_torch_threads_default_and_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    from training import threads

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv(threads.THREADS_ENV, raising=False)
    for cores, expected in ((1, 1), (2, 1), (3, 3), (4, 4), (64, 4)):
        monkeypatch.setattr(threads.os, "cpu_count", lambda c=cores: c)
        assert threads.torch_threads() == expected, cores
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    assert threads.torch_threads() == 5
    monkeypatch.setenv(threads.THREADS_ENV, "7")  # ours first
    assert threads.torch_threads() == 7
    for bad in ("0", "two", "-1", "1.5"):
        monkeypatch.setenv(threads.THREADS_ENV, bad)
        with pytest.raises(threads.InvalidParameterError, match=threads.THREADS_ENV):
            threads.torch_threads()


@pytest.mark.parametrize("preimport", [False, True])
def test_commands_set_torch_threads_once_and_import_torch_only_when_used(preimport: bool) -> None:
    """cli.run gives torch the thread count whether torch is imported before the command or only
    inside it, and does not import torch itself."""
    pytest.importorskip("torch")
    code = ("import sys\n" + ("import torch\n" if preimport else "") +
            "from training import cli\n"
            "def body():\n"
            f"    assert ('torch' in sys.modules) == {preimport}\n"
            "    import torch\n"
            "    print(torch.get_num_threads())\n"
            "sys.exit(cli.run('prog', body))\n")
    env = {k: v for k, v in __import__("os").environ.items() if k != "OMP_NUM_THREADS"}
    env.update(PYTHONPATH=str(ROOT), CONSENSUS_ENV_TORCH_THREADS="3")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "3"
    env["CONSENSUS_ENV_TORCH_THREADS"] = "nope"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2 and proc.stderr.strip() == (
        "prog: error: CONSENSUS_ENV_TORCH_THREADS: must be an integer >= 1 (torch threads), got 'nope'")
