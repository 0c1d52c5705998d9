"""``consensus-train``: learned policies on the consensus benchmark, compared with the adaptive
controller.

One dataclass of arguments (:class:`TrainArgs`, CleanRL style) parsed from the command line.

* Decentralised execution with parameter sharing (default): one policy, one row per (env,
  agent) on :class:`consensus_env.wrappers.SharedPolicyVecEnv`; each agent sees only its local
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
* At the end: ``OUT/final/`` (a policy bundle for ``consensus-eval --policy sb3:OUT``),
  ``OUT/report.json`` and ``OUT/report.md`` (:mod:`training.report`).

Run directory layout: ``OUT/args.json``, ``OUT/checkpoints/``, ``OUT/tb/`` (TensorBoard),
``OUT/final/``, ``OUT/report.{json,md}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.errors import ConsensusEnvError, InvalidParameterError

ALGOS = ("ppo", "sac", "td3", "recurrent-ppo")
#: Bytes the run directory must take (a probe file, written and removed) before training starts.
OUT_PROBE_BYTES = 1 << 20
FRAMEWORKS = ("sb3", "rllib")


@dataclass
class TrainArgs:
    """Arguments of ``consensus-train`` (each field is a ``--flag``, ``_`` written ``-``; the help
    texts are in :data:`HELP`)."""

    algo: str = "ppo"
    scenario: str = "constant"
    set: list[str] = field(default_factory=list)
    dt: float = 0.05
    max_cycles: int = 200
    task: str = ""
    suite: str = ""
    timesteps: int = 200_000
    num_envs: int = 8
    seed: int = 0
    device: str = "cpu"
    threads: int = 1
    centralized: bool = False
    prev_action: bool = False
    time_feature: bool = False
    history: int = 1
    max_degree: int = 0
    normalize: bool = True
    reward_floor: float = 0.0
    train_divergence_bound: float = 0.0
    net_arch: str = "64,64"
    learning_rate: float = 0.0003
    gamma: float = 0.99
    n_steps: int = 128
    batch_size: int = 0
    n_epochs: int = 10
    ent_coef: float = 0.0
    buffer_size: int = 200_000
    out: str = ""
    resume: str = ""
    checkpoint_every: int = 0
    keep_checkpoints: int = 2
    eval_every: int = 0
    eval_seeds: int = 8
    progress_bar: bool = True
    tensorboard: bool = True
    verbose: int = 0
    report: bool = True
    report_seeds: int = 20
    report_seed_offset: int = 100_000
    heldout_scenario: list[str] = field(default_factory=list)
    heldout_set: list[str] = field(default_factory=list)
    framework: str = "sb3"
    ray_address: str = ""

    def validate(self) -> None:
        """Raise InvalidParameterError naming the first bad argument."""
        if self.algo not in ALGOS:
            raise InvalidParameterError(f"--algo: must be one of {list(ALGOS)}, got {self.algo!r}")
        if self.framework not in FRAMEWORKS:
            raise InvalidParameterError(f"--framework: must be one of {list(FRAMEWORKS)}, "
                                        f"got {self.framework!r}")
        for name in ("timesteps", "num_envs", "max_cycles", "history", "n_steps", "n_epochs", "eval_seeds",
                     "report_seeds", "keep_checkpoints", "buffer_size"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"--{_flag(name)}: must be >= 1, got {getattr(self, name)}")
        for name in ("max_degree", "threads", "checkpoint_every", "batch_size", "seed", "report_seed_offset"):
            if getattr(self, name) < 0:
                raise InvalidParameterError(f"--{_flag(name)}: must be >= 0, got {getattr(self, name)}")
        if not (self.reward_floor >= 0 and np.isfinite(self.reward_floor)):
            raise InvalidParameterError(f"--reward-floor: must be a finite number >= 0, "
                                        f"got {self.reward_floor}")
        if not (self.train_divergence_bound >= 0 and np.isfinite(self.train_divergence_bound)):
            raise InvalidParameterError(f"--train-divergence-bound: must be a finite number >= 0, "
                                        f"got {self.train_divergence_bound}")
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise InvalidParameterError(f"--dt: must be a finite number > 0, got {self.dt}")
        if not 0 < self.gamma <= 1:
            raise InvalidParameterError(f"--gamma: must be in (0, 1], got {self.gamma}")
        if self.learning_rate <= 0:
            raise InvalidParameterError(f"--learning-rate: must be > 0, got {self.learning_rate}")
        if self.centralized and self.max_degree:
            raise InvalidParameterError("--max-degree: only with parameter sharing (not --centralized)")
        self.hidden_layers()

    def hidden_layers(self) -> list[int]:
        try:
            sizes = [int(s) for s in self.net_arch.split(",") if s.strip()]
        except ValueError:
            sizes = []
        if not sizes or min(sizes) < 1:
            raise InvalidParameterError(f"--net-arch: must be comma-separated ints >= 1, "
                                        f"got {self.net_arch!r}")
        return sizes

    @property
    def out_dir(self) -> Path:
        return Path(self.out or f"runs/{self.scenario}-{self.algo}-s{self.seed}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _flag(name: str) -> str:
    return name.replace("_", "-")


# ---------------------------------------------------------------------------- CLI parsing
HELP: dict[str, str] = {
    "algo": "ppo | sac | td3 | recurrent-ppo (sb3-contrib)",
    "scenario": "training scenario (consensus_env.list_scenarios())",
    "set": "scenario override KEY=VALUE (repeatable), as consensus-eval --set",
    "dt": "control step in seconds",
    "max_cycles": "steps per training episode",
    "task": "a benchmark task of training.suite: its command, then these flags",
    "suite": ("train on the train side of a generalisation split (consensus_env.suites): its scenario "
              "and overrides, --max-degree its maximum degree; evaluate with consensus-eval --suite"),
    "timesteps": "SB3 timesteps (agent-steps; env-steps with --centralized)",
    "num_envs": "parallel environments B (rows = B * n with parameter sharing)",
    "seed": "seed of the networks, the environments and the action noise",
    "device": "torch device",
    'threads': "torch CPU threads (0 = torch's default)",
    "centralized": "one policy for all agents on the Gymnasium vector env",
    'prev_action': "observe the agent's previous action",
    "time_feature": "observe t / T",
    "history": "stack the last K observation frames (VecFrameStack)",
    'max_degree': "pad neighbour slots to D (0 = the training graph's maximum degree)",
    "reward_floor": ("training reward max(r, -F), and -F per remaining step on divergence (0 = off); "
                     "see training.vec.make_reward_floor"),
    "train_divergence_bound": ("end training episodes when |x| exceeds this (0 = the scenario's bound); "
                               "evaluation keeps the scenario's"),
    "normalize": "VecNormalize observations and rewards",
    "net_arch": "hidden layer sizes, comma separated",
    "learning_rate": "Adam learning rate",
    "gamma": "discount factor per step",
    "n_steps": "PPO rollout steps per row",
    'batch_size': "minibatch size (0 = the algorithm's default / one rollout in 8)",
    "n_epochs": "PPO epochs per rollout",
    "ent_coef": "PPO entropy coefficient",
    "buffer_size": "SAC/TD3 replay buffer size",
    "out": "run directory (default runs/<scenario>-<algo>-s<seed>)",
    "resume": "continue the run in this directory from its newest checkpoint",
    "checkpoint_every": "timesteps between checkpoints (0 = timesteps / 5)",
    "keep_checkpoints": "complete checkpoints kept",
    "eval_every": "timesteps between evaluations (0 = timesteps / 5, -1 = never)",
    "eval_seeds": "fixed evaluation seeds (paired with the adaptive controller)",
    "progress_bar": "show a progress bar",
    "tensorboard": "write TensorBoard logs to OUT/tb",
    "verbose": "SB3 verbosity",
    "report": "write OUT/report.json and OUT/report.md",
    "report_seeds": "paired seeds of the final report",
    "report_seed_offset": "first seed of the report and eval (disjoint from training draws)",
    "heldout_scenario": "held-out scenario (repeatable; default: the training scenario)",
    "heldout_set": ("held-out override KEY=VALUE (repeatable; default: 2x the agents, "
                    "wider coefficient ranges)"),
    "framework": "sb3 | rllib (multi-agent PPO over the PettingZoo env)",
    "ray_address": "Ray cluster address for --framework rllib (default: local Ray)",
}
"""The ``--help`` text of each :class:`TrainArgs` field."""


def build_parser(defaults: bool = True) -> argparse.ArgumentParser:
    """The argparse parser generated from :class:`TrainArgs` (``defaults=False``: absent flags
    are left out of the namespace, to tell which ones were given)."""
    p = argparse.ArgumentParser(prog="consensus-train", description=(__doc__ or "").split("\n\n")[0],
                                argument_default=None if defaults else argparse.SUPPRESS)
    for f in dataclasses.fields(TrainArgs):
        flag = "--" + f.name.replace("_", "-")
        help_ = HELP.get(f.name, "")
        kw: dict[str, Any] = {"dest": f.name}
        if defaults:
            kw["default"] = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if f.type in ("bool", bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, help=help_, **kw)
        elif f.type in ("list[str]",):
            p.add_argument(flag, action="append", metavar="VALUE", help=help_ + " [repeatable]", **kw)
        else:
            typ = {"int": int, "float": float, "str": str}[str(f.type)]
            p.add_argument(flag, type=typ, help=f"{help_} (default: {f.default})", **kw)
    return p


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    """Parse ``argv`` (expanding ``--task NAME`` to the task's command, then ``argv`` on top; with
    ``--resume DIR``, the run's saved arguments, then the flags given)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    given = vars(build_parser(defaults=False).parse_args(argv))
    base: dict[str, Any] = {}
    if given.get("resume"):
        saved = Path(given["resume"]) / "args.json"
        if not saved.is_file():
            raise InvalidParameterError(f"--resume: {given['resume']} holds no args.json of a "
                                        f"consensus-train run")
        try:
            base = json.loads(saved.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InvalidParameterError(f"--resume: cannot read {saved} ({exc})") from None
        base.pop("resume", None)
    elif given.get("task"):
        from training.suite import get_task

        task_argv = list(get_task(given["task"]).argv)
        base = vars(build_parser(defaults=True).parse_args(task_argv))
        for name in ("set", "heldout_scenario", "heldout_set"):  # lists: the task's, then the given ones
            if name in given:
                given[name] = [*base[name], *given[name]]
    else:
        base = vars(build_parser(defaults=True).parse_args([]))
    if given.get("suite") and not given.get("resume"):  # the split's training side, flags on top
        from consensus_env.suites import get_split, override_strings, train_side

        base["scenario"], overrides = train_side(given["suite"])
        base["set"] = [*base["set"], *override_strings(overrides)]
        if "set" in given:
            given["set"] = [*base["set"], *given["set"]]
        if not given.get("centralized", base["centralized"]):
            base["max_degree"] = get_split(given["suite"]).max_degree
    merged = {**base, **given}
    if given.get("resume"):
        merged["out"] = given["resume"]
    names = {f.name for f in dataclasses.fields(TrainArgs)}
    args = TrainArgs(**{k: v for k, v in merged.items() if k in names})
    args.validate()
    return args


# ---------------------------------------------------------------------------- envs
def scenario_overrides(pairs: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> scenario overrides, with consensus-eval's parser."""
    from training import evaluate

    return dict(evaluate.parse_overrides(pairs))


def train_scenario(args: TrainArgs) -> Any:
    from consensus_env.scenarios import make_scenario

    return make_scenario(args.scenario, **scenario_overrides(args.set))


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


def make_vec_env(args: TrainArgs, scenario: Any) -> tuple[Any, Any, Any]:
    """The training VecEnv stack. Returns ``(top, vec_normalize_or_None, base)``; ``base``
    exposes the env contract (``observation_builder``, ``max_cycles``, ``scenario``, ...)."""
    from stable_baselines3.common.vec_env import VecFrameStack, VecMonitor, VecNormalize

    if args.centralized:
        from training.vec import make_centralized_vec_env

        base: Any = make_centralized_vec_env(args.num_envs, **env_kwargs(args, scenario))
    else:
        from consensus_env.wrappers import SharedPolicyVecEnv

        base = SharedPolicyVecEnv(num_envs=args.num_envs, **env_kwargs(args, scenario))
    venv: Any = base
    if args.max_degree and not args.centralized:
        from training.vec import make_pad_neighbours

        venv = make_pad_neighbours(venv, base.observation_builder, args.max_degree)
    venv = VecMonitor(venv)  # logs the env's own rewards
    if args.reward_floor:
        from training.vec import make_reward_floor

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


def obs_layout(args: TrainArgs, base: Any) -> Any:
    from training.sb3_policy import ObsLayout

    ob = base.observation_builder
    return ObsLayout(max_degree=args.max_degree or ob.max_degree, prev_action=args.prev_action,
                     time_feature=args.time_feature, frame_stack=args.history, centralized=args.centralized,
                     n_agents=int(base.scenario.n_agents))


def make_model(args: TrainArgs, venv: Any) -> Any:
    """A fresh SB3 model for ``args.algo`` on ``venv``."""
    from training.sb3_policy import algo_class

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

    from training.checkpoint import save_checkpoint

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
                save_checkpoint(args.out_dir, model=self.model, vec_normalize=state["vn"],
                                args=args.to_json(), timesteps=t, keep=args.keep_checkpoints,
                                extra={"wall_s": state["wall_before"] + time.perf_counter() - state["t0"]})
                self.next_ckpt = (t // ckpt_every + 1) * ckpt_every
            if self.next_eval > 0 and t >= self.next_eval:
                _log_eval(args, state, self.model, self.logger)
                self.next_eval = (t // eval_every + 1) * eval_every

        def _on_step(self) -> bool:
            return True

    return CallbackList([Boundary()])


def current_policy(args: TrainArgs, state: dict[str, Any], model: Any, env: Any) -> Any:
    """The model being trained, wrapped as a controller for ``env``."""
    from training.sb3_policy import Normalizer, SB3Policy

    return SB3Policy.from_model(model, args.algo, state["layout"], Normalizer.from_vec_normalize(state["vn"]),
                                env)


def _log_eval(args: TrainArgs, state: dict[str, Any], model: Any, logger: Any) -> None:
    from training import report

    seeds = list(range(args.report_seed_offset, args.report_seed_offset + args.eval_seeds))
    first = "adaptive_eval" not in state
    learned = report.evaluate_learned(args, lambda env: current_policy(args, state, model, env),
                                      seeds=seeds, baselines=("adaptive",) if first else ())
    if first:
        state["adaptive_eval"] = learned.pop("adaptive")
    for key in ("final_error", "tracking_ise"):
        logger.record(f"eval/{key}_learned", learned["learned"][key])
        logger.record(f"eval/{key}_adaptive", state["adaptive_eval"][key])
    logger.record("eval/diverged_learned", learned["learned"]["diverged"])
    if args.verbose or not args.progress_bar:
        print(f"[eval t={model.num_timesteps}] final_error learned {learned['learned']['final_error']:.4g} "
              f"adaptive {state['adaptive_eval']['final_error']:.4g}", flush=True)


# ---------------------------------------------------------------------------- training
def train(args: TrainArgs) -> dict[str, Any]:
    """Train (or resume) per ``args``; returns a summary dict (also in ``OUT/train.json``)."""
    args.validate()
    from training.evaluate import check_writable

    # an unwritable --out or a full disk fails here, before any training
    check_writable(args.out_dir, "--out", directory=True, probe_bytes=OUT_PROBE_BYTES)
    if args.framework == "rllib":
        from training.rllib_train import train_rllib

        return train_rllib(args)
    import torch

    from training import checkpoint as ck
    from training.sb3_policy import Normalizer, algo_class, save_bundle

    if args.threads:
        torch.set_num_threads(args.threads)
    out = args.out_dir
    resume_from = ck.latest_checkpoint(out) if args.resume else None
    if args.resume and resume_from is None:
        print(f"consensus-train: no complete checkpoint in {out}; starting from scratch", file=sys.stderr)
    # the scenario and the environments first: a bad --set or option fails before args.json is written
    scenario = train_scenario(args)
    venv, vn, base = make_vec_env(args, scenario)
    out.mkdir(parents=True, exist_ok=True)
    ck.write_json(out / "args.json", args.to_json())
    state: dict[str, Any] = {"vn": vn, "scenario": scenario, "layout": obs_layout(args, base), "t0": 0.0,
                             "wall_before": 0.0}
    done_before = 0
    if resume_from is not None:
        meta = ck.read_meta(resume_from) or {}
        done_before = int(meta["timesteps"])
        state["wall_before"] = float(meta.get("wall_s", 0.0))
        if vn is not None and (resume_from / ck.VECNORM_FILE).is_file():
            from stable_baselines3.common.vec_env import VecNormalize

            loaded = VecNormalize.load(str(resume_from / ck.VECNORM_FILE), vn.venv)
            vn.obs_rms, vn.ret_rms = loaded.obs_rms, loaded.ret_rms
        model = algo_class(args.algo).load(resume_from / ck.MODEL_FILE, env=venv, device=args.device,
                                           tensorboard_log=str(out / "tb") if args.tensorboard else None)
        if (resume_from / ck.REPLAY_FILE).is_file():
            model.load_replay_buffer(resume_from / ck.REPLAY_FILE)
        if model.num_timesteps != done_before:
            raise InvalidParameterError(f"--resume: checkpoint {resume_from} says {done_before} timesteps, "
                                        f"its model {model.num_timesteps}")
        ck.load_rng(resume_from)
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
    save_bundle(out / "final", model=model, algo=args.algo, layout=state["layout"],
                normalizer=Normalizer.from_vec_normalize(vn),
                info={"scenario": args.scenario, "set": args.set, "dt": args.dt,
                      "max_cycles": args.max_cycles, "timesteps": done, "train_command": command_line(args)})
    ck.write_json(out / "train.json", summary)
    venv.close()
    if args.report:
        from training import report

        report.write_report(args, out / "final", summary)
    return summary


def command_line(args: TrainArgs) -> str:
    """A ``consensus-train`` command reproducing ``args`` (non-default flags only)."""
    import shlex

    parts: list[str] = []
    defaults = TrainArgs()
    for f in dataclasses.fields(TrainArgs):
        if f.name in ("resume", "task", "suite"):
            continue
        v, d = getattr(args, f.name), getattr(defaults, f.name)
        if v == d:
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            parts.append(flag if v else "--no-" + f.name.replace("_", "-"))
        elif isinstance(v, list):
            for item in v:
                parts += [flag, str(item)]
        else:
            parts += [flag, str(v)]
    return "consensus-train " + shlex.join(parts)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``consensus-train``."""
    from training.task_runs import train_task_cli

    status = train_task_cli(sys.argv[1:] if argv is None else argv)  # --task <benchmark task>
    if status is not None:
        return status
    try:
        args = parse_args(argv)
        summary = train(args)
    except ConsensusEnvError as exc:
        print(f"consensus-train: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. the disk filled up during training: the checkpoints stay complete
        print(f"consensus-train: error: {exc}; the newest complete checkpoint is kept, continue with "
              f"--resume once fixed", file=sys.stderr)
        return 2
    out = args.out_dir
    print(f"trained {summary['timesteps']} timesteps ({summary['env_steps']} env-steps) in "
          f"{summary['wall_s']:.1f} s: {summary['env_steps_per_s']:.0f} env-steps/s, "
          f"{summary['agent_steps_per_s']:.0f} agent-steps/s; run in {out}")
    if args.report and (out / "report.md").is_file():
        print((out / "report.md").read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
