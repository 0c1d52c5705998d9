"""consensus-train end to end: train -> checkpoint -> resume -> report -> consensus-eval, SIGKILL
and resume, atomic checkpoints, argument parsing.

Expected timestep totals are computed here from the rollout size (``n_steps * num_envs *
n_agents``), independently of the trainer: PPO stops at the first rollout boundary at or past
the requested total.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from training import checkpoint as ck
from training.evaluation import evaluate
from training.tasks import TASKS, get_task
from training.train import TrainArgs, command_line, main, parse_args

N_AGENTS = 3
FAST = ["--scenario", "paper-a", "--set", "alpha=None", "--set", "beta=None", "--set", "x0=None",
        "--dt", "0.05", "--max-cycles", "40", "--num-envs", "4", "--n-steps", "32", "--net-arch", "16",
        "--n-epochs", "2", "--no-progress-bar"]
ROLLOUT = 32 * 4 * N_AGENTS  # 384 timesteps per PPO rollout


def _expected_total(requested: int, rollout: int = ROLLOUT) -> int:
    return math.ceil(requested / rollout) * rollout


def _eval_json(command: str, tmp: Path) -> dict[str, Any]:
    argv = shlex.split(command)
    assert argv[0] == "consensus-eval"
    out = tmp / f"eval-{abs(hash(command))}.json"
    assert evaluate.main([*argv[1:], "--json", str(out), "--no-progress"]) == 0
    return dict(json.loads(out.read_text()))


def test_ppo_end_to_end_train_checkpoint_resume_report_eval(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # phase 1: 3 rollouts, checkpoints every rollout (keep 2), no report yet
    rc = main([*FAST, "--out", str(out), "--timesteps", str(3 * ROLLOUT), "--checkpoint-every", str(ROLLOUT),
               "--eval-every", str(2 * ROLLOUT), "--eval-seeds", "2", "--no-report"])
    assert rc == 0
    names = [p.name for p in ck.list_checkpoints(out)]
    assert names == [f"ckpt_{2 * ROLLOUT:012d}", f"ckpt_{3 * ROLLOUT:012d}"]
    assert not (out / "report.json").exists()
    # TensorBoard logs, including the evaluation of learned vs adaptive
    events = list((out / "tb").rglob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].parent.name == "run_1"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"eval/final_error_learned", "eval/final_error_adaptive", "train/value_loss"} <= tags

    # phase 2: resume to a total that is not a multiple of the rollout, and write the report
    requested = 5 * ROLLOUT + 100
    rc = main(["--resume", str(out), "--timesteps", str(requested), "--report", "--report-seeds", "3"])
    assert rc == 0
    summary = json.loads((out / "train.json").read_text())
    assert summary["resumed_from"] == f"ckpt_{3 * ROLLOUT:012d}"
    assert summary["timesteps"] == _expected_total(requested) == 6 * ROLLOUT
    assert summary["agent_steps"] == 6 * ROLLOUT and summary["env_steps"] == 2 * ROLLOUT
    # the resumed run continued the same TensorBoard run directory
    assert sorted(p.name for p in (out / "tb").iterdir()) == ["run_1"]
    from stable_baselines3 import PPO

    assert PPO.load(out / "final" / "model.zip").num_timesteps == 6 * ROLLOUT

    # the report: learned vs adaptive, oracle, zero on both splits, paired seeds
    report = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    assert [s["name"] for s in report["splits"]] == ["train", "heldout"]
    spec = f"sb3:{out / 'policy'}"
    for split in report["splits"]:
        assert {e["policy"] for e in split["summary"]} == {spec, "adaptive", "oracle", "zero"}
        assert split["comparison"], "learned vs adaptive verdicts"
        assert split["command"] in md
        # the report's numbers are a fresh consensus-eval of the same model and seeds
        fresh = _eval_json(split["command"], tmp_path)
        assert len(fresh["results"]) == len(split["results"]) == 4 * 3 * len(split["scenarios"])
        for a, b in zip(fresh["results"], split["results"], strict=True):
            assert (a["scenario"], a["policy"], a["seed"]) == (b["scenario"], b["policy"], b["seed"])
            for key, value in a["metrics"].items():
                if isinstance(value, float):
                    assert b["metrics"][key] == pytest.approx(value, rel=1e-12, abs=1e-300)
                else:
                    assert b["metrics"][key] == value
        assert fresh["summary"] == split["summary"]
    held = report["splits"][1]
    assert "n_agents=6" in held["set"]  # default held-out: twice the agents, wider ranges
    # the verdict words follow the paired differences
    for c in report["splits"][0]["comparison"]:
        lo, hi = c["ci95"]
        assert lo <= c["mean_diff"] <= hi
        if hi < 0 and c["sign_test_p"] >= 0.05:
            assert c["verdict"] == "better"
        if lo > 0 and c["sign_test_p"] >= 0.05:
            assert c["verdict"] == "worse"

    # consensus-eval --policy sb3:OUT (the run directory) works out of the box
    res = _eval_json(f"consensus-eval --scenario paper-a --policy sb3:{out} --seeds 2 --horizon 1.0 "
                     f"--dt 0.05", tmp_path)
    assert len(res["results"]) == 2


def test_sigkill_then_resume(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "training.train", *FAST, "--out", str(out), "--timesteps", "10000000",
           "--checkpoint-every", str(ROLLOUT), "--eval-every", "-1", "--no-report", "--no-tensorboard"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        deadline = time.monotonic() + 90
        while len(ck.list_checkpoints(out)) < 2:
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "no checkpoint appeared"
            time.sleep(0.05)
        time.sleep(0.3)  # land somewhere in training (possibly inside the next checkpoint write)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    latest = ck.latest_checkpoint(out)
    assert latest is not None
    done = ck.read_meta(latest)["timesteps"]  # type: ignore[index]
    assert done % ROLLOUT == 0 and done >= 2 * ROLLOUT
    # every visible checkpoint is complete and loadable (no truncated zip)
    from stable_baselines3 import PPO

    for p in ck.list_checkpoints(out):
        assert PPO.load(p / ck.MODEL_FILE).num_timesteps == ck.read_meta(p)["timesteps"]  # type: ignore[index]
    # resume for two more rollouts
    target = done + 2 * ROLLOUT
    rc = main(["--resume", str(out), "--timesteps", str(target)])
    assert rc == 0
    summary = json.loads((out / "train.json").read_text())
    assert summary["resumed_from"] == latest.name
    assert summary["timesteps"] == target
    assert ck.latest_checkpoint(out).name == f"ckpt_{target:012d}"  # type: ignore[union-attr]
    assert not list((out / "checkpoints").glob(".tmp-*"))  # leftovers of the kill were swept


class _Model:
    """A stand-in with SB3's ``save``; ``fail`` raises half-way through (a crash mid-write)."""

    def __init__(self, fail: bool = False) -> None:
        self.fail = fail

    def save(self, path: Path) -> None:
        Path(path).write_bytes(b"PK-partial")
        if self.fail:
            raise OSError("disk full")


def test_checkpoint_is_atomic(tmp_path: Path) -> None:
    ck.save_checkpoint(tmp_path, model=_Model(), vec_normalize=None, args={"a": 1}, timesteps=10)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(tmp_path, model=_Model(fail=True), vec_normalize=None, args={}, timesteps=20)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == [f"ckpt_{10:012d}"]
    # what a SIGKILL mid-write leaves: a temporary directory, and a directory without meta.json
    root = ck.checkpoint_root(tmp_path)
    (root / ".tmp-abc").mkdir()
    (root / ".tmp-abc" / "model.zip").write_bytes(b"half")
    (root / f"ckpt_{30:012d}").mkdir()
    (root / f"ckpt_{30:012d}" / "model.zip").write_bytes(b"half")
    assert ck.latest_checkpoint(tmp_path).name == f"ckpt_{10:012d}"  # type: ignore[union-attr]
    # a meta.json that disagrees with the directory name is not trusted either
    (root / f"ckpt_{30:012d}" / "args.json").write_text("{}")
    (root / f"ckpt_{30:012d}" / "meta.json").write_text(json.dumps({"timesteps": 31}))
    assert ck.latest_checkpoint(tmp_path).name == f"ckpt_{10:012d}"  # type: ignore[union-attr]
    ck.save_checkpoint(tmp_path, model=_Model(), vec_normalize=None, args={}, timesteps=40, keep=1)
    assert not (root / ".tmp-abc").exists()
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == [f"ckpt_{40:012d}"]
    meta = json.loads((root / f"ckpt_{40:012d}" / "meta.json").read_text())
    assert meta["timesteps"] == 40


def test_rng_state_roundtrip() -> None:
    import random

    import torch

    state = ck.rng_state()
    a = (random.random(), np.random.rand(), torch.rand(1).item())  # noqa: NPY002
    ck.set_rng_state(state)
    b = (random.random(), np.random.rand(), torch.rand(1).item())  # noqa: NPY002
    assert a == b


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_off_policy_resume_keeps_replay_buffer(tmp_path: Path, algo: str) -> None:
    out = tmp_path / algo
    base = [*FAST, "--algo", algo, "--out", str(out), "--eval-every", "-1", "--no-report", "--no-tensorboard",
            "--batch-size", "32", "--buffer-size", "5000"]
    assert main([*base, "--timesteps", "240", "--checkpoint-every", "120"]) == 0
    latest = ck.latest_checkpoint(out)
    assert latest is not None and (latest / ck.REPLAY_FILE).is_file()
    assert main(["--resume", str(out), "--timesteps", "360"]) == 0
    from stable_baselines3 import SAC, TD3

    cls: Any = {"sac": SAC, "td3": TD3}[algo]
    model = cls.load(out / "final" / "model.zip")
    assert model.num_timesteps == 360  # 12 rows per step, 30 steps


def test_centralized_and_recurrent_train_and_report(tmp_path: Path) -> None:
    for extra in (["--centralized", "--history", "2"], ["--algo", "recurrent-ppo", "--prev-action"]):
        out = tmp_path / extra[1]
        rc = main([*FAST, *extra, "--out", str(out), "--timesteps", "256", "--n-steps", "16", "--eval-every",
                   "-1", "--report-seeds", "2", "--no-tensorboard", "--heldout-scenario", "paper-b"])
        assert rc == 0
        report = json.loads((out / "report.json").read_text())
        assert {e["policy"] for e in report["splits"][1]["summary"]} == {f"sb3:{out / 'policy'}", "adaptive",
                                                                          "oracle", "zero"}


def test_heldout_with_larger_degree_is_reported_not_fatal(tmp_path: Path) -> None:
    out = tmp_path / "star"
    rc = main([*FAST, "--out", str(out), "--timesteps", "100", "--eval-every", "-1", "--report-seeds", "2",
               "--no-tensorboard", "--heldout-scenario", "constant", "--heldout-set", "graph=star",
               "--heldout-set", "n_agents=5"])
    assert rc == 0
    held = json.loads((out / "report.json").read_text())["splits"][1]
    assert "maximum degree 4" in held["learned_error"]
    assert {e["policy"] for e in held["summary"]} == {"adaptive", "oracle", "zero"}
    assert "cannot act here" in (out / "report.md").read_text()


def test_max_degree_padding_lets_a_model_transfer(tmp_path: Path) -> None:
    out = tmp_path / "pad"
    rc = main([*FAST, "--out", str(out), "--timesteps", "100", "--eval-every", "-1", "--report-seeds", "2",
               "--no-tensorboard", "--max-degree", "4", "--heldout-scenario", "constant", "--heldout-set",
               "graph=star", "--heldout-set", "n_agents=5"])
    assert rc == 0
    held = json.loads((out / "report.json").read_text())["splits"][1]
    assert "learned_error" not in held and len(held["comparison"]) == 2


# ---------------------------------------------------------------------------- parsing
def test_parse_defaults_tasks_and_roundtrip() -> None:
    args = parse_args([])
    assert args == TrainArgs()
    task = parse_args(["--task", "paper-random", "--timesteps", "1000", "--set", "u_max=5.0"])
    assert task.timesteps == 1000 and task.dt == 0.01 and task.max_cycles == 2000
    assert task.set[-1] == "u_max=5.0" and "alpha=None" in task.set  # appended to the task's overrides
    assert task.heldout_scenario == ["paper-a", "paper-b", "paper-c", "paper-d"]
    for t in TASKS.values():
        a = parse_args(list(t.argv))
        assert parse_args(shlex.split(command_line(a))[1:]) == dataclasses.replace(a, task="")
        assert t.command.startswith("consensus-train --algo")
    with pytest.raises(Exception, match="unknown name"):
        get_task("nope")


@pytest.mark.parametrize("argv, word", [
    (["--algo", "dqn"], "--algo"),
    (["--timesteps", "0"], "--timesteps"),
    (["--gamma", "1.5"], "--gamma"),
    (["--net-arch", "a,b"], "--net-arch"),
    (["--framework", "jax"], "--framework"),
    (["--resume", "/nonexistent/run"], "--resume"),
    (["--task", "nope"], "task"),
    (["--scenario", "nope", "--timesteps", "10"], "scenario"),
    (["--set", "warp=9", "--timesteps", "10"], "warp"),
])
def test_bad_arguments_exit_2_with_one_line(argv: list[str], word: str, capsys: pytest.CaptureFixture[str],
                                            tmp_path: Path) -> None:
    assert main([*argv, "--out", str(tmp_path / "x"), "--no-progress-bar"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("consensus-train: error:") and word in err and "\n" not in err
    assert not (tmp_path / "x" / "args.json").exists()  # nothing written for a run that never started


def test_help_lists_every_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for f in dataclasses.fields(TrainArgs):
        assert "--" + f.name.replace("_", "-") in text
