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
* At the end: ``OUT/policy/`` (the saved policy, :mod:`consensus_env.policies`: safe to load and
  share, ``consensus-eval --policy sb3:OUT``), ``OUT/final/`` (the SB3 bundle, for fine-tuning and
  ``consensus-export``), ``OUT/report.json`` and ``OUT/report.md`` (:mod:`training.report`).

Run directory layout: ``OUT/args.json``, ``OUT/checkpoints/``, ``OUT/tb/`` (TensorBoard),
``OUT/policy/``, ``OUT/final/``, ``OUT/report.{json,md}``. The checkpoints and ``final/`` hold SB3's
``model.zip``, which unpickles when loaded: resume and fine-tune only runs you trust.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.errors import InvalidParameterError
from consensus_env.policies import SavedPolicy, save_policy
from consensus_env.scenarios import Scenario
from consensus_env.suites import get_split, override_strings, train_side
from training import checkpoint as ck
from training import cli
from training.args import (
    TRAIN_DESCRIPTION,
    TrainArgs,
    build_parser,
    command_line,
    read_json,
    train_args_from_json,
    train_scenario,
)
from training.cli import first_line
from training.evaluation.evaluate import bind_for_simulation
from training.evaluation.report import check_splits, evaluate_learned, write_report
from training.export import from_sb3
from training.files import check_writable, write_json
from training.rllib_train import train_rllib
from training.sb3_policy import Normalizer, ObsLayout, algo_class, save_bundle
from training.task_runs import train_task_cli
from training.tasks import get_task
from training.vec import make_centralized_vec_env, make_pad_neighbours, make_reward_floor

PROG = "consensus-train"
#: Bytes the run directory must take (a probe file, written and removed) before training starts.
OUT_PROBE_BYTES = 1 << 20
__all__ = ["TrainArgs", "command_line", "main", "parse_args", "train", "train_scenario"]


def parse_args(argv: Sequence[str] | None = None) -> TrainArgs:
    """:class:`~training.args.TrainArgs` from ``argv``: ``--task NAME`` expands to the task's
    command, then ``argv`` on top; ``--resume DIR`` starts from the run's saved arguments, then the
    flags given; ``--suite NAME`` sets the split's training scenario, overrides and maximum degree."""
    argv = list(sys.argv[1:] if argv is None else argv)
    given = vars(build_parser(TrainArgs, PROG, TRAIN_DESCRIPTION, defaults=False).parse_args(argv))
    defaults = vars(build_parser(TrainArgs, PROG).parse_args([]))
    base: dict[str, Any]
    if given.get("resume"):
        saved = Path(given["resume"]) / "args.json"
        if not saved.is_file():
            raise InvalidParameterError(f"--resume: {given['resume']} holds no args.json of a "
                                        f"consensus-train run")
        base = {**defaults, **vars(train_args_from_json(read_json(saved, "--resume"), f"--resume: {saved}"))}
        base.pop("resume", None)
    elif given.get("task"):
        base = vars(build_parser(TrainArgs, PROG).parse_args(list(get_task(given["task"]).argv)))
        for name in ("set", "heldout_scenario", "heldout_set"):  # lists: the task's, then the given ones
            if name in given:
                given[name] = [*base[name], *given[name]]
    else:
        base = defaults
    if given.get("suite") and not given.get("resume"):  # the split's training side, flags on top
        base["scenario"], overrides = train_side(given["suite"])
        base["set"] = [*base["set"], *override_strings(overrides)]
        if "set" in given:
            given["set"] = [*base["set"], *given["set"]]
        if not given.get("centralized", base["centralized"]):
            base["max_degree"] = get_split(given["suite"]).max_degree
    merged = {**base, **given}
    if given.get("resume"):
        merged["out"] = given["resume"]
    args = TrainArgs(**merged)
    args.validate()
    return args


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
                                 origin={"seed": args.seed, "train_command": command_line(args)}))


def current_policy(args: TrainArgs, state: dict[str, Any], model: Any, env: Any) -> Any:
    """The model being trained, as a controller of the evaluation context ``env``."""
    return bind_for_simulation(saved_policy(args, state, model), env)


def _log_eval(args: TrainArgs, state: dict[str, Any], model: Any, logger: Any) -> None:
    seeds = list(range(args.report_seed_offset, args.report_seed_offset + args.eval_seeds))
    first = "adaptive_eval" not in state
    learned = evaluate_learned(args, lambda env: current_policy(args, state, model, env),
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
    if args.framework == "rllib":
        return train_rllib(args)
    # an unwritable --out, a full disk or a bad held-out split fails here, before any training
    check_writable(args.out_dir, "--out", directory=True, probe_bytes=OUT_PROBE_BYTES)
    if args.report:
        check_splits(args)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    out = args.out_dir
    # the scenario and the environments first: a bad --set or option fails before args.json is written
    scenario = train_scenario(args)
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
                      "max_cycles": args.max_cycles, "timesteps": done, "train_command": command_line(args)})
    final = saved_policy(args, state, model)
    save_policy(out / ck.POLICY_DIR, final.spec, final.weights)
    write_json(out / "train.json", summary)
    venv.close()
    if args.report:
        write_report(args, out / ck.POLICY_DIR, summary)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``consensus-train`` (exit status and one-line errors: :mod:`training.cli`)."""
    status = train_task_cli(sys.argv[1:] if argv is None else argv)  # --task <benchmark task>
    if status is not None:
        return status

    def body() -> None:
        args = parse_args(argv)
        summary = train(args)
        out = args.out_dir
        print(f"trained {summary['timesteps']} timesteps ({summary['env_steps']} env-steps) in "
              f"{summary['wall_s']:.1f} s: {summary['env_steps_per_s']:.0f} env-steps/s, "
              f"{summary['agent_steps_per_s']:.0f} agent-steps/s; run in {out}")
        if args.report and (out / "report.md").is_file():
            print((out / "report.md").read_text(encoding="utf-8"))

    # e.g. the disk filled up during training: the checkpoints stay complete
    return cli.run(PROG, body, os_hint="; the newest complete checkpoint is kept, continue with --resume "
                                       "once fixed")


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
