"""Training and evaluation on a benchmark task (:mod:`consensus_env.benchmark`).

* :func:`train_on_task`: an SB3 learner (``ppo``, ``recurrent-ppo``, ``sac``) with parameter
  sharing (:class:`~consensus_env.wrappers.SharedPolicyVecEnv`) on the task's env (its
  scale-free observations, actions and ``"log_error"`` reward, no VecNormalize), its budget and
  its training seeds: environment ``b`` of training seed ``s`` starts its episode stream at
  instance seed ``train_start + 1000 s + b``. Writes the saved policy ``OUT/policy``
  (``consensus-eval --task T --policy sb3:OUT``), the SB3 bundle ``OUT/final`` (trusted: for
  fine-tuning and export) and ``OUT/train.json``.
* :func:`evaluate_on_task`: any policies (the baselines of :mod:`baselines.tuned`, and saved
  policies ``policy:PATH``, ``sb3:PATH``, ``benchmarl:PATH``, ``rllib:PATH`` bound to the task:
  another task, definition hash or observation spec is refused) on a task's test (or validation)
  seeds, paired, with the normalised score
  ``S`` and, optionally, the symmetry split.

Learner settings (:data:`LEARNERS`): SB3's defaults, except where the benchmark's env needs
otherwise. All: about 40 agent rows (``num_envs = max(1, 40 // n)`` environments). PPO and
RecurrentPPO: ``n_steps = 128`` steps per row per rollout and an initial action noise of std
``exp(-1.5) = 0.22`` (SB3's ``1.0`` makes the action a random bang-bang input of ``10 s_i``
that swamps the consensus error the reward measures); PPO minibatches of 256. RecurrentPPO:
an LSTM of 64 units and one minibatch per epoch (sb3-contrib steps the LSTM through each
padded minibatch one time step at a time, so the number of minibatches sets its cost: with
SB3's minibatches it trains at about 50 agent-steps/s here). SAC: a replay buffer of 200k
transitions, 2000 random steps first, one gradient step per env step (of ~40 transitions).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.benchmark import (
    SYMMETRY_CASES,
    EpisodeScores,
    Task,
    get_task,
    normalised_score,
    run_episodes,
)
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import save_policy
from training.args import build_parser, option
from training.evaluation.stats import t_interval
from training.export import from_sb3
from training.files import write_json
from training.policies import resolve
from training.sb3_policy import ObsLayout, algo_class, save_bundle

LEARNER_ALGOS: tuple[str, ...] = ("ppo", "recurrent-ppo", "sac")
#: Agent rows of the training env (``num_envs = max(1, ROWS // n)`` environments).
ROWS = 40
#: The learners' settings (keyword arguments of the SB3 / sb3-contrib class).
LEARNERS: dict[str, dict[str, Any]] = {
    "ppo": {"policy": "MlpPolicy", "n_steps": 128, "batch_size": 256,
            "policy_kwargs": {"log_std_init": -1.5}},
    "recurrent-ppo": {"policy": "MlpLstmPolicy", "n_steps": 128, "batch_size": ROWS * 128,
                      "policy_kwargs": {"log_std_init": -1.5, "lstm_hidden_size": 64}},
    "sac": {"policy": "MlpPolicy", "buffer_size": 200_000, "learning_starts": 2_000},
}
REFERENCE = "adaptive-tuned"
FLOOR = "zero"


def num_envs(task: Task) -> int:
    """Environments of the training env: about :data:`ROWS` agent rows."""
    return max(1, ROWS // task.n_agents)


def train_seed_base(task: Task, seed: int) -> int:
    """:meth:`Task.train_seed_base` of ``seed`` for this module's SB3 env."""
    return task.train_seed_base(seed, num_envs(task))


def make_learner(algo: str, venv: Any, seed: int, tensorboard_log: str | None = None) -> Any:
    """A fresh SB3 model of ``algo`` with the :data:`LEARNERS` settings."""
    if algo not in LEARNERS:
        raise InvalidParameterError(f"--algo: must be one of {list(LEARNERS)}, got {algo!r}")
    kw = dict(LEARNERS[algo])
    policy = kw.pop("policy")
    return algo_class(algo)(policy, venv, seed=seed, device="cpu", verbose=0, tensorboard_log=tensorboard_log,
                            **kw)


def train_on_task(task: Task, algo: str, seed: int, out: str | Path, *, budget: int | None = None,
                  progress_bar: bool = False, threads: int = 1) -> dict[str, Any]:
    """Train ``algo`` on ``task`` (module docstring); returns the summary written to ``OUT/train.json``."""
    import torch

    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    steps = task.budget if budget is None else int(budget)
    if steps < 1:
        raise InvalidParameterError(f"budget: must be >= 1 agent-steps, got {steps}")
    if threads:
        torch.set_num_threads(threads)
    out = Path(out)
    venv = SharedPolicyVecEnv(num_envs=num_envs(task), **task.make_env_kwargs("learner"))
    venv.seed(train_seed_base(task, seed))
    model = make_learner(algo, venv, seed)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=progress_bar)
    wall = time.perf_counter() - t0
    builder = venv.observation_builder
    layout = ObsLayout(max_degree=builder.max_degree, prev_action=builder.prev_action,
                       time_feature=builder.time_feature, n_agents=task.n_agents)
    done = int(model.num_timesteps)
    save_bundle(out / "final", model=model, algo=algo, layout=layout, normalizer=None,
                info={"task": task.id, "definition_hash": task.definition_hash(), "dt": task.dt,
                      "max_cycles": task.max_cycles, "timesteps": done, "seed": seed})
    save_policy(out / "policy", *from_sb3(model, observation=layout.observation(
        scale_free=True, action_gain=task.action_gain), task=task, origin={"seed": seed}))
    venv.close()
    summary = {"task": task.id, "algo": algo, "seed": seed, "agent_steps": done, "wall_s": wall,
               "agent_steps_per_s": done / wall if wall > 0 else float("nan"),
               "settings": LEARNERS[algo], "num_envs": num_envs(task)}
    write_json(out / "train.json", summary)
    return summary


# ---------------------------------------------------------------------------- evaluation
def policy_factory(spec: str, task: Task) -> tuple[Callable[[Any], Any] | None, str]:
    """``(factory, interface)`` of a policy spec on ``task`` (:func:`training.policies.resolve`)."""
    entry = resolve(spec, task=task)
    return entry.factory, entry.interface


def score_policy(task: Task, spec: str, seeds: Sequence[int], symmetry: str | None = None) -> EpisodeScores:
    """The episodes of one policy on ``seeds`` (with a fixed ``symmetry`` transform if given)."""
    factory, interface = policy_factory(spec, task)
    return run_episodes(task.make_env_kwargs(interface, symmetry=symmetry), factory, seeds)


@dataclass
class TaskEvaluation:
    """Scores of several policies on one task's seeds. ``scores[policy]``; ``symmetry[policy][case]``
    (with the split); ``j_zero`` and ``j_tuned`` the references of ``S``."""

    task: Task
    split: str
    seeds: list[int]
    scores: dict[str, EpisodeScores]
    j_zero: float
    j_tuned: float
    symmetry: dict[str, dict[str, EpisodeScores]]

    def score(self, policy: str) -> float:
        """``S`` of ``policy`` (from its mean ``J``)."""
        return float(normalised_score(np.mean(self.scores[policy].primary), self.j_zero, self.j_tuned))

    def rows(self) -> list[dict[str, Any]]:
        """One summary row per policy: mean and 95% t half-width of ``J``, ``S``, the secondary ones."""
        out = []
        for policy, s in self.scores.items():
            j, half = t_interval(s.primary.tolist())
            row = {"policy": policy, "J": j, "J_ci95": half, "S": self.score(policy),
                   "final_error": float(np.median(s.final_error)), "ise": float(np.mean(s.ise)),
                   "diverged": int(s.diverged.sum()), "n": len(s.seeds)}
            if policy in self.symmetry:
                base = float(np.mean(self.symmetry[policy]["nominal"].primary))
                row["symmetry_dJ"] = {case: float(np.mean(v.primary)) - base
                                      for case, v in self.symmetry[policy].items() if case != "nominal"}
            out.append(row)
        return out

    def to_json(self) -> dict[str, Any]:
        return {"task": self.task.id, "definition_hash": self.task.definition_hash(), "split": self.split,
                "seeds": [self.seeds[0], self.seeds[-1] + 1], "J_zero": self.j_zero, "J_tuned": self.j_tuned,
                "summary": self.rows(),
                "episodes": {p: s.as_dict() for p, s in self.scores.items()},
                "symmetry_J": {p: {c: float(np.mean(v.primary)) for c, v in cases.items()}
                               for p, cases in self.symmetry.items()}}


def evaluate_on_task(task: Task, policies: Sequence[str], *, split: str = "test", count: int | None = None,
                     symmetry: bool = False) -> TaskEvaluation:
    """Every policy on the same seeds of ``split``; ``zero`` and ``adaptive-tuned`` always run (the
    references of ``S``); with ``symmetry`` each policy also runs the :data:`SYMMETRY_CASES`."""
    for spec in policies:
        policy_factory(spec, task)  # unknown names fail before anything runs
    seeds = task.seeds(split, count)
    scores: dict[str, EpisodeScores] = {}
    for spec in dict.fromkeys([FLOOR, REFERENCE, *policies]):
        scores[spec] = score_policy(task, spec, seeds)
    j_zero, j_tuned = float(np.mean(scores[FLOOR].primary)), float(np.mean(scores[REFERENCE].primary))
    sym: dict[str, dict[str, EpisodeScores]] = {}
    if symmetry:
        for spec in policies:
            sym[spec] = {case: score_policy(task, spec, seeds, case) for case in SYMMETRY_CASES}
    requested = {p: scores[p] for p in dict.fromkeys(policies)} if policies else scores
    return TaskEvaluation(task=task, split=split, seeds=seeds, scores=requested, j_zero=j_zero,
                          j_tuned=j_tuned, symmetry=sym)


def format_evaluation(ev: TaskEvaluation) -> str:
    """The table ``consensus-eval --task`` prints."""
    head = ["policy", "J (primary)", "S", "final_error/s0 (median)", "ISE/s0^2", "diverged"]
    rows = []
    summary = ev.rows()
    sym_cases = [c for c in SYMMETRY_CASES if c != "nominal"]
    with_sym = any("symmetry_dJ" in r for r in summary)
    if with_sym:
        head += [f"dJ {c}" for c in sym_cases]
    for r in summary:
        j = f"{r['J']:.3f}" + ("" if r["J_ci95"] is None else f" ± {r['J_ci95']:.3f}")
        cells = [r["policy"], j, f"{r['S']:.3f}", f"{r['final_error']:.3g}", f"{r['ise']:.3g}",
                 f"{r['diverged']}/{r['n']}"]
        if with_sym:
            cells += [f"{r['symmetry_dJ'][c]:+.3f}" if "symmetry_dJ" in r else "-" for c in sym_cases]
        rows.append(cells)
    widths = [max(len(x[i]) for x in [head, *rows]) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)).rstrip() for x in [head, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join([
        f"{ev.task.id} ({ev.task.summary}); {len(ev.seeds)} {ev.split} seeds "
        f"{ev.seeds[0]}..{ev.seeds[-1]}", *lines,
        f"J: mean over the K={ev.task.max_cycles} steps of log10(1e-4 + min(RMS_i|x_i - mean(x0)|/s0, 1e3)), "
        "mean ± 95% t half-width over seeds (lower is better)",
        f"S = (J_zero - J) / (J_zero - J_adaptive-tuned): 0 = zero input (J {ev.j_zero:.3f}), "
        f"1 = adaptive-tuned (J {ev.j_tuned:.3f}); the oracle is privileged (a reference)"])


# ---------------------------------------------------------------------------- CLI hooks
#: ``consensus-train --task <benchmark task>`` takes only these flags (the task fixes the rest).
TRAIN_TASK_FLAGS = ("--task", "--algo", "--seed", "--out", "--timesteps", "--progress-bar",
                    "--no-progress-bar")


def is_benchmark_task(name: str | None) -> bool:
    """Whether ``name`` is a benchmark task id (``consensus-benchmark list``)."""
    if not name:
        return False
    try:
        get_task(name)
    except InvalidParameterError:
        return False
    return True


@dataclass
class TaskTrainArgs:
    """``consensus-train --task <benchmark task>``: the task fixes the env, observations, reward, budget
    and training seeds."""

    task: str = option("a benchmark task id (consensus-benchmark list)", "")
    algo: str = option("learner", "ppo", choices=LEARNER_ALGOS)
    seed: int = option("training seed", 0)
    out: str = option("run folder (default runs/<task>-<algo>-s<seed>)", "")
    timesteps: int = option("agent-steps (0: the task's budget)", 0)
    progress_bar: bool = option("show a progress bar", True)


def train_task_cli(argv: Sequence[str]) -> int | None:
    """``consensus-train --task <benchmark task> [--algo A] [--seed S] [--out DIR] [--timesteps N]``:
    train with the task's env, budget and training seeds. Returns the exit status, or ``None`` when
    ``--task`` names no benchmark task (the other tasks of ``consensus-train`` handle it)."""
    probe = argparse.ArgumentParser(add_help=False)
    probe.add_argument("--task", default=None)
    known, _ = probe.parse_known_args(list(argv))
    if not is_benchmark_task(known.task):
        return None
    parser = build_parser(TaskTrainArgs, "consensus-train", (TaskTrainArgs.__doc__ or "").replace("``", ""))
    ns, extra = parser.parse_known_args(list(argv))
    args = TaskTrainArgs(**vars(ns))
    if extra:
        print(f"consensus-train: error: --task {known.task} fixes the env, observations, reward and budget; "
              f"only {', '.join(TRAIN_TASK_FLAGS)} apply, got {' '.join(extra)}", file=sys.stderr)
        return 2
    try:
        task = get_task(args.task)
        out = args.out or f"runs/{task.id}-{args.algo}-s{args.seed}"
        s = train_on_task(task, args.algo, args.seed, out, budget=args.timesteps or None,
                          progress_bar=args.progress_bar)
        ev = evaluate_on_task(task, [f"sb3:{out}"], split="validation")
    except InvalidParameterError as exc:
        print(f"consensus-train: error: {exc}", file=sys.stderr)
        return 2
    print(f"trained {s['agent_steps']} agent-steps on {task.id} in {s['wall_s']:.1f} s "
          f"({s['agent_steps_per_s']:.0f} agent-steps/s); run in {out}")
    print(format_evaluation(ev))
    return 0


def eval_task_cli(task_name: str, policies: Sequence[str], *, count: int | None, symmetry: bool,
                  json_path: str | None, out: Any) -> TaskEvaluation:
    """``consensus-eval --task NAME --policy ...``: the table on the task's test seeds."""
    ev = evaluate_on_task(get_task(task_name), policies, count=count, symmetry=symmetry)
    print(format_evaluation(ev), file=out)
    if json_path:
        write_json(json_path, ev.to_json())
    return ev
