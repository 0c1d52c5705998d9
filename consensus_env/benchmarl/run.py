"""``python -m consensus_env.benchmarl``: one BenchMARL experiment on one consensus task.

::

    python -m consensus_env.benchmarl --algorithm mappo --task time-varying --seed 0
    python -m consensus_env.benchmarl --algorithm isac --task links-markov --max-frames 200000 \\
        --set lr=3e-4 --task-set n_agents=20
    consensus-eval --scenario time-varying --policy adaptive benchmarl:OUT/mappo_time-varying_mlp__...
    python -m consensus_env.benchmarl --algorithm ippo --task Ring10-v1 --seed 0
    consensus-eval --task Ring10-v1 --policy benchmarl:OUT/ippo_ring10-v1_mlp__...
    python -m consensus_env.benchmarl --algorithm mappo --sb3-ppo --task time-varying --seed 0

Tasks: the shipped YAML tasks (:func:`~consensus_env.benchmarl.tasks.list_tasks`), the v1
benchmark tasks among them with the benchmark's observations, reward and integrator.

Algorithms: the continuous-action ones of BenchMARL, ``ippo``, ``mappo``, ``masac``, ``maddpg``,
``iddpg``, ``isac``, with their BenchMARL default hyperparameters (``benchmarl/conf/algorithm``)
and the experiment defaults of ``benchmarl/conf/experiment/base_experiment.yaml``, except:
loggers ``csv`` only, no rendering, a checkpoint at the end (what ``benchmarl:PATH`` loads), and
``--n-envs`` environments (default: as many as fit whole episodes in one collected batch) in one
batched :class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv`. ``--set KEY=VALUE`` sets any
other ``ExperimentConfig`` field, ``--algo-set`` any algorithm field, ``--task-set`` any env
keyword (VALUE a Python literal). ``--sb3-ppo`` (``ippo``, ``mappo``) adds SB3 PPO's details
(:mod:`consensus_env.benchmarl.sb3_ppo`; the experiment folder is then ``sb3<algo>_...``).
BenchMARL counts *frames* = environment steps (each of ``n`` agents); agent-steps = frames x n.

Output: the experiment folder ``SAVE_FOLDER/<algo>_<task>_mlp__<id>/`` (the task name in lower
case, as BenchMARL writes it) with BenchMARL's csv logs, its marl-eval JSON (``<name>.json``),
``checkpoints/checkpoint_<frames>.pt`` (BenchMARL's format with ``config.pkl``, which unpickle:
resume only trusted runs) and ``policy/``, the saved policy (:mod:`consensus_env.policies`, what
``benchmarl:PATH`` loads; written for the parameter-shared Gaussian actors of MAPPO, IPPO and the
SAC family; an actor the format cannot hold, MADDPG's, is reported and not exported).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from consensus_env.benchmark import get_task
from consensus_env.benchmarl.tasks import list_tasks, task_config
from consensus_env.errors import ConsensusEnvError, InvalidParameterError

#: ``--algorithm`` name -> BenchMARL config class name (continuous actions).
ALGORITHMS: dict[str, str] = {"ippo": "IppoConfig", "mappo": "MappoConfig", "masac": "MasacConfig",
                              "maddpg": "MaddpgConfig", "iddpg": "IddpgConfig", "isac": "IsacConfig"}
ON_POLICY = ("ippo", "mappo")
#: ``--sb3-ppo``'s initial log-std on a v1 benchmark task: the benchmark's SB3 PPO learner's
#: (std 0.22, :data:`training.task_runs.LEARNERS`); elsewhere SB3's default, 0.
BENCHMARK_LOG_STD_INIT = -1.5


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass
class RunArgs:
    """The arguments of ``python -m consensus_env.benchmarl`` (one field per flag; the metadata
    holds the ``--help`` text)."""

    algorithm: str = field(default="mappo", metadata=_help("one of " + ", ".join(ALGORITHMS)))
    task: str = field(default="time-varying", metadata=_help(
        "a task of consensus_env.benchmarl.list_tasks() or a benchmark task (default time-varying)"))
    seed: int = field(default=0, metadata=_help(
        "experiment seed (torch, and the env rows: row b gets seed + b)"))
    max_frames: int | None = field(default=None, metadata=_help(
        "environment steps to train for (default: BenchMARL's max_n_frames)"))
    frames_per_batch: int | None = field(default=None, metadata=_help(
        "environment steps collected per iteration (default: BenchMARL's)"))
    n_envs: int | None = field(default=None, metadata=_help(
        "batched environments (default: frames_per_batch // max_cycles, at least 1)"))
    hidden: list[int] | None = field(default=None, metadata=_help(
        "hidden layer sizes of the actor and critic MLPs (default: BenchMARL's mlp.yaml)"))
    device: str = field(default="cpu", metadata=_help("sampling and training device (default cpu)"))
    save_folder: str = field(default=".", metadata=_help(
        "folder in which the experiment folder is created (default .)"))
    evaluation_episodes: int = field(default=10, metadata=_help(
        "episodes per evaluation, one batched env (default 10)"))
    sb3_ppo: bool = field(default=False, metadata=_help(
        "ippo/mappo with SB3 PPO's details: advantages normalised per minibatch, orthogonal init, "
        "Gaussian policy with a state-independent log-std (consensus_env.benchmarl.sb3_ppo)"))
    log_std_init: float | None = field(default=None, metadata=_help(
        f"--sb3-ppo's initial log-std (default {BENCHMARK_LOG_STD_INIT} on a v1 benchmark task, else 0)"))
    set: list[str] = field(default_factory=list, metadata=_help("ExperimentConfig fields KEY=VALUE"))
    algo_set: list[str] = field(default_factory=list, metadata=_help("algorithm config fields KEY=VALUE"))
    task_set: list[str] = field(default_factory=list, metadata=_help(
        "env keywords KEY=VALUE (scenario overrides, max_cycles, reward, ...)"))


def parse_items(flag: str, items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` items as a dict; VALUE is a Python literal, else the bare string."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise InvalidParameterError(f"{flag}: expected KEY=VALUE, got {item!r}")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m consensus_env.benchmarl",
                                description="Train a BenchMARL algorithm on a consensus task.",
                                epilog="shipped tasks: " + ", ".join(list_tasks()))
    kinds: dict[str, dict[str, Any]] = {
        "algorithm": {"choices": list(ALGORITHMS)}, "hidden": {"nargs": "+", "type": int},
        "set": {"nargs": "*", "metavar": "KEY=VALUE"}, "algo_set": {"nargs": "*", "metavar": "KEY=VALUE"},
        "task_set": {"nargs": "*", "metavar": "KEY=VALUE"}, "seed": {"type": int},
        "max_frames": {"type": int}, "frames_per_batch": {"type": int}, "n_envs": {"type": int},
        "evaluation_episodes": {"type": int}, "sb3_ppo": {"action": "store_true"},
        "log_std_init": {"type": float}}
    for f in dataclasses.fields(RunArgs):
        default = [] if f.default is dataclasses.MISSING else f.default
        p.add_argument("--" + f.name.replace("_", "-"), default=default, help=f.metadata["help"],
                       **kinds.get(f.name, {}))
    return p


def make_experiment(args: RunArgs, task: Any = None) -> Any:
    """The BenchMARL ``Experiment`` of ``args`` (built, not run); ``task`` (a BenchMARL
    ``TaskClass``) replaces ``args.task`` and ``args.task_set`` when given."""
    import benchmarl.algorithms as algorithms
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from consensus_env.benchmarl.task import make_task

    if args.algorithm not in ALGORITHMS:
        raise InvalidParameterError(f"algorithm: must be one of {list(ALGORITHMS)}, got {args.algorithm!r}")
    if task is None:
        task = make_task(args.task, **parse_items("--task-set", args.task_set))
    on_policy = args.algorithm in ON_POLICY
    prefix = "on_policy" if on_policy else "off_policy"
    config = ExperimentConfig.get_from_yaml()
    config.sampling_device = config.train_device = args.device
    config.loggers = ["csv"]
    config.render = False
    config.checkpoint_at_end = True
    config.keep_checkpoints_num = 1
    config.evaluation_episodes = args.evaluation_episodes
    config.save_folder = str(Path(args.save_folder).resolve())
    if args.max_frames is not None:
        config.max_n_frames = args.max_frames
    if args.frames_per_batch is not None:
        setattr(config, f"{prefix}_collected_frames_per_batch", args.frames_per_batch)
    batch = getattr(config, f"{prefix}_collected_frames_per_batch")
    max_cycles = int(task.config.get("max_cycles", 1000))
    setattr(config, f"{prefix}_n_envs_per_worker", args.n_envs or max(1, batch // max_cycles))
    # BenchMARL needs the evaluation interval to be a multiple of the batch
    config.evaluation_interval = batch * max(1, round(config.evaluation_interval / batch))
    for key, value in parse_items("--set", args.set).items():
        if not hasattr(config, key):
            raise InvalidParameterError(f"--set: ExperimentConfig has no field {key!r}")
        setattr(config, key, value)
    Path(config.save_folder).mkdir(parents=True, exist_ok=True)
    algo = getattr(algorithms, ALGORITHMS[args.algorithm]).get_from_yaml()
    if args.sb3_ppo:
        from consensus_env.benchmarl.sb3_ppo import sb3_config

        if args.algorithm not in ON_POLICY:
            raise InvalidParameterError(f"--sb3-ppo: needs --algorithm one of {list(ON_POLICY)}, "
                                        f"got {args.algorithm!r}")
        log_std = default_log_std(args.task) if args.log_std_init is None else args.log_std_init
        algo = sb3_config(algo, log_std)
    elif args.log_std_init is not None:
        raise InvalidParameterError("--log-std-init: needs --sb3-ppo")
    for key, value in parse_items("--algo-set", args.algo_set).items():
        if not hasattr(algo, key):
            raise InvalidParameterError(f"--algo-set: {type(algo).__name__} has no field {key!r}")
        setattr(algo, key, value)
    model = MlpConfig.get_from_yaml()
    if args.hidden is not None:
        model.num_cells = list(args.hidden)
    return Experiment(task=task, algorithm_config=algo, model_config=model,
                      critic_model_config=dataclasses.replace(model), seed=args.seed, config=config)


def default_log_std(name: str) -> float:
    """``--sb3-ppo``'s initial log-std on task ``name`` (:data:`BENCHMARK_LOG_STD_INIT` on a
    benchmark task, SB3's 0 elsewhere)."""
    try:
        get_task(name)
    except InvalidParameterError:
        return 0.0
    return BENCHMARK_LOG_STD_INIT


def main(argv: Sequence[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    args = RunArgs(**vars(ns))
    try:
        experiment = make_experiment(args)
    except ConsensusEnvError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    experiment.run()
    from consensus_env.benchmarl.export import from_benchmarl, last_checkpoint
    from consensus_env.policies import save_policy

    folder = Path(experiment.folder_name)
    print(f"experiment: {folder}")
    print(f"checkpoint: {last_checkpoint(folder)} (BenchMARL's: resume and fine-tune trusted runs only)")
    try:
        print(f"policy:     {save_policy(folder / 'policy', *from_benchmarl(experiment))}")
    except InvalidParameterError as exc:  # an actor the format cannot hold (MADDPG's deterministic one)
        print(f"policy:     not exported ({exc})")
        return 0
    print(f"evaluate:   {evaluation_command(args.task, folder)}")
    return 0


def evaluation_command(name: str, folder: str | Path) -> str:
    """The ``consensus-eval`` command of a trained experiment: ``--task`` for a benchmark task
    (its test seeds and normalised score), ``--scenario`` for a shipped scenario task."""
    try:
        return f"consensus-eval --task {get_task(name).id} --policy benchmarl:{folder}"
    except InvalidParameterError:
        pass
    scenario = task_config(name)["scenario"]
    label = scenario if isinstance(scenario, str) else getattr(scenario, "name", name)
    return f"consensus-eval --scenario {label} --policy benchmarl:{folder}"
