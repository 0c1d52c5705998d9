"""Training throughput: agent-steps per second of end-to-end learning, beside the learner's own bound.

:func:`measure` trains, in one process and one after the other, on the same task with the
same collection shape (``num_envs`` episodes x ``rollout_steps`` steps per iteration), the same
networks (actor and critic MLPs ``hidden``, tanh), the same PPO settings (learning rate,
``gamma``, GAE ``lambda``, clip range, no entropy bonus, value-loss weight 0.5, Adam epsilon
1e-5, gradient-norm clip 0.5) and the same ``epochs`` gradient passes per sample in minibatches
of ``minibatch`` agent-samples:

* ``native-ppo``: the native learner (:mod:`training.native`), a compact torch PPO on the
  batched engine (:class:`~consensus_env.envs.batched.BatchedConsensusEnv`, ``num_envs`` rows),
  one policy shared by every agent, with its own defaults beside these settings (observation and
  value normalisation, a centralised critic) and SB3's initial log-std;
* ``native-mappo``, ``native-ippo``: BenchMARL MAPPO / IPPO on the native batched TorchRL env
  (:class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv`, one env of ``num_envs`` rows),
  with the task family's defaults (:func:`training.benchmarl.run.make_experiment`);
  ``native-mappo-sb3ppo``, ``native-ippo-sb3ppo`` the same with SB3's PPO details (below);
* ``sb3-ppo``: SB3 PPO with one policy shared by every agent, on
  :class:`~consensus_env.wrappers.sb3.SharedPolicyVecEnv`; ``sb3-ppo-64`` the same with SB3's
  default minibatch of 64 agent-samples;
* ``generic-mappo``: BenchMARL MAPPO on TorchRL's generic ``PettingZooWrapper`` over
  :func:`consensus_env.parallel_env`, which BenchMARL batches as a ``SerialEnv`` of
  ``num_envs`` single envs;

and measures ``bound``: the forward + backward + Adam rate of the same actor and critic on a
synthetic minibatch (PPO's clipped surrogate and value loss), in samples/s, divided by the
passes per sample: no learner doing ``epochs`` passes can train faster on this machine.

Rates are agent-steps (one agent's transition) of collection + updates per wall-clock second,
from the start of learning to its end (setup and evaluation excluded). The slow learners
(``sb3-ppo-64``, ``generic-mappo``) train ``slow_iterations``: their rate per iteration is what
is compared. Each learned policy is then scored on the same held-out instances: the mean
per-agent episode return of deterministic actions (the env's reward, higher is better), beside
the zero input's. ``repeats`` > 1 runs the learners in turn that many times and reports the
median rate of each (on a shared machine, run it under ``nice``).

What the PPO implementations do differently: SB3 normalises the advantages of each minibatch
(BenchMARL's MAPPO and IPPO build ``ClipPPOLoss(normalize_advantage=False)``), initialises its
layers orthogonally (policy output gain 0.01) where BenchMARL keeps PyTorch's defaults, and
learns a state-independent log-std of a Gaussian where BenchMARL's actor outputs a
state-dependent scale of a tanh-squashed one. ``native-mappo-sb3ppo`` and ``native-ippo-sb3ppo``
are BenchMARL MAPPO / IPPO with these three details of SB3
(``python -m training.benchmarl --sb3-ppo``, :mod:`training.benchmarl.sb3_ppo`);
``native-mappo`` and ``native-ippo`` are BenchMARL's algorithms as they ship.

``python -m training.perf.throughput`` (:class:`ThroughputArgs`) prints the table
and the ratios: native PPO vs bound and vs SB3, native MAPPO vs bound, native MAPPO vs SB3 (same
minibatch, and SB3's default), native MAPPO vs the generic wrapper, and the score differences;
``consensus-bench --sections training`` measures the
same as rows of the benchmark. Nothing here asserts a time.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from consensus_env import parallel_env
from consensus_env.benchmark import get_task, run_episodes
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from training import cli
from training.args import check_seed, flag, option
from training.benchmarl.policy import BenchMARLPolicy
from training.benchmarl.run import RunArgs, make_experiment
from training.files import PROBE_BYTES, check_writable, write_json
from training.native.config import PPOConfig

PROG = "python -m training.perf.throughput"
#: The learners that need BenchMARL (and TorchRL); the others need SB3 (and torch).
BENCHMARL_LEARNERS = ("native-mappo", "native-ippo", "native-mappo-sb3ppo", "native-ippo-sb3ppo",
                      "generic-mappo")
#: SB3's own default minibatch (``PPO(batch_size=64)``), the ``sb3-ppo-64`` learner's
SB3_DEFAULT_MINIBATCH = 64
SLOW_LEARNERS = ("sb3-ppo-64", "generic-mappo")
#: SB3 PPO's value-loss weight (``vf_coef``) and Adam epsilon, given to BenchMARL too
SB3_VF_COEF = 0.5
SB3_ADAM_EPS = 1e-5
#: SB3 PPO's initial log-std (``log_std_init``), the ``*-sb3ppo`` learners' on every task
SB3_LOG_STD_INIT = 0.0
TEST_SEED = 10_000  # held-out instances: seeds TEST_SEED .. TEST_SEED + test_episodes - 1


#: The learners, in the order they run.
LEARNERS: tuple[str, ...] = ("bound", "native-mappo", "native-ippo", "native-mappo-sb3ppo",
                              "native-ippo-sb3ppo", "sb3-ppo", "sb3-ppo-64", "generic-mappo", "native-ppo")


@dataclass
class ThroughputArgs:
    """Training throughput: agent-steps per second of end-to-end learning, beside the learner's bound."""

    quick: bool = option("a seconds-long smoke run (figures without meaning)", False)
    repeats: int = option("runs of each learner, in turn; the median rate counts", 1, metavar="R")
    learners: list[str] = option("learners to run", factory=lambda: list(LEARNERS), nargs="+",
                                 choices=LEARNERS, metavar="NAME")
    task: str = option("a benchmark task id (consensus-benchmark list); its env, episodes cut to the "
                       "configuration's max_cycles", "Ring10TV-v1", metavar="ID")
    num_envs: int | None = option("episodes collected together (default 200; quick 8)", None, metavar="B")
    iterations: int | None = option("collection + update iterations of every learner (default 10, the "
                                    "slow ones 1; quick 1)", None, metavar="N")
    rollout_steps: int | None = option("steps per env per iteration (default 30; quick 10)", None,
                                       metavar="T")
    minibatch: int | None = option("agent-samples per minibatch (default 12000; quick 400)", None,
                                   metavar="M")
    epochs: int | None = option("passes over each sample (default 10; quick 2)", None, metavar="K")
    threads: int = option("torch intra-op threads of every learner", 1)
    seed: int = option("seed of every learner (torch, the env rows)", 0)
    json: str | None = option("also write the report as JSON", None, metavar="PATH")

    def validate(self) -> None:
        for name in ("repeats", "threads", "num_envs", "iterations", "rollout_steps", "minibatch", "epochs"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise InvalidParameterError(f"{flag(name)}: must be >= 1, got {value}")
        check_seed("--seed", self.seed)


@dataclass(frozen=True)
class ThroughputConfig:
    """One throughput measurement (see the module docstring)."""

    task: str = "Ring10TV-v1"
    """a benchmark task id: its learner env (observations, actions, reward, integrator), episodes
    cut to ``max_cycles`` below"""
    max_cycles: int = 200
    num_envs: int = 200
    rollout_steps: int = 30
    """steps per env per iteration: num_envs * rollout_steps env-steps per update"""
    iterations: int = 10
    slow_iterations: int = 1
    """iterations of the slow learners (SLOW_LEARNERS: the generic wrapper steps one env at a
    time; SB3 at minibatch 64 makes ~940 optimiser steps per pass over 60,000 agent-samples)"""
    epochs: int = 10
    """gradient passes per sample"""
    minibatch: int = 12000
    """agent-samples per minibatch (a multiple of the agent count; 5 minibatches per update)"""
    hidden: tuple[int, ...] = (64, 64)
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    test_episodes: int = 16
    seed: int = 0
    learners: tuple[str, ...] = LEARNERS
    bound_seconds: float = 3.0
    """how long the synthetic-batch loop of the bound runs"""
    torch_threads: int = 1
    """torch intra-op threads for every learner (one: on a shared or small machine more threads
    than free cores make every learner slower, by the same spin-waiting)"""

    @classmethod
    def quick(cls) -> ThroughputConfig:
        """A seconds-long smoke configuration (figures without meaning)."""
        return cls(max_cycles=20, num_envs=8, rollout_steps=10, iterations=1, slow_iterations=1, epochs=2,
                   minibatch=400, hidden=(16, 16), test_episodes=2, bound_seconds=0.2)

    def env_kwargs(self) -> dict[str, Any]:
        return {**get_task(self.task).make_env_kwargs("learner"), "max_cycles": self.max_cycles}

    def iterations_of(self, learner: str) -> int:
        return self.slow_iterations if learner in SLOW_LEARNERS else self.iterations


@dataclass
class LearnerResult:
    """One learner's figures: ``agent_steps`` trained in ``seconds`` over ``iterations``;
    ``rate`` agent-steps/s (for ``bound``: samples/s / epochs, ``agent_steps`` samples / epochs,
    ``iterations`` optimiser steps); ``test_return`` the mean per-agent return on the held-out
    instances (``None`` for the bound)."""

    name: str
    agent_steps: int
    seconds: float
    rate: float
    iterations: int = 1
    test_return: float | None = None
    rates: list[float] = field(default_factory=list)


def missing_libraries(learners: Sequence[str]) -> dict[str, str]:
    """``{learner: why it cannot run}`` for the learners whose libraries are not installed."""
    import importlib.util

    def absent(*modules: str) -> list[str]:
        return [m for m in modules if importlib.util.find_spec(m) is None]

    out = {}
    for name in learners:
        need = ("torch",) if name in ("bound", "native-ppo") else (
            ("benchmarl", "torchrl") if name in BENCHMARL_LEARNERS else ("stable_baselines3",))
        gone = absent(*need)
        if gone:
            extra = "benchmarl" if name in BENCHMARL_LEARNERS else "train"
            out[name] = f"{' and '.join(gone)} not installed (pip install consensus_env[{extra}])"
    return out


# ---------------------------------------------------------------------------- scoring
def held_out_return(act: Callable[[np.ndarray], np.ndarray], config: ThroughputConfig) -> float:
    """Mean per-agent episode return of ``act(obs (B n, S)) -> actions (B n, 1)`` over the
    held-out instances (:func:`consensus_env.benchmark.run_episodes`, one row per seed,
    deterministic)."""
    seeds = range(TEST_SEED, TEST_SEED + config.test_episodes)
    scores = run_episodes(config.env_kwargs(), lambda env: _Deterministic(act), seeds)
    return float(scores.episode_return.mean())


class _Deterministic:
    """``act`` as the ``reset()`` / SB3-style ``predict`` policy that :func:`run_episodes` steps."""

    def __init__(self, act: Callable[[np.ndarray], np.ndarray]) -> None:
        self.act = act

    def reset(self) -> None:
        pass

    def predict(self, obs: np.ndarray, **_: Any) -> tuple[np.ndarray, None]:
        return self.act(obs), None


# ---------------------------------------------------------------------------- the bound
def learner_bound(config: ThroughputConfig, obs_size: int) -> LearnerResult:
    """Forward + backward + Adam of the actor and critic MLPs on a synthetic minibatch of
    ``config.minibatch`` agent-samples; ``rate`` = samples/s / ``epochs``."""
    import torch
    from torch import nn

    def mlp(out: int) -> nn.Sequential:
        layers: list[nn.Module] = []
        width = obs_size
        for h in config.hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        return nn.Sequential(*layers, nn.Linear(width, out))

    torch.manual_seed(config.seed)
    actor, critic = mlp(2), mlp(1)  # (mean, log-std) per agent; value
    params = [*actor.parameters(), *critic.parameters()]
    opt = torch.optim.Adam(params, lr=config.lr)
    m = config.minibatch
    obs = torch.randn(m, obs_size)
    act, adv, ret, old_logp = torch.randn(m, 1), torch.randn(m), torch.randn(m), torch.randn(m)

    def update() -> None:
        mean, log_std = actor(obs).chunk(2, dim=-1)
        dist = torch.distributions.Normal(mean, log_std.clamp(-5, 2).exp())
        ratio = (dist.log_prob(act).sum(-1) - old_logp).exp()
        surrogate = torch.min(ratio * adv, ratio.clamp(1 - config.clip, 1 + config.clip) * adv)
        loss = -surrogate.mean() + 0.5 * (critic(obs).squeeze(-1) - ret).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, 0.5)
        opt.step()

    for _ in range(3):  # warm-up
        update()
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < config.bound_seconds or steps < 3:
        update()
        steps += 1
    agent_steps = steps * m / config.epochs  # each sample counts once per pass
    return LearnerResult("bound", round(agent_steps), elapsed, agent_steps / elapsed, iterations=steps)


# ---------------------------------------------------------------------------- SB3
def run_sb3(config: ThroughputConfig, minibatch: int | None = None) -> LearnerResult:
    """SB3 PPO, one policy shared by all agents (:class:`SharedPolicyVecEnv`), in minibatches
    of ``minibatch`` agent-samples (default: ``config.minibatch``)."""
    import torch
    from stable_baselines3 import PPO

    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    name = "sb3-ppo" if minibatch is None else f"sb3-ppo-{minibatch}"
    venv = SharedPolicyVecEnv(config.num_envs, **config.env_kwargs())
    venv.seed(config.seed)
    rows = venv.num_envs
    model = PPO("MlpPolicy", venv, n_steps=config.rollout_steps, batch_size=minibatch or config.minibatch,
                n_epochs=config.epochs, learning_rate=config.lr, gamma=config.gamma,
                gae_lambda=config.gae_lambda, clip_range=config.clip, ent_coef=0.0, vf_coef=SB3_VF_COEF,
                max_grad_norm=0.5,
                policy_kwargs={"net_arch": {"pi": list(config.hidden), "vf": list(config.hidden)},
                               "activation_fn": torch.nn.Tanh,
                               "optimizer_kwargs": {"eps": SB3_ADAM_EPS}},
                device="cpu", seed=config.seed, verbose=0)
    iterations = config.iterations_of(name)
    steps = iterations * config.rollout_steps * rows
    start = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=False)
    seconds = time.perf_counter() - start
    venv.close()
    score = held_out_return(lambda o: model.predict(o, deterministic=True)[0], config)
    return LearnerResult(name, steps, seconds, steps / seconds, iterations, score)


# ---------------------------------------------------------------------------- the native learner
def native_config(config: ThroughputConfig) -> PPOConfig:
    """The :class:`~training.native.PPOConfig` of the ``native-ppo`` row: this measurement's
    collection shape, networks and PPO settings, SB3's initial log-std."""
    return PPOConfig(num_envs=config.num_envs, rollout_steps=config.rollout_steps, minibatch=config.minibatch,
                     epochs=config.epochs, hidden=tuple(config.hidden), lr=config.lr, gamma=config.gamma,
                     gae_lambda=config.gae_lambda, clip=config.clip, ent_coef=0.0, vf_coef=SB3_VF_COEF,
                     max_grad_norm=0.5, log_std_init=SB3_LOG_STD_INIT)


def run_native(config: ThroughputConfig) -> LearnerResult:
    """The native learner (:func:`training.native.train_policy`) for ``iterations`` iterations."""
    from training.native.trainer import train_policy

    ppo = native_config(config)
    kw = config.env_kwargs()
    n = BatchedConsensusEnv(**kw).n
    steps = config.iterations_of("native-ppo") * config.num_envs * config.rollout_steps * n
    policy, summary = train_policy(kw, ppo, seed=config.seed, agent_steps=steps, threads=config.torch_threads)
    score = held_out_return(lambda o: policy.forward(o)[0], config)  # (the env's own layout: no re-padding)
    s = summary
    return LearnerResult("native-ppo", s["agent_steps"], s["wall_s"], s["agent_steps_per_s"], s["iterations"],
                         score)


# ---------------------------------------------------------------------------- BenchMARL
def run_benchmarl(config: ThroughputConfig, algorithm: str, *, generic: bool = False,
                  sb3_ppo: bool = False) -> LearnerResult:
    """BenchMARL ``algorithm`` (``mappo`` / ``ippo``) on the native env, or on the generic
    wrapper with ``generic``: the task family's defaults
    (:func:`training.benchmarl.run.make_experiment`) with the PPO settings of ``config``;
    with ``sb3_ppo`` SB3's PPO details too (:mod:`training.benchmarl.sb3_ppo`), with the
    ``sb3-ppo`` learner's initial log-std (SB3's 0, on a v1 task too)."""
    from consensus_env.benchmarl.task import PettingZooWrapperTaskClass, make_task

    env_kwargs = config.env_kwargs()
    n = BatchedConsensusEnv(**env_kwargs).n
    name = f"{'generic' if generic else 'native'}-{algorithm}{'-sb3ppo' if sb3_ppo else ''}"
    iterations = config.iterations_of(name)
    frames = config.num_envs * config.rollout_steps
    with tempfile.TemporaryDirectory() as folder:
        args = RunArgs(
            algorithm=algorithm, task=config.task, seed=config.seed, max_frames=iterations * frames,
            frames_per_batch=frames, n_envs=config.num_envs, hidden=list(config.hidden), save_folder=folder,
            sb3_ppo=sb3_ppo, log_std_init=SB3_LOG_STD_INIT if sb3_ppo else None,
            set=[f"lr={config.lr}", f"gamma={config.gamma}", f"on_policy_n_minibatch_iters={config.epochs}",
                 f"on_policy_minibatch_size={config.minibatch // n}", "clip_grad_val=0.5",
                 f"adam_eps={SB3_ADAM_EPS}", "evaluation=False", "loggers=[]", "create_json=False",
                 "checkpoint_at_end=False"],
            algo_set=[f"lmbda={config.gae_lambda}", f"clip_epsilon={config.clip}", "entropy_coef=0.0",
                      f"critic_coef={SB3_VF_COEF}"])
        task = (PettingZooWrapperTaskClass(name=config.task, config=env_kwargs) if generic
                else make_task(config.task, **env_kwargs))
        experiment = make_experiment(args, task=task)
        start = time.perf_counter()
        experiment.run()  # (closes the experiment's envs when done)
        seconds = time.perf_counter() - start
    size = experiment.observation_spec["agents", "observation"].shape[-1]
    policy = BenchMARLPolicy(experiment.policy, n, size)  # (predicts without grad, deterministically)
    score = held_out_return(lambda o: policy.predict(o)[0], config)
    steps = iterations * frames * n
    return LearnerResult(name, steps, seconds, steps / seconds, iterations, score)


# ---------------------------------------------------------------------------- measurement
def run_learner(name: str, config: ThroughputConfig) -> LearnerResult:
    """One measurement of learner ``name`` (:data:`LEARNERS`)."""
    if name == "bound":
        return learner_bound(config, BatchedConsensusEnv(**config.env_kwargs()).obs_size)
    if name == "native-ppo":
        return run_native(config)
    if name == "sb3-ppo":
        return run_sb3(config)
    if name == "sb3-ppo-64":
        return run_sb3(config, SB3_DEFAULT_MINIBATCH)
    if name in ("native-mappo", "native-ippo", "native-mappo-sb3ppo", "native-ippo-sb3ppo"):
        return run_benchmarl(config, name.split("-")[1], sb3_ppo=name.endswith("-sb3ppo"))
    if name == "generic-mappo":
        return run_benchmarl(config, "mappo", generic=True)
    raise ValueError(f"learner: must be one of {list(LEARNERS)}, got {name!r}")


def measure(config: ThroughputConfig, repeats: int = 1,
            progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run every learner of ``config`` ``repeats`` times in turn; the median rate of each, the
    test return of its last run, the ratios (:func:`ratios`) and the zero input's return.
    JSON-ready."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        return _measure(config, repeats, progress)
    finally:
        torch.set_num_threads(threads)


def warm_up(config: ThroughputConfig) -> None:
    """Compile the engine's kernels (numba, once per process) for every env the learners use,
    so that no learner's time includes the compilation (whichever runs first)."""
    kw = config.env_kwargs()
    if any(name in BENCHMARL_LEARNERS for name in config.learners):
        from consensus_env.wrappers.torchrl import ConsensusTorchEnv

        ConsensusTorchEnv(num_envs=2, **kw).rollout(3, break_when_any_done=False)
    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    if "native-ppo" in config.learners:  # (the native learner's engine: agent rows, float64 rewards)
        engine = BatchedConsensusEnv(batch_size=2, agent_rows=True, **kw)
        engine.reset_rows(np.arange(2))
        for _ in range(3):
            engine.step_observe(np.zeros(2 * engine.n, np.float32))
    venv = SharedPolicyVecEnv(2, **kw)
    venv.reset()
    for _ in range(3):
        venv.step(np.zeros((venv.num_envs, 1), np.float32))
    par = parallel_env(**kw)
    par.reset(seed=0)
    par.step({a: np.zeros(1, np.float32) for a in par.agents})


def _measure(config: ThroughputConfig, repeats: int,
             progress: Callable[[str], None] | None) -> dict[str, Any]:
    runs: dict[str, list[LearnerResult]] = {name: [] for name in config.learners}
    warm_up(config)
    start = time.perf_counter()
    for r in range(repeats):
        for name in config.learners:
            if progress is not None:
                progress(f"[{r + 1}/{repeats}] {name}")
            runs[name].append(run_learner(name, config))
    results = {}
    for name, rs in runs.items():
        last = rs[-1]
        results[name] = replace(last, rate=statistics.median(x.rate for x in rs), rates=[x.rate for x in rs])
    zero = held_out_return(lambda o: np.zeros((o.shape[0], 1)), config)  # the do-nothing reference
    return {"config": asdict(config), "repeats": repeats, "seconds": time.perf_counter() - start,
            "results": {k: asdict(v) for k, v in results.items()}, "ratios": ratios(results),
            "zero_return": zero}


#: ``(key, numerator, denominator)`` of :func:`ratios`: agent-steps/s of one learner over another's.
RATIOS: tuple[tuple[str, str, str], ...] = (
    ("native-ppo/bound", "native-ppo", "bound"),
    ("native-ppo/sb3", "native-ppo", "sb3-ppo"),
    ("native/bound", "native-mappo", "bound"),
    ("native-ippo/bound", "native-ippo", "bound"),
    ("native/sb3", "native-mappo", "sb3-ppo"),
    ("native/sb3-64", "native-mappo", "sb3-ppo-64"),
    ("native-ippo/sb3", "native-ippo", "sb3-ppo"),
    ("native-sb3ppo/sb3", "native-mappo-sb3ppo", "sb3-ppo"),
    ("native-ippo-sb3ppo/sb3", "native-ippo-sb3ppo", "sb3-ppo"),
    ("native/generic", "native-mappo", "generic-mappo"),
)


#: ``(key, learner)`` of :func:`ratios`: the learner's held-out return minus SB3 PPO's.
SCORES: tuple[tuple[str, str], ...] = (
    ("score_native_ppo_minus_sb3", "native-ppo"),
    ("score_native_minus_sb3", "native-mappo"),
    ("score_native_ippo_minus_sb3", "native-ippo"),
    ("score_native_sb3ppo_minus_sb3", "native-mappo-sb3ppo"),
    ("score_native_ippo_sb3ppo_minus_sb3", "native-ippo-sb3ppo"),
)


def ratios(results: dict[str, LearnerResult]) -> dict[str, float]:
    """The rate ratios of :data:`RATIOS` (native = MAPPO on the native env) and the score
    differences of :data:`SCORES` (test returns, at the same agent-steps), for the learners
    measured."""
    out: dict[str, float] = {}
    for key, top, bottom in RATIOS:
        if top in results and bottom in results:
            out[key] = results[top].rate / results[bottom].rate
    sb3 = results.get("sb3-ppo")
    for key, name in SCORES:
        native = results.get(name)
        if native is not None and sb3 is not None and native.test_return is not None \
                and sb3.test_return is not None:
            out[key] = native.test_return - sb3.test_return
    return out


def describe(config: dict[str, Any]) -> str:
    """One line: the task and the shared settings of a report's ``config``."""
    c = config
    return (f"task {c['task']} (max_cycles {c['max_cycles']}), {c['num_envs']} envs x "
            f"{c['rollout_steps']} steps per update, {c['epochs']} passes per sample, minibatch "
            f"{c['minibatch']} agent-samples, MLP {'x'.join(map(str, c['hidden']))}, "
            f"{c['torch_threads']} torch thread(s)")


def format_report(report: dict[str, Any]) -> str:
    """The table of :func:`measure`'s report and its ratios, as text."""
    lines = [f"training throughput: {describe(report['config'])}, median of {report['repeats']}",
             f"{'learner':<15} {'agent-steps/s':>14} {'agent-steps':>12} {'seconds':>8} {'test return':>12}"]
    for name, r in report["results"].items():
        score = "" if r["test_return"] is None else f"{r['test_return']:.4g}"
        label = "bound (learner)" if name == "bound" else name
        lines.append(f"{label:<15} {r['rate']:>14,.0f} {r['agent_steps']:>12,} {r['seconds']:>8.1f} "
                     f"{score:>12}")
    lines.append(f"{'zero input':<15} {'':>14} {'':>12} {'':>8} {report['zero_return']:>12.4g}")
    for key, value in report["ratios"].items():
        lines.append(f"  {key:<24} {value:.3g}" if "score" not in key else f"  {key:<24} {value:+.4g}")
    return "\n".join(lines)


def config_of(args: ThroughputArgs) -> ThroughputConfig:
    """The :class:`ThroughputConfig` of the command line."""
    config = ThroughputConfig.quick() if args.quick else ThroughputConfig()
    config = replace(config, learners=tuple(args.learners), task=args.task, torch_threads=args.threads,
                     seed=args.seed)
    if args.num_envs is not None:
        config = replace(config, num_envs=args.num_envs)
    if args.iterations is not None:
        config = replace(config, iterations=args.iterations, slow_iterations=args.iterations)
    for name in ("rollout_steps", "minibatch", "epochs"):
        if getattr(args, name) is not None:
            config = replace(config, **{name: getattr(args, name)})
    return config


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: 0; 2 on bad input (a learner whose library is missing included), 130
    on Ctrl-C (:mod:`training.cli`)."""
    def body(args: ThroughputArgs) -> int:
        config = config_of(args)
        config.env_kwargs()  # an unknown task fails now
        missing = missing_libraries(config.learners)
        if missing:
            name, why = next(iter(missing.items()))
            raise InvalidParameterError(f"--learners: {name} needs {why}")
        if args.json:  # before measuring: an unwritable path fails now, not after minutes
            check_writable(args.json, "--json", probe_bytes=PROBE_BYTES)
        report = measure(config, args.repeats, progress=lambda s: print(s, flush=True))
        print(format_report(report))
        if args.json:
            write_json(args.json, report, what="--json")
        return 0

    return cli.main(PROG, ThroughputArgs, body, argv, description=(__doc__ or "").splitlines()[0])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
