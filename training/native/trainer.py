"""``train``: the native PPO learner on a benchmark task (or any env keywords), start to saved policy.

The env: ``config.num_envs`` rows of one :class:`~consensus_env.envs.batched.BatchedConsensusEnv`
(``agent_rows``) on the task's learner interface, or with ``config.residual`` on its controller
interface under :class:`~consensus_env.wrappers.residual.ResidualEnv` (the base controller
``adaptive-tuned`` of :mod:`baselines.tuned`). Row ``b`` of training seed ``s`` draws its episode
stream from instance seed ``train_seed_base(task, s) + b``
(:meth:`consensus_env.benchmark.Task.train_seed_base`;
without a task, ``train_seeds[0] + 1000 s + b``), inside the train range.

Iterations of collection + update (:class:`~training.native.learner.PPOLearner`) run until
``agent_steps`` agent-steps (``num_envs * n * rollout_steps`` per iteration, the last iteration
whole). ``evaluate(policy)`` (a :class:`~consensus_env.policies.SavedPolicy` of the current actor)
runs at the first iteration end at or past each of ``curve_points`` (before training for a point
0); the summary's ``"curve"`` lists ``(agent_steps, wall_s, cpu_s, value)``, ``wall_s`` the
training time so far (evaluations excluded; their time is ``"eval_s"``) and ``cpu_s`` the
process's CPU time in it (the figure to compare on a shared machine). With ``target``, training stops at
the first evaluation whose value reaches it. At the end the policy is saved to ``out``
(:func:`~consensus_env.policies.save_policy`). The same seed, machine and thread count give the
same weights, bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import SavedPolicy, save_policy
from consensus_env.wrappers.residual import ResidualEnv
from training.native.config import MAX_ROWS, PPOConfig
from training.native.envs import LearnerEnv
from training.native.learner import PPOLearner
from training.native.policy import RESIDUAL_BASE, algo_name, export_policy

#: Instance seeds of a run without a task: ``[start, stop)``.
DEFAULT_TRAIN_SEEDS = (0, 1_000_000)
WHERE = "training.native.train"


def row_seed_base(task: Task | None, seed: int, rows: int, train_seeds: tuple[int, int] | None) -> int:
    """The instance seed of row 0 (module docstring); refuses a seed whose rows leave the range."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidParameterError(f"seed: must be an int >= 0, got {seed!r}")
    if task is not None and train_seeds is None:
        base = task.train_seed_base(seed, rows)
        stop = task.train_seeds[1]
    else:
        start, stop = DEFAULT_TRAIN_SEEDS if train_seeds is None else (int(train_seeds[0]),
                                                                       int(train_seeds[1]))
        base = start + MAX_ROWS * seed
    if base + rows > stop:
        raise InvalidParameterError(f"seed: rows {base}..{base + rows - 1} of seed {seed} leave the train "
                                    f"seeds (stop {stop}); use a smaller seed")
    return base


def make_env(source: Task | dict[str, Any], config: PPOConfig) -> Any:
    """The env the learner steps (module docstring), its rows not yet seeded."""
    if isinstance(source, Task):
        if config.residual:
            if not source.time_feature:
                raise InvalidParameterError(f"residual: {source.id} has no time feature; the residual "
                                            "interface needs t / T")
            engine = BatchedConsensusEnv(batch_size=config.num_envs, agent_rows=True, where=WHERE,
                                         **source.make_env_kwargs("controller"))
            base = baseline_factory(RESIDUAL_BASE, source)
            assert base is not None  # (adaptive-tuned is a controller)
            return ResidualEnv(engine, base(engine), bound=config.residual_bound,
                               action_gain=source.action_gain, prev_action=source.prev_action,
                               time_feature=source.time_feature, base_name=RESIDUAL_BASE)
        kwargs = source.make_env_kwargs("learner")
    else:
        if config.residual:
            raise InvalidParameterError("residual: needs a benchmark Task (the base controller is its "
                                        "adaptive-tuned), got env keywords")
        kwargs = dict(source)
    return LearnerEnv(BatchedConsensusEnv(batch_size=config.num_envs, agent_rows=True, where=WHERE, **kwargs))


def _points(curve_points: Sequence[int]) -> list[int]:
    pts = sorted({int(p) for p in curve_points})
    if pts and pts[0] < 0:
        raise InvalidParameterError(f"curve_points: must be agent-step counts >= 0, got {pts[0]}")
    return pts


def train_policy(source: Task | dict[str, Any], config: PPOConfig | None = None, *, seed: int,
                 agent_steps: int, train_seeds: tuple[int, int] | None = None,
                 curve_points: Sequence[int] = (),
                 evaluate: Callable[[SavedPolicy], float] | None = None, target: float | None = None,
                 threads: int = 1) -> tuple[SavedPolicy, dict[str, Any]]:
    """:func:`train` without saving: ``(final policy, summary)``."""
    config = (config or PPOConfig()).validate()
    task = source if isinstance(source, Task) else None
    if isinstance(agent_steps, bool) or not isinstance(agent_steps, int) or agent_steps < 1:
        raise InvalidParameterError(f"agent_steps: must be an int >= 1, got {agent_steps!r}")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise InvalidParameterError(f"threads: must be an int >= 1, got {threads!r}")
    points = _points(curve_points)
    if points and evaluate is None:
        raise InvalidParameterError("curve_points: need evaluate(policy) -> float to score them")
    env = make_env(source, config)
    base = row_seed_base(task, seed, env.batch_size, train_seeds)
    env.engine.seed_rows(range(env.batch_size), list(range(base, base + env.batch_size)))
    kwargs = None if task is not None else dict(source)  # type: ignore[arg-type]
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        learner = PPOLearner(config, env, seed)
        per_iteration = env.rows * config.rollout_steps
        iterations = -(-agent_steps // per_iteration)
        curve: list[dict[str, float]] = []
        done, wall, cpu, eval_s, stats = 0, 0.0, 0.0, 0.0, {}

        def snapshot() -> SavedPolicy:
            return export_policy(learner, task=task, env_kwargs=kwargs, seed=seed, agent_steps=done)

        def score_due() -> bool:
            nonlocal eval_s
            if not points or points[0] > done or evaluate is None:
                return False
            while points and points[0] <= done:
                points.pop(0)
            t0 = time.perf_counter()
            value = float(evaluate(snapshot()))
            eval_s += time.perf_counter() - t0
            curve.append({"agent_steps": done, "wall_s": wall, "cpu_s": cpu, "value": value})
            return target is not None and value >= target

        stop = score_due()
        k = 0
        while k < iterations and not stop:
            t0, c0 = time.perf_counter(), time.process_time()
            lr = config.lr * (1.0 - k / iterations) if config.lr_anneal else config.lr
            stats = learner.update(learner.collect(), lr)
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            done += per_iteration
            k += 1
            stop = score_due()
        policy = snapshot()
    finally:
        torch.set_num_threads(previous_threads)
    summary = {"task": None if task is None else task.id, "framework": "native", "algo": algo_name(config),
               "interface": policy.spec.interface, "seed": seed, "agent_steps": done, "iterations": k,
               "wall_s": wall, "agent_steps_per_s": done / wall if wall > 0 else float("nan"),
               "cpu_s": cpu, "eval_s": eval_s,
               "num_envs": env.batch_size, "rows": env.rows, "row_seed_base": base, "threads": threads,
               "config": config.to_dict(), "curve": curve, "stats": stats}
    return policy, summary


def train(source: Task | dict[str, Any], config: PPOConfig | None = None, *, seed: int, agent_steps: int,
          train_seeds: tuple[int, int] | None = None, curve_points: Sequence[int] = (),
          evaluate: Callable[[SavedPolicy], float] | None = None, target: float | None = None,
          out: str | Path | None = None, threads: int = 1) -> dict[str, Any]:
    """Train the native PPO learner (module docstring); returns the summary (``"policy"``: the
    saved policy's folder, or ``None`` without ``out``).

    Args:
        source: a benchmark :class:`Task`, or env keywords (:class:`BatchedConsensusEnv`'s).
        config: the hyperparameters (default :class:`PPOConfig`).
        seed: the training seed (weights, noise, minibatches, the rows' instance seeds).
        agent_steps: the budget (rounded up to whole iterations).
        train_seeds: the instance-seed range ``[start, stop)`` of a run without a task (default
            ``(0, 1_000_000)``); with a task, its own train range when ``None``.
        curve_points, evaluate, target: the learning curve (module docstring).
        out: the folder the final policy is saved to.
        threads: torch intra-op threads during the run.
    """
    policy, summary = train_policy(source, config, seed=seed, agent_steps=agent_steps,
                                   train_seeds=train_seeds, curve_points=curve_points, evaluate=evaluate,
                                   target=target, threads=threads)
    summary["policy"] = None if out is None else str(save_policy(out, policy.spec, policy.weights))
    return summary
