"""The one table of learners: every trainer the benchmark, ``consensus-train --task`` and
``consensus-tune --algo`` run, by name.

=========================  =========  ===================================================================
learner                    framework  what it is
=========================  =========  ===================================================================
``native-ppo``             native     PPO on the batched engine, one MLP policy shared by the agents
                                      (:mod:`training.native`), the benchmark's main learner
``native-gru``             native     the same with a GRU policy (memory of the episode)
``native-residual``        native     the same acting on top of ``adaptive-tuned``:
                                      ``u = u_adaptive-tuned + bounded learned correction``
``ppo``                    sb3        stable-baselines3 PPO, parameter-shared (the v1 learner)
``recurrent-ppo``          sb3        sb3-contrib RecurrentPPO (LSTM)
``sac``                    sb3        stable-baselines3 SAC
``clone-adaptive-tuned``   clone      the native MLP policy class fitted by behaviour cloning to
                                      ``adaptive-tuned`` (:mod:`training.clone`): its interface ceiling
``clone-fixed-gain-tuned`` clone      the same for ``fixed-gain-tuned`` (DAgger: the expert is stateless)
=========================  =========  ===================================================================

Each learner trains with :meth:`Learner.train` on a :class:`Run` (the task, the budget, the training
seed, the learning-curve points and their scorer, the output folder) and saves its final policy in
the safe format (:mod:`consensus_env.policies`) at ``run.out / "policy"``. The native learners'
hyperparameters are package data, one JSON file per learner (``training/configs/<name>.json``:
per track the config :func:`consensus-tune --algo <name>` chose, with its search space and budget).

SB3 settings (:data:`SB3_SETTINGS`): SB3's defaults, except where the benchmark's env needs
otherwise. All: about 40 agent rows (``num_envs = max(1, 40 // n)`` environments). PPO and
RecurrentPPO: ``n_steps = 128`` steps per row per rollout and an initial action noise of std
``exp(-1.5) = 0.22`` (SB3's ``1.0`` makes the action a random bang-bang input of ``10 s_i``
that swamps the consensus error the reward measures); PPO minibatches of 256. RecurrentPPO:
an LSTM of 64 units and one minibatch per epoch (sb3-contrib steps the LSTM through each
padded minibatch one time step at a time, so the number of minibatches sets its cost). SAC: a
replay buffer of 200k transitions, 2000 random steps first, one gradient step per env step (of
~40 transitions).

Training seeds: environment (engine row) ``b`` of training seed ``s`` starts its episode stream at
instance seed ``train_start + 1000 s + b`` (:meth:`consensus_env.benchmark.Task.train_seed_base`), inside
the task's train range.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from consensus_env.benchmark import Task
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import SavedPolicy, env_observation_spec, save_policy
from training.export import from_sb3
from training.native.config import PPOConfig

#: Agent rows of the SB3 training env (``num_envs = max(1, SB3_ROWS // n)`` environments).
SB3_ROWS = 40
#: The SB3 learners' settings (keyword arguments of the SB3 / sb3-contrib class).
SB3_SETTINGS: dict[str, dict[str, Any]] = {
    "ppo": {"policy": "MlpPolicy", "n_steps": 128, "batch_size": 256,
            "policy_kwargs": {"log_std_init": -1.5}},
    "recurrent-ppo": {"policy": "MlpLstmPolicy", "n_steps": 128, "batch_size": SB3_ROWS * 128,
                      "policy_kwargs": {"log_std_init": -1.5, "lstm_hidden_size": 64}},
    "sac": {"policy": "MlpPolicy", "buffer_size": 200_000, "learning_starts": 2_000},
}
CONFIG_PACKAGE = "training.configs"

#: ``evaluate(policy) -> validation S`` at each learning-curve point.
Scorer = Callable[[Any], float]


@dataclass(frozen=True)
class Run:
    """What one training run is asked to do.

    Attributes:
        task: the benchmark task; seed: the training seed; out: the run folder (the policy goes
            to ``out / "policy"``).
        budget: agent-steps; track: the budget track's id (the native learners' config key).
        curve: agent-step counts at which ``evaluate`` scores the current policy.
        evaluate: the learning-curve scorer (validation ``S``), or ``None``.
        threads: torch intra-op threads.
        target: stop at the first curve point whose score reaches it (``None``: train the budget).
    """

    task: Task
    seed: int
    out: Path
    budget: int
    track: str = "sample-efficiency-v1"
    curve: Sequence[int] = ()
    evaluate: Scorer | None = None
    threads: int = 1
    target: float | None = None


@dataclass(frozen=True)
class Learner:
    """One learner of the table (module docstring)."""

    name: str
    framework: str
    summary: str
    trainer: Callable[[Learner, Run, dict[str, Any] | None], dict[str, Any]] = field(repr=False)

    def train(self, run: Run, config: dict[str, Any] | None = None) -> dict[str, Any]:
        """Train on ``run`` and save the policy to ``run.out / "policy"``; returns the summary
        (``agent_steps``, ``wall_s``, ``curve``: ``[{"agent_steps", "wall_s", "value"}, ...]``).
        ``config``: a native learner's hyperparameters instead of its shipped ones (the tuner's
        trials)."""
        return self.trainer(self, run, config)


# ---------------------------------------------------------------------------- native
def native_config(name: str, track: str) -> dict[str, Any]:
    """The shipped config of native learner ``name`` on ``track`` (``training/configs/<name>.json``)."""
    table = config_table(name)
    tracks = table.get("tracks", {})
    if track not in tracks:
        raise InvalidParameterError(f"track: {name} has no config for {track!r} "
                                    f"(training/configs/{name}.json has {sorted(tracks)})")
    config: dict[str, Any] = dict(tracks[track]["config"])
    return config


def config_table(name: str) -> dict[str, Any]:
    """The whole package-data file of a native learner (configs per track, search space, tuning)."""
    path = resources.files(CONFIG_PACKAGE).joinpath(f"{name}.json")
    try:
        table: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InvalidParameterError(f"learner: no readable config for {name!r} ({exc})") from None
    return table


def ppo_config(task: Task, values: dict[str, Any]) -> Any:
    """A :class:`training.native.PPOConfig` from config values, ``agent_rows`` (the agent rows per
    rollout) turned into ``num_envs = max(1, agent_rows // n)`` engine rows for the task's ``n``."""
    kw = dict(values)
    rows = kw.pop("agent_rows", None)
    if rows is not None:
        kw["num_envs"] = max(1, int(rows) // task.n_agents)
    return PPOConfig.from_dict(kw)


def _train_native(learner: Learner, run: Run, config: dict[str, Any] | None = None) -> dict[str, Any]:
    from training.native.trainer import train

    cfg = ppo_config(run.task, native_config(learner.name, run.track) if config is None else config)
    summary = train(run.task, cfg, seed=run.seed, agent_steps=run.budget, curve_points=list(run.curve),
                    evaluate=run.evaluate, target=run.target, out=run.out / "policy", threads=run.threads)
    summary["algo"] = learner.name
    return summary


# ---------------------------------------------------------------------------- sb3
def sb3_class(algo: str) -> Any:
    """The SB3 / sb3-contrib class of an SB3 learner."""
    if algo == "recurrent-ppo":
        from sb3_contrib import RecurrentPPO
        return RecurrentPPO
    import stable_baselines3

    classes = {"ppo": stable_baselines3.PPO, "sac": stable_baselines3.SAC, "td3": stable_baselines3.TD3}
    if algo not in classes:
        raise InvalidParameterError(f"algo: must be one of {[*classes, 'recurrent-ppo']}, got {algo!r}")
    return classes[algo]


def sb3_num_envs(task: Task) -> int:
    """Environments of the SB3 training env: about :data:`SB3_ROWS` agent rows."""
    return max(1, SB3_ROWS // task.n_agents)


def make_sb3_model(algo: str, venv: Any, seed: int, tensorboard_log: str | None = None) -> Any:
    """A fresh SB3 model of ``algo`` with the :data:`SB3_SETTINGS`."""
    if algo not in SB3_SETTINGS:
        raise InvalidParameterError(f"--algo: must be one of {list(SB3_SETTINGS)}, got {algo!r}")
    kw = dict(SB3_SETTINGS[algo])
    policy = kw.pop("policy")
    return sb3_class(algo)(policy, venv, seed=seed, device="cpu", verbose=0, tensorboard_log=tensorboard_log,
                           **kw)


def _train_sb3(learner: Learner, run: Run, config: dict[str, Any] | None = None) -> dict[str, Any]:
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    task = run.task
    torch.set_num_threads(run.threads)
    venv = SharedPolicyVecEnv(num_envs=sb3_num_envs(task), **task.make_env_kwargs("learner"))
    venv.seed(task.train_seed_base(run.seed, sb3_num_envs(task)))
    model = make_sb3_model(learner.name, venv, run.seed)
    points = sorted(int(p) for p in run.curve)
    curve: list[dict[str, float]] = []
    clock = {"train": 0.0, "cpu": 0.0, "eval": 0.0, "t0": 0.0, "c0": 0.0}

    observation = env_observation_spec(venv)

    def snapshot() -> SavedPolicy:
        spec, weights = from_sb3(model, observation=observation, task=task,
                                 origin={"algo": learner.name, "seed": run.seed,
                                         "agent_steps": int(model.num_timesteps)})
        return SavedPolicy(spec, weights)

    class Curve(BaseCallback):
        def _on_step(self) -> bool:
            if points and run.evaluate is not None and self.num_timesteps >= points[0]:
                while points and points[0] <= self.num_timesteps:
                    points.pop(0)
                t, c = time.perf_counter(), time.process_time()
                clock["train"] += t - clock["t0"]
                clock["cpu"] += c - clock["c0"]
                value = float(run.evaluate(snapshot()))
                clock["t0"], clock["c0"] = time.perf_counter(), time.process_time()
                clock["eval"] += clock["t0"] - t
                curve.append({"agent_steps": int(self.num_timesteps), "wall_s": clock["train"],
                              "cpu_s": clock["cpu"], "value": value})
                if run.target is not None and value >= run.target:
                    return False
            return True

    clock["t0"], clock["c0"] = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=run.budget, callback=Curve())
    clock["train"] += time.perf_counter() - clock["t0"]
    clock["cpu"] += time.process_time() - clock["c0"]
    final = snapshot()
    save_policy(run.out / "policy", final.spec, final.weights)
    done = int(model.num_timesteps)
    venv.close()
    return {"task": task.id, "framework": "sb3", "algo": learner.name, "seed": run.seed, "agent_steps": done,
            "wall_s": clock["train"], "cpu_s": clock["cpu"], "eval_s": clock["eval"],
            "agent_steps_per_s": done / clock["train"] if clock["train"] > 0 else float("nan"),
            "settings": SB3_SETTINGS[learner.name], "num_envs": sb3_num_envs(task), "curve": curve}


# ---------------------------------------------------------------------------- clone
def _train_clone(learner: Learner, run: Run, config: dict[str, Any] | None = None) -> dict[str, Any]:
    from training.clone import CloneConfig, clone

    native = native_config("native-ppo", "large-budget-v1")
    rounds = CloneConfig().rounds
    return clone(run.task, learner.name.removeprefix("clone-"), seed=run.seed,
                 seed_base=run.task.train_seed_base(run.seed, 200 * rounds), out=run.out / "policy",
                 hidden=tuple(native.get("hidden", (64, 64))),
                 activation=str(native.get("activation", "tanh")),
                 threads=run.threads)


LEARNERS: dict[str, Learner] = {le.name: le for le in (
    Learner("native-ppo", "native", "PPO on the batched engine, an MLP shared by the agents", _train_native),
    Learner("native-gru", "native", "native PPO with a GRU policy", _train_native),
    Learner("native-residual", "native", "native PPO on top of adaptive-tuned (residual)", _train_native),
    Learner("ppo", "sb3", "stable-baselines3 PPO, parameter-shared", _train_sb3),
    Learner("recurrent-ppo", "sb3", "sb3-contrib RecurrentPPO (LSTM)", _train_sb3),
    Learner("sac", "sb3", "stable-baselines3 SAC", _train_sb3),
    Learner("clone-adaptive-tuned", "clone", "the native MLP cloned from adaptive-tuned", _train_clone),
    Learner("clone-fixed-gain-tuned", "clone", "the native MLP cloned from fixed-gain-tuned (DAgger)",
            _train_clone),
)}
NATIVE_LEARNERS: tuple[str, ...] = tuple(n for n, le in LEARNERS.items() if le.framework == "native")
CLONE_LEARNERS: tuple[str, ...] = tuple(n for n, le in LEARNERS.items() if le.framework == "clone")


def get_learner(name: str) -> Learner:
    """The learner named ``name``."""
    if name not in LEARNERS:
        raise InvalidParameterError(f"algo: unknown learner {name!r}; known: {', '.join(LEARNERS)}")
    return LEARNERS[name]
