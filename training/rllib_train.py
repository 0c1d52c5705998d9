"""``consensus-train --framework rllib``: multi-agent PPO with one shared policy, on Ray.

* RLlib's new API stack (RLModule / Learner / EnvRunner), one RLModule ``"shared"`` that every
  agent maps to (parameter sharing, decentralised execution), over the PettingZoo parallel env
  through :class:`consensus_env.wrappers.rllib.ConsensusMultiAgentEnv` (agent order kept; see
  that module for why RLlib's own PettingZoo wrapper is not used).
* Local Ray by default (``ray.init()`` on this machine); ``--ray-address HOST:PORT`` (or
  ``auto``) joins an existing cluster, where ``--num-envs`` becomes the number of remote
  EnvRunner actors (one environment each).
* ``--timesteps`` counts agent-steps, as with SB3; training runs whole iterations until it is
  reached. Checkpoints: ``OUT/rllib/ckpt_<agent_steps:012d>/`` (``Algorithm.save_to_path`` into a
  temporary directory, then an atomic rename, with a ``meta.json`` written last);
  ``--resume OUT`` restores the newest complete one.
* At the end: ``OUT/policy/`` (the saved policy, :mod:`consensus_env.policies`, exported by
  :func:`training.export.from_rllib`: ``consensus-eval --policy rllib:OUT``), ``OUT/final_rllib/``
  (the shared RLModule in RLlib's checkpoint format, trusted, + its layout), and the same report as
  SB3 (:mod:`training.evaluation.report`).

Requires the ``distributed`` extra (``ray[rllib]``, which pins its own Gymnasium version: use a
separate virtual environment).
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from consensus_env.atomic import atomic_dir
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import save_policy
from training.args import TrainArgs, command_line, parse_overrides, read_json, train_scenario
from training.checkpoint import POLICY_DIR
from training.checkpoint import RLLIB_FINAL_DIR as FINAL_DIR
from training.evaluation.report import check_splits, write_report
from training.export import from_rllib
from training.files import check_writable, write_json
from training.sb3_policy import ObsLayout

POLICY_ID = "shared"
CKPT_DIR = "rllib"
#: Bytes the run directory must take (a probe file, written and removed) before training starts.
OUT_PROBE_BYTES = 1 << 20


def env_config(args: TrainArgs) -> dict[str, Any]:
    """``env_config`` of the RLlib env: ``parallel_env`` keyword arguments (picklable)."""
    cfg: dict[str, Any] = {"scenario": args.scenario, "dt": args.dt, "max_cycles": args.max_cycles,
                           **parse_overrides(args.set)}
    if args.prev_action:
        cfg["prev_action"] = True
    if args.time_feature:
        cfg["time_feature"] = True
    return cfg


def build_config(args: TrainArgs) -> Any:
    """The ``PPOConfig``: one shared policy, PPO hyper-parameters from ``args``."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    from consensus_env.wrappers.rllib import ConsensusMultiAgentEnv

    register_env("consensus_env_ma", lambda cfg: ConsensusMultiAgentEnv(dict(cfg)))
    n = _n_agents(args)
    remote = bool(args.ray_address)
    # RLlib counts the train batch in env-steps (count_steps_by="env_steps"): n_steps per env
    # copy per iteration, i.e. n_steps * num_envs * n agent-steps, as an SB3 rollout
    batch = args.n_steps * args.num_envs
    layers = args.hidden_layers()
    return (
        PPOConfig()
        .environment("consensus_env_ma", env_config=env_config(args))
        .framework("torch")
        .env_runners(num_env_runners=args.num_envs if remote else 0,
                     num_envs_per_env_runner=1 if remote else args.num_envs,
                     rollout_fragment_length="auto")
        .multi_agent(policies={POLICY_ID}, policy_mapping_fn=lambda agent_id, *a, **k: POLICY_ID)
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY_ID: RLModuleSpec(
            model_config={"fcnet_hiddens": layers, "fcnet_activation": "tanh", "vf_share_layers": False})}))
        .training(lr=args.learning_rate, gamma=args.gamma, train_batch_size_per_learner=batch,
                  minibatch_size=args.batch_size or max(batch * n // 8, 1), num_epochs=args.n_epochs,
                  entropy_coeff=args.ent_coef)
        .debugging(seed=args.seed)
        .reporting(metrics_num_episodes_for_smoothing=5)
    )


def _n_agents(args: TrainArgs) -> int:
    return int(train_scenario(args).n_agents)


def _agent_steps(result: dict[str, Any], n: int) -> int:
    runners = result.get("env_runners", {})
    env_steps = runners.get("num_env_steps_sampled_lifetime", result.get("num_env_steps_sampled_lifetime", 0))
    return int(env_steps) * n


def _complete(path: Path) -> dict[str, Any] | None:
    try:
        meta = read_json(path / "meta.json", "meta.json")
        return meta if path.name == f"ckpt_{int(meta['agent_steps']):012d}" else None
    except (InvalidParameterError, KeyError, TypeError, ValueError):
        return None


def latest_rllib_checkpoint(out: Path) -> Path | None:
    root = out / CKPT_DIR
    if not root.is_dir():
        return None
    done = sorted(p for p in root.iterdir() if p.name.startswith("ckpt_") and _complete(p))
    return done[-1] if done else None


def save_rllib_checkpoint(algo: Any, out: Path, agent_steps: int, keep: int, extra: dict[str, Any]) -> Path:
    """``algo.save_to_path`` into a temporary directory, ``meta.json`` last, atomic rename."""
    root = out / CKPT_DIR
    final = root / f"ckpt_{agent_steps:012d}"

    def writer(tmp: Path) -> None:
        algo.save_to_path(str(tmp.resolve()))
        write_json(tmp / "meta.json", {"agent_steps": agent_steps, **extra})

    atomic_dir(final, writer)
    for p in root.glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True)
    done = sorted(p for p in root.iterdir() if p.name.startswith("ckpt_") and _complete(p))
    for p in done[:-keep]:
        shutil.rmtree(p, ignore_errors=True)
    return final


def train_rllib(args: TrainArgs) -> dict[str, Any]:
    """Train multi-agent PPO with RLlib per ``args`` (see the module docstring)."""
    try:
        import ray
    except ImportError:
        raise InvalidParameterError("--framework rllib needs ray[rllib]: pip install "
                                    "'consensus_env[distributed]' (in its own virtual environment)") from None
    if args.centralized or args.algo != "ppo" or args.history > 1 or args.max_degree:
        raise InvalidParameterError("--framework rllib: only --algo ppo with parameter sharing, "
                                    "no --history, no --max-degree")
    # an unwritable --out, a full disk or a bad held-out split fails here, before any training
    check_writable(args.out_dir, "--out", directory=True, probe_bytes=OUT_PROBE_BYTES)
    if args.report:
        check_splits(args)
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "args.json", args.to_json())
    scenario = train_scenario(args)
    n = int(scenario.n_agents)
    if not ray.is_initialized():
        if args.ray_address:
            ray.init(address=args.ray_address, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False, num_cpus=max(os.cpu_count() or 1, 1))
    algo = build_config(args).build_algo()
    resume_from = latest_rllib_checkpoint(out) if args.resume else None
    wall_before = 0.0
    if resume_from is not None:
        algo.restore_from_path(str(resume_from.resolve()))
        meta = _complete(resume_from) or {}
        wall_before = float(meta.get("wall_s", 0.0))
    ckpt_every = args.checkpoint_every or max(args.timesteps // 5, 1)
    done = int((_complete(resume_from) or {}).get("agent_steps", 0)) if resume_from is not None else 0
    next_ckpt = (done // ckpt_every + 1) * ckpt_every
    t0 = time.perf_counter()
    iterations = 0
    last: dict[str, Any] = {}
    while done < args.timesteps:
        last = algo.train()
        iterations += 1
        # lifetime counters are restored with the checkpoint
        done = max(_agent_steps(last, n), done)
        if done >= next_ckpt or done >= args.timesteps:
            save_rllib_checkpoint(algo, out, done, args.keep_checkpoints,
                                  {"wall_s": wall_before + time.perf_counter() - t0})
            next_ckpt = (done // ckpt_every + 1) * ckpt_every
        if args.verbose or not args.progress_bar:
            ret = last.get("env_runners", {}).get("episode_return_mean", float("nan"))
            print(f"[rllib] iteration {iterations}: {done}/{args.timesteps} agent-steps, "
                  f"episode return {ret:.4g}", flush=True)
    wall = wall_before + time.perf_counter() - t0
    module = algo.get_module(POLICY_ID)
    layout = ObsLayout(max_degree=scenario.graph.max_degree, prev_action=args.prev_action,
                       time_feature=args.time_feature, n_agents=n)
    info = {"scenario": args.scenario, "set": args.set, "dt": args.dt, "max_cycles": args.max_cycles}
    export_module(module, out / FINAL_DIR, layout, {**info, "agent_steps": done,
                                                    "train_command": command_line(args)})
    save_policy(out / POLICY_DIR, *from_rllib(module, observation=layout.observation(), scenario=info,
                                              origin={"seed": args.seed, "agent_steps": done}))
    algo.stop()
    env_steps = done // n
    summary = {"framework": "rllib", "timesteps": done, "requested_timesteps": args.timesteps,
               "env_steps": env_steps, "agent_steps": done, "iterations": iterations, "n_agents": n,
               "rows": args.num_envs * n, "wall_s": wall,
               "env_steps_per_s": env_steps / wall if wall > 0 else float("nan"),
               "agent_steps_per_s": done / wall if wall > 0 else float("nan"),
               "resumed_from": None if resume_from is None else resume_from.name,
               "cpu_count": os.cpu_count(), "ray_address": args.ray_address or "local", "torch_threads": 0}
    write_json(out / "train.json", summary)
    if args.report:
        write_report(args, out / POLICY_DIR, summary, prefix="rllib")
    return summary


def export_module(module: Any, path: Path, layout: ObsLayout, info: dict[str, Any]) -> Path:
    """Write the shared RLModule (RLlib's checkpoint format, trusted) and its ``policy.json`` (the
    layout, format 1: what ``consensus-export rllib OUT`` reads) into directory ``path`` atomically."""
    def writer(tmp: Path) -> None:
        module.save_to_path(str((tmp / "module").resolve()))
        write_json(tmp / "policy.json", {"format": 1, "framework": "rllib", "algo": "ppo",
                                         "layout": asdict(layout), **info})

    return atomic_dir(path, writer)
