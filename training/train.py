"""``consensus-train``: learned policies on the consensus benchmark, compared with the adaptive
controller.

One dataclass of arguments (:class:`TrainArgs`, CleanRL style) parsed from the command line.

* ``--task ID`` (a benchmark task, ``consensus-benchmark list``): any learner of the learner table
  (``--algo``: :mod:`training.learners`, e.g. ``ppo``, ``native-ppo``, ``recurrent-ppo``) trains on
  the task's env (its observations, actions, reward, integrator), its budget (``--timesteps``
  agent-steps instead) and its training seeds, as ``consensus-benchmark run`` trains it
  (:meth:`~training.learners.Learner.train`); then its validation ``S`` is scored
  (:class:`training.scoring.TaskScorer`). Only ``--algo``, ``--seed``, ``--out``, ``--timesteps`` and
  ``--threads`` apply: the task fixes the rest. Writes ``OUT/policy/`` (``consensus-eval --task ID
  --policy policy:OUT``) and ``OUT/train.json``.
* Otherwise a scenario (``--scenario``, ``--set``) with SB3 (or RLlib, ``--framework rllib``):
  decentralised execution with parameter sharing (default): one policy, one row per (env, agent)
  on :class:`consensus_env.wrappers.SharedPolicyVecEnv`; each agent sees only its local
  observation. ``--centralized``: one policy for all ``n`` agents on the Gymnasium vector env.
* Observation options: ``--prev-action``, ``--time-feature``, ``--history K`` (the last ``K``
  frames, SB3's ``VecFrameStack``), ``--max-degree D`` (pad neighbour slots so a model transfers
  to graphs of maximum degree ``<= D``). ``--algo recurrent-ppo`` is the memory baseline.
* Pipeline: env -> VecMonitor -> [reward floor] -> VecNormalize (observations and returns) ->
  VecFrameStack. ``--reward-floor F`` bounds the training reward (see
  :func:`training.vec.make_reward_floor`) and ``--train-divergence-bound B`` ends training
  episodes once ``|x| > B`` (evaluation keeps the scenario's bound): together they are needed on
  open-loop unstable scenarios, where runaway episodes (``|x|`` of ``1e5``) otherwise swamp
  VecNormalize's observation and return statistics and the policy never sees small errors.
* Timesteps are SB3's: one per row per step, i.e. *agent-steps* on the shared-policy env
  (``n`` per environment step) and environment steps with ``--centralized``. Training stops at
  the first rollout boundary at or past ``--timesteps``.
* Checkpoints (:mod:`training.checkpoint`) every ``--checkpoint-every`` timesteps, at rollout
  boundaries (after the update, before the next collection), atomically; ``--resume OUT``
  continues from the newest complete one with ``reset_num_timesteps=False`` so the total stays
  the one requested. The environments restart fresh episodes on resume (their streams reseeded
  from ``seed`` and the timesteps done), so a resumed run is reproducible but not bit-identical
  to an uninterrupted one.
* Every ``--eval-every`` timesteps the learned policy and the adaptive controller are evaluated
  on the same ``--eval-seeds`` fixed seeds (TensorBoard ``eval/*``).
* At the end: ``OUT/policy/`` (the saved policy, :mod:`consensus_env.policies`: safe to load and
  share, ``consensus-eval --policy sb3:OUT``), ``OUT/final/`` (the SB3 bundle, for fine-tuning and
  ``consensus-export``), ``OUT/report.json`` and ``OUT/report.md`` (:mod:`training.evaluation.report`).

Run directory layout: ``OUT/args.json``, ``OUT/checkpoints/``, ``OUT/tb/`` (TensorBoard),
``OUT/policy/``, ``OUT/final/``, ``OUT/report.{json,md}``. The checkpoints and ``final/`` hold SB3's
``model.zip``, which unpickles when loaded: resume and fine-tune only runs you trust.
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.benchmark import get_task
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import SavedPolicy, load_policy, save_policy
from consensus_env.scenarios import Scenario, make_scenario
from training import checkpoint as ck
from training import cli
from training.args import (
    build_parser,
    check_device,
    check_finite,
    check_seed,
    dataclass_from_json,
    first_line,
    flag,
    option,
    parse_overrides,
    read_json,
    to_argv,
)
from training.evaluation.report import CURRENT, check_splits, evaluate_learned, write_report
from training.export import from_sb3
from training.files import check_writable, write_json
from training.learners import LEARNERS, Run, get_learner
from training.policies import PolicyEntry, saved_entry
from training.rllib_train import train_rllib
from training.sb3_policy import Normalizer, ObsLayout, algo_class, save_bundle
from training.scoring import TaskScorer
from training.threads import torch_threads
from training.vec import make_centralized_vec_env, make_pad_neighbours, make_reward_floor

PROG = "consensus-train"
#: Bytes the run directory must take (a probe file, written and removed) before training starts.
OUT_PROBE_BYTES = 1 << 20
ALGOS = ("ppo", "sac", "td3", "recurrent-ppo")
FRAMEWORKS = ("sb3", "rllib")
#: The flags that apply with ``--task`` (the task fixes the rest).
TASK_FLAGS = ("task", "algo", "seed", "out", "timesteps", "threads")
RESUME_NOTE = ("--resume loads the run's SB3 model zip files, which can run code when loaded (pickle): "
               "resume only runs you trust")
DESCRIPTION = ("Train learned policies on a benchmark task (--task) or a scenario and report them against "
               "the adaptive controller. " + RESUME_NOTE + ".")


@dataclass
class TrainArgs:
    """``consensus-train``: learned policies on the consensus benchmark, compared with the adaptive
    controller."""

    algo: str = option(lambda: f"ppo | sac | td3 | recurrent-ppo (sb3-contrib); with --task any learner of "
                               f"the learner table: {', '.join(LEARNERS)}", "ppo")
    scenario: str = option("training scenario (consensus_env.list_scenarios())", "constant")
    set: list[str] = option("scenario override KEY=VALUE, as consensus-eval --set", factory=list,
                            metavar="VALUE")
    dt: float = option("control step in seconds", 0.05)
    max_cycles: int = option("steps per training episode", 200)
    task: str = option("a benchmark task id (consensus-benchmark list): train --algo on its env, budget and "
                       "training seeds, then score its validation S; only --algo, --seed, --out, "
                       "--timesteps and --threads apply", "", metavar="ID")
    timesteps: int = option("SB3 timesteps (agent-steps; env-steps with --centralized); with --task the "
                            "agent-steps (default: the task's budget)", 200_000)
    num_envs: int = option("parallel environments B (rows = B * n with parameter sharing)", 8)
    seed: int = option("seed of the networks, the environments and the action noise", 0)
    device: str = option("torch device: auto, cpu, cuda, cuda:N, mps", "cpu")
    threads: int = option("torch CPU threads (0 = every command's default: see below)", 0)
    centralized: bool = option("one policy for all agents on the Gymnasium vector env", False)
    prev_action: bool = option("observe the agent's previous action", False)
    time_feature: bool = option("observe t / T", False)
    history: int = option("stack the last K observation frames (VecFrameStack)", 1)
    max_degree: int = option("pad neighbour slots to D (0 = the training graph's maximum degree)", 0)
    normalize: bool = option("VecNormalize observations and rewards", True)
    reward_floor: float = option("training reward max(r, -F), and -F per remaining step on divergence "
                                 "(0 = off); see training.vec.make_reward_floor", 0.0)
    train_divergence_bound: float = option("end training episodes when |x| exceeds this (0 = the "
                                           "scenario's bound); evaluation keeps the scenario's", 0.0)
    net_arch: str = option("hidden layer sizes, comma separated", "64,64")
    learning_rate: float = option("Adam learning rate", 0.0003)
    gamma: float = option("discount factor per step", 0.99)
    n_steps: int = option("PPO rollout steps per row", 128)
    batch_size: int = option("minibatch size (0 = the algorithm's default / one rollout in 8)", 0)
    n_epochs: int = option("PPO epochs per rollout", 10)
    ent_coef: float = option("PPO entropy coefficient", 0.0)
    buffer_size: int = option("SAC/TD3 replay buffer size", 200_000)
    out: str = option("run directory (default runs/<scenario or task>-<algo>-s<seed>)", "")
    resume: str = option("continue the run in this directory from its newest intact checkpoint; "
                         + RESUME_NOTE, "")
    checkpoint_every: int = option("timesteps between checkpoints (0 = timesteps / 5)", 0)
    keep_checkpoints: int = option("complete checkpoints kept", 2)
    eval_every: int = option("timesteps between evaluations (0 = timesteps / 5, -1 = never)", 0)
    eval_seeds: int = option("fixed evaluation seeds (paired with the adaptive controller)", 8)
    progress_bar: bool = option("show a progress bar", True)
    tensorboard: bool = option("write TensorBoard logs to OUT/tb", True)
    verbose: int = option("SB3 verbosity", 0)
    report: bool = option("write OUT/report.json and OUT/report.md", True)
    report_seeds: int = option("paired seeds of the final report", 20)
    report_seed_offset: int = option("first seed of the report and eval (disjoint from training draws)",
                                     100_000)
    heldout_scenario: list[str] = option("held-out scenario (default: the training scenario)", factory=list,
                                         metavar="VALUE")
    heldout_set: list[str] = option("held-out override KEY=VALUE (default: 2x the agents and wider "
                                    "coefficient ranges)", factory=list, metavar="VALUE")
    framework: str = option("sb3 | rllib (multi-agent PPO over the PettingZoo env)", "sb3")
    ray_address: str = option("Ray cluster address for --framework rllib (default: local Ray)", "")

    def validate(self) -> None:
        """Raise :class:`InvalidParameterError` naming the first bad argument."""
        if self.task:
            get_learner(self.algo)
        elif self.algo not in ALGOS:
            raise InvalidParameterError(f"--algo: must be one of {list(ALGOS)} (with --task: "
                                        f"{', '.join(LEARNERS)}), got {self.algo!r}")
        if self.framework not in FRAMEWORKS:
            raise InvalidParameterError(f"--framework: must be one of {list(FRAMEWORKS)}, "
                                        f"got {self.framework!r}")
        for name in ("timesteps", "num_envs", "max_cycles", "history", "n_steps", "n_epochs", "eval_seeds",
                     "report_seeds", "keep_checkpoints", "buffer_size"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"{flag(name)}: must be >= 1, got {getattr(self, name)}")
        for name in ("max_degree", "threads", "checkpoint_every", "batch_size", "report_seed_offset"):
            if getattr(self, name) < 0:
                raise InvalidParameterError(f"{flag(name)}: must be >= 0, got {getattr(self, name)}")
        check_seed("--seed", self.seed)
        check_seed("--report-seed-offset", self.report_seed_offset + self.report_seeds + self.eval_seeds)
        check_finite("--reward-floor", self.reward_floor, low=0.0)
        check_finite("--train-divergence-bound", self.train_divergence_bound, low=0.0)
        check_finite("--dt", self.dt, low=0.0, low_open=True)
        check_finite("--gamma", self.gamma, low=0.0, low_open=True, high=1.0)
        check_finite("--learning-rate", self.learning_rate, low=0.0, low_open=True)
        check_finite("--ent-coef", self.ent_coef, low=0.0)
        check_device("--device", self.device)
        if self.centralized and self.max_degree:
            raise InvalidParameterError("--max-degree: only with parameter sharing (not --centralized)")
        self.hidden_layers()

    def hidden_layers(self) -> list[int]:
        try:
            sizes = [int(s) for s in self.net_arch.split(",") if s.strip()]
        except ValueError:
            sizes = []
        if not sizes or min(sizes) < 1 or max(sizes) > 1 << 16:
            raise InvalidParameterError(f"--net-arch: must be comma-separated ints in [1, 65536], "
                                        f"got {self.net_arch!r}")
        return sizes

    @property
    def out_dir(self) -> Path:
        return Path(self.out or f"runs/{self.task or self.scenario}-{self.algo}-s{self.seed}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, obj: Any, what: str) -> TrainArgs:
        """The arguments of a saved ``args.json`` (every value of its field's type)."""
        return dataclass_from_json(cls, obj, f"{what}: args.json")

    def command_line(self) -> str:
        """A ``consensus-train`` command reproducing these arguments (non-default flags only)."""
        return "consensus-train " + shlex.join(to_argv(self, skip=("resume",)))

    def training_scenario(self) -> Scenario:
        """The training :class:`Scenario` (``--scenario`` with ``--set``)."""
        return make_scenario(self.scenario, **parse_overrides(self.set))


def parse_args(argv: Sequence[str] | None = None) -> TrainArgs:
    """:class:`TrainArgs` from ``argv``; ``--resume DIR`` starts from the run's saved arguments, then
    the flags given; ``--task ID`` takes only :data:`TASK_FLAGS` (its budget when ``--timesteps`` is
    not given)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    given = vars(build_parser(TrainArgs, PROG, DESCRIPTION, defaults=False).parse_args(argv))
    base: dict[str, Any] = vars(build_parser(TrainArgs, PROG).parse_args([]))
    if given.get("resume"):
        saved = Path(given["resume"]) / "args.json"
        if not saved.is_file():
            raise InvalidParameterError(f"--resume: {given['resume']} holds no args.json of a "
                                        f"consensus-train run")
        base = {**base, **vars(TrainArgs.from_json(read_json(saved, "--resume"), f"--resume: {saved}"))}
        base.pop("resume", None)
    elif given.get("task"):
        others = [flag(name) for name in given if name not in TASK_FLAGS]
        if others:
            raise InvalidParameterError(f"--task: {given['task']} fixes the env, observations, reward and "
                                        f"training seeds; only {', '.join(flag(n) for n in TASK_FLAGS[1:])} "
                                        f"apply, got {', '.join(others)}")
        base["timesteps"] = get_task(given["task"]).budget
    merged = {**base, **given}
    if given.get("resume"):
        merged["out"] = given["resume"]
    return TrainArgs(**merged)


def train_task(args: TrainArgs) -> dict[str, Any]:
    """``consensus-train --task ID`` (module docstring); returns the summary written to
    ``OUT/train.json``: the learner's, with ``validation_S`` and its seeds."""
    task, learner = get_task(args.task), get_learner(args.algo)
    out = args.out_dir
    check_writable(out, "--out", directory=True, probe_bytes=OUT_PROBE_BYTES)
    summary = learner.train(Run(task=task, seed=args.seed, out=out, budget=args.timesteps,
                                threads=args.threads or torch_threads()))
    scorer = TaskScorer(task, split="validation")
    summary.update(task=task.id, validation_S=scorer(load_policy(out / ck.POLICY_DIR)),
                   validation_seeds=[scorer.seeds[0], scorer.seeds[-1] + 1])
    write_json(out / "train.json", summary)
    return summary


# ---------------------------------------------------------------------------- envs
def env_kwargs(args: TrainArgs, scenario: Any) -> dict[str, Any]:
    """Keyword arguments of the training envs (the scenario object, dt, episode length,
    observation options); ``--train-divergence-bound`` tightens the scenario's guard for training."""
    if args.train_divergence_bound:
        scenario = scenario.replace(divergence_bound=args.train_divergence_bound)
    kw: dict[str, Any] = {"scenario": scenario, "dt": args.dt, "max_cycles": args.max_cycles}
    if args.prev_action:
        kw["prev_action"] = True
    if args.time_feature:
        kw["time_feature"] = True
    return kw


def make_vec_env(args: TrainArgs, scenario: Scenario) -> tuple[Any, Any, Any]:
    """The training VecEnv stack. Returns ``(top, vec_normalize_or_None, base)``; ``base``
    exposes the env contract (``observation_builder``, ``max_cycles``, ``scenario``, ...)."""
    from stable_baselines3.common.vec_env import VecFrameStack, VecMonitor, VecNormalize

    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    if args.centralized:
        base: Any = make_centralized_vec_env(args.num_envs, **env_kwargs(args, scenario))
    else:
        base = SharedPolicyVecEnv(num_envs=args.num_envs, **env_kwargs(args, scenario))
    venv: Any = base
    if args.max_degree and not args.centralized:
        venv = make_pad_neighbours(venv, base.observation_builder, args.max_degree)
    venv = VecMonitor(venv)  # logs the env's own rewards
    if args.reward_floor:
        venv = make_reward_floor(venv, args.reward_floor, args.gamma, args.max_cycles)
    vn = None
    if args.normalize:
        # with a floor the rewards are bounded already: no extra clipping of the terminal penalty
        clip = np.inf if args.reward_floor else 10.0
        vn = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=args.gamma, clip_reward=clip)
        venv = vn
    if args.history > 1:
        venv = VecFrameStack(venv, n_stack=args.history)
    return venv, vn, base


def obs_layout(args: TrainArgs, base: Any) -> ObsLayout:
    ob = base.observation_builder
    return ObsLayout(max_degree=args.max_degree or ob.max_degree, prev_action=args.prev_action,
                     time_feature=args.time_feature, frame_stack=args.history, centralized=args.centralized,
                     n_agents=int(base.scenario.n_agents))


def make_model(args: TrainArgs, venv: Any) -> Any:
    """A fresh SB3 model for ``args.algo`` on ``venv``."""
    cls = algo_class(args.algo)
    layers = args.hidden_layers()
    tb = str(args.out_dir / "tb") if args.tensorboard else None
    common: dict[str, Any] = {"learning_rate": args.learning_rate, "gamma": args.gamma, "seed": args.seed,
                              "device": args.device, "tensorboard_log": tb, "verbose": args.verbose}
    if args.algo in ("ppo", "recurrent-ppo"):
        rollout = args.n_steps * venv.num_envs
        batch = args.batch_size or max(rollout // 8, 1)
        policy = "MlpPolicy" if args.algo == "ppo" else "MlpLstmPolicy"
        return cls(policy, venv, n_steps=args.n_steps, batch_size=batch, n_epochs=args.n_epochs,
                   ent_coef=args.ent_coef, policy_kwargs={"net_arch": {"pi": layers, "vf": layers}}, **common)
    batch = args.batch_size or 256
    # learning starts after 1000 transitions (or a tenth of a short run)
    starts = min(1000, max(args.timesteps // 10, 1))
    return cls("MlpPolicy", venv, buffer_size=args.buffer_size, batch_size=batch, learning_starts=starts,
               policy_kwargs={"net_arch": layers}, **common)


# ---------------------------------------------------------------------------- callbacks
def _callbacks(args: TrainArgs, state: dict[str, Any]) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    ckpt_every = args.checkpoint_every or max(args.timesteps // 5, 1)
    eval_every = args.timesteps // 5 if args.eval_every == 0 else args.eval_every

    class Boundary(BaseCallback):
        """Checkpoints and evaluations at rollout boundaries (after the update)."""

        def __init__(self) -> None:
            super().__init__()
            self.next_ckpt = 0
            self.next_eval = 0

        def _on_training_start(self) -> None:
            done = self.model.num_timesteps
            self.next_ckpt = (done // ckpt_every + 1) * ckpt_every
            self.next_eval = (done // eval_every + 1) * eval_every if eval_every > 0 else -1

        def _on_rollout_start(self) -> None:
            t = self.model.num_timesteps
            if t >= self.next_ckpt:
                ck.save_checkpoint(args.out_dir, model=self.model, vec_normalize=state["vn"],
                                args=args.to_json(), timesteps=t, keep=args.keep_checkpoints,
                                extra={"wall_s": state["wall_before"] + time.perf_counter() - state["t0"]})
                self.next_ckpt = (t // ckpt_every + 1) * ckpt_every
            if self.next_eval > 0 and t >= self.next_eval:
                _log_eval(args, state, self.model, self.logger)
                self.next_eval = (t // eval_every + 1) * eval_every

        def _on_step(self) -> bool:
            return True

    return CallbackList([Boundary()])


def saved_policy(args: TrainArgs, state: dict[str, Any], model: Any) -> SavedPolicy:
    """The model being trained as a saved policy (in memory): its actor, the run's observation
    layout and VecNormalize statistics, the scenario options."""
    scenario = {"scenario": args.scenario, "set": list(args.set), "dt": args.dt,
                "max_cycles": args.max_cycles}
    return SavedPolicy(*from_sb3(model, observation=state["layout"].observation(), scenario=scenario,
                                 vec_normalize=state["vn"],
                                 origin={"seed": args.seed, "train_command": args.command_line()}))


def current_policy(args: TrainArgs, state: dict[str, Any], model: Any) -> PolicyEntry:
    """The model being trained, as a policy of the evaluation (:data:`CURRENT`)."""
    return saved_entry(CURRENT, saved_policy(args, state, model))


def _log_eval(args: TrainArgs, state: dict[str, Any], model: Any, logger: Any) -> None:
    seeds = list(range(args.report_seed_offset, args.report_seed_offset + args.eval_seeds))
    first = "adaptive_eval" not in state
    learned = evaluate_learned(args, current_policy(args, state, model), seeds=seeds,
                               baselines=("adaptive",) if first else ())
    if first:
        state["adaptive_eval"] = learned.pop("adaptive")
    for key in ("final_error", "tracking_ise"):
        logger.record(f"eval/{key}_learned", learned["learned"][key])
        logger.record(f"eval/{key}_adaptive", state["adaptive_eval"][key])
    logger.record("eval/diverged_learned", learned["learned"]["diverged"])
    if args.verbose or not args.progress_bar:
        print(f"[eval t={model.num_timesteps}] final_error learned {learned['learned']['final_error']:.4g} "
              f"adaptive {state['adaptive_eval']['final_error']:.4g}", flush=True)


# ---------------------------------------------------------------------------- resume
def _load(args: TrainArgs, ckpt: Path, venv: Any, vn: Any) -> tuple[Any, dict[str, Any]]:
    """The model of checkpoint ``ckpt`` on ``venv``, its statistics put into ``vn``, its RNG
    states restored; raises on any damage."""
    meta = ck.verify(ckpt)
    if vn is not None:
        if not (ckpt / ck.VECNORM_FILE).is_file():
            raise ck.CheckpointError(f"{ckpt.name}: {ck.VECNORM_FILE} is missing (the run normalises)")
        ck.load_vec_normalize(vn, ckpt / ck.VECNORM_FILE)
    model = algo_class(args.algo).load(ckpt / ck.MODEL_FILE, env=venv, device=args.device,
                                       tensorboard_log=str(args.out_dir / "tb") if args.tensorboard else None)
    if (ckpt / ck.REPLAY_FILE).is_file():
        model.load_replay_buffer(ckpt / ck.REPLAY_FILE)
    if model.num_timesteps != int(meta["timesteps"]):
        raise ck.CheckpointError(f"{ckpt.name}: meta.json says {meta['timesteps']} timesteps, its model "
                                 f"{model.num_timesteps}")
    ck.load_rng(ckpt)
    return model, meta


def resume(args: TrainArgs, venv: Any, vn: Any) -> tuple[Any, Path, dict[str, Any]] | None:
    """``(model, checkpoint, meta)`` of the newest intact checkpoint of ``--resume``'s run (a
    one-line warning for each damaged one skipped), or ``None`` when the run has none yet.

    Raises:
        CheckpointError: checkpoints exist but none is intact.
    """
    skipped: list[str] = []
    for ckpt in ck.newest_first(args.out_dir):
        try:
            model, meta = _load(args, ckpt, venv, vn)
        except Exception as exc:  # SB3 raises many kinds on a damaged model.zip: each means "try older"
            print(f"{PROG}: warning: --resume: skipping damaged checkpoint {ckpt.name}: {first_line(exc)}",
                  file=sys.stderr)
            skipped.append(ckpt.name)
            continue
        return model, ckpt, meta
    if skipped:
        raise ck.CheckpointError(f"--resume: no intact checkpoint in {args.out_dir} (damaged: "
                                 f"{', '.join(skipped)}); start a new run with another --out")
    print(f"{PROG}: no complete checkpoint in {args.out_dir}; starting from scratch", file=sys.stderr)
    return None


# ---------------------------------------------------------------------------- training
def train(args: TrainArgs) -> dict[str, Any]:
    """Train (or resume) per ``args``; returns a summary dict (also in ``OUT/train.json``)."""
    args.validate()
    if args.task:
        return train_task(args)
    if args.framework == "rllib":
        return train_rllib(args)
    # an unwritable --out, a full disk or a bad held-out split fails here, before any training
    check_writable(args.out_dir, "--out", directory=True, probe_bytes=OUT_PROBE_BYTES)
    if args.report:
        check_splits(args)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)  # (else the command's: training.threads)
    out = args.out_dir
    # the scenario and the environments first: a bad --set or option fails before args.json is written
    scenario = args.training_scenario()
    venv, vn, base = make_vec_env(args, scenario)
    resumed = resume(args, venv, vn) if args.resume else None
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "args.json", args.to_json())
    state: dict[str, Any] = {"vn": vn, "scenario": scenario, "layout": obs_layout(args, base), "t0": 0.0,
                             "wall_before": 0.0}
    done_before = 0
    resume_from = None
    if resumed is not None:
        model, resume_from, meta = resumed
        done_before = int(meta["timesteps"])
        state["wall_before"] = float(meta.get("wall_s", 0.0))
        venv.seed(int(args.seed) + done_before)
    else:
        model = make_model(args, venv)
    remaining = args.timesteps - done_before
    state["t0"] = time.perf_counter()
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=_callbacks(args, state),
                    reset_num_timesteps=resume_from is None, tb_log_name="run",
                    progress_bar=args.progress_bar)
    wall = state["wall_before"] + time.perf_counter() - state["t0"]
    done = int(model.num_timesteps)
    if resume_from is None or done != done_before:
        ck.save_checkpoint(out, model=model, vec_normalize=vn, args=args.to_json(), timesteps=done,
                           keep=args.keep_checkpoints, extra={"wall_s": wall})
    rows = int(venv.num_envs)
    n = int(scenario.n_agents)
    env_steps = done if args.centralized else done // n
    summary = {"timesteps": done, "requested_timesteps": args.timesteps, "env_steps": env_steps,
               "agent_steps": env_steps * n, "rows": rows, "n_agents": n, "wall_s": wall,
               "env_steps_per_s": env_steps / wall if wall > 0 else float("nan"),
               "agent_steps_per_s": env_steps * n / wall if wall > 0 else float("nan"),
               "resumed_from": None if resume_from is None else resume_from.name,
               "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    save_bundle(out / ck.FINAL_DIR, model=model, algo=args.algo, layout=state["layout"],
                normalizer=Normalizer.from_vec_normalize(vn),
                info={"scenario": args.scenario, "set": args.set, "dt": args.dt,
                      "max_cycles": args.max_cycles, "timesteps": done, "train_command": args.command_line()})
    final = saved_policy(args, state, model)
    save_policy(out / ck.POLICY_DIR, final.spec, final.weights)
    write_json(out / "train.json", summary)
    venv.close()
    if args.report:
        write_report(args, out / ck.POLICY_DIR, summary)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``consensus-train`` (exit status and one-line errors: :mod:`training.cli`)."""
    def body(args: TrainArgs) -> None:
        summary = train(args)
        out = args.out_dir
        if args.task:
            lo, hi = summary["validation_seeds"]
            print(f"trained {summary['agent_steps']:,} agent-steps of {args.algo} on {args.task} in "
                  f"{summary['wall_s']:.1f} s; validation S = {summary['validation_S']:.3f} (seeds "
                  f"{lo}..{hi - 1}); run in {out}\nscore it on the test seeds: consensus-eval --task "
                  f"{args.task} --policy policy:{out}")
            return
        print(f"trained {summary['timesteps']} timesteps ({summary['env_steps']} env-steps) in "
              f"{summary['wall_s']:.1f} s: {summary['env_steps_per_s']:.0f} env-steps/s, "
              f"{summary['agent_steps_per_s']:.0f} agent-steps/s; run in {out}")
        if args.report and (out / "report.md").is_file():
            print((out / "report.md").read_text(encoding="utf-8"))

    # e.g. the disk filled up during training: the checkpoints stay complete
    return cli.main(PROG, TrainArgs, body, argv, parser=parse_args,
                    os_hint="; the newest complete checkpoint is kept, continue with --resume once fixed")


__all__ = ["TrainArgs", "main", "parse_args", "train", "train_task"]

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
