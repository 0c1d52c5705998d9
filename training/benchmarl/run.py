"""``python -m training.benchmarl``: one BenchMARL experiment on one benchmark task.

::

    python -m training.benchmarl --algorithm mappo --task Ring10-v1 --seed 0
    consensus-eval --task Ring10-v1 --policy benchmarl:OUT/mappo_ring10-v1_mlp__...
    python -m training.benchmarl --algorithm isac --task SmallWorld20Links-v1 --max-frames 200000 \\
        --set lr=3e-4
    python -m training.benchmarl --algorithm mappo --sb3-ppo --task Ring10TV-v1 --seed 0

Tasks: the benchmark's (``--task ID``, ``consensus-benchmark list``; the task family of
:mod:`consensus_env.benchmarl`): the task's observations, actions, reward and integrator.
``--task-set KEY=VALUE`` changes an env keyword (``max_cycles=20`` for a smoke run); the
experiment is then no longer the task, and its policy is saved as trained on a scenario.

Algorithms: the continuous-action ones of BenchMARL, ``ippo``, ``mappo``, ``masac``, ``maddpg``,
``iddpg``, ``isac``, with their BenchMARL default hyperparameters (``benchmarl/conf/algorithm``)
and the experiment defaults of ``benchmarl/conf/experiment/base_experiment.yaml``, except:
loggers ``csv`` only, no rendering, a checkpoint at the end, and ``--n-envs`` environments
(default: as many as fit whole episodes in one collected batch) in one batched
:class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv`. ``--set KEY=VALUE`` sets any other
``ExperimentConfig`` field, ``--algo-set`` any algorithm field (VALUE a Python literal, a bare
word a string, as every command's ``--set``). ``--sb3-ppo`` (``ippo``, ``mappo``) adds SB3 PPO's
details (:mod:`training.benchmarl.sb3_ppo`; the experiment folder is then ``sb3<algo>_...``).
BenchMARL counts *frames* = environment steps (each of ``n`` agents); agent-steps = frames x n.
The collector is TorchRL's current ``Collector``
(:func:`training.benchmarl.collector.current_collector`).

Output: the experiment folder ``SAVE_FOLDER/<algo>_<task>_mlp__<id>/`` (the task id in lower
case, as BenchMARL writes it) with BenchMARL's csv logs, its marl-eval JSON (``<name>.json``),
``checkpoints/checkpoint_<frames>.pt`` (BenchMARL's format with ``config.pkl``, which unpickle:
resume only trusted runs) and ``policy/``, the saved policy (:mod:`consensus_env.policies`, what
``benchmarl:PATH`` loads; written for the parameter-shared Gaussian actors of MAPPO, IPPO and the
SAC family; an actor the format cannot hold, MADDPG's, is reported and not exported).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from consensus_env.benchmarl.tasks import task_id
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import save_policy
from training import cli
from training.args import check_counts, check_seed, option, parse_overrides
from training.benchmarl.collector import current_collector

PROG = "python -m training.benchmarl"
#: ``--algorithm`` name -> BenchMARL config class name (continuous actions).
ALGORITHMS: dict[str, str] = {"ippo": "IppoConfig", "mappo": "MappoConfig", "masac": "MasacConfig",
                              "maddpg": "MaddpgConfig", "iddpg": "IddpgConfig", "isac": "IsacConfig"}
ON_POLICY = ("ippo", "mappo")
#: ``--sb3-ppo``'s initial log-std: the benchmark's SB3 PPO learner's (std 0.22,
#: :data:`training.learners.SB3_SETTINGS`).
BENCHMARK_LOG_STD_INIT = -1.5


@dataclass
class RunArgs:
    """Train a BenchMARL algorithm on a benchmark task."""

    algorithm: str = option("the algorithm", "mappo", choices=list(ALGORITHMS))
    task: str = option("a benchmark task id (consensus-benchmark list)", "Ring10-v1", metavar="ID")
    seed: int = option("experiment seed (torch, and the env rows: row b gets seed + b)", 0)
    max_frames: int | None = option("environment steps to train for (default: BenchMARL's max_n_frames)",
                                    None)
    frames_per_batch: int | None = option("environment steps collected per iteration (default: BenchMARL's)",
                                          None)
    n_envs: int | None = option("batched environments (default: frames_per_batch // max_cycles, at least 1)",
                                None)
    hidden: list[int] | None = option("hidden layer sizes of the actor and critic MLPs (default: BenchMARL's "
                                      "mlp.yaml)", None, nargs="+")
    device: str = option("sampling and training device", "cpu")
    save_folder: str = option("folder in which the experiment folder is created", ".")
    evaluation_episodes: int = option("episodes per evaluation, one batched env", 10)
    sb3_ppo: bool = option("ippo/mappo with SB3 PPO's details: advantages normalised per minibatch, "
                           "orthogonal init, Gaussian policy with a state-independent log-std "
                           "(training.benchmarl.sb3_ppo)", False)
    log_std_init: float | None = option(f"--sb3-ppo's initial log-std (default {BENCHMARK_LOG_STD_INIT}, the "
                                        "benchmark's SB3 PPO learner's)", None)
    set: list[str] = option("ExperimentConfig fields KEY=VALUE", factory=list, nargs="*",
                            metavar="KEY=VALUE")
    algo_set: list[str] = option("algorithm config fields KEY=VALUE", factory=list, nargs="*",
                                 metavar="KEY=VALUE")
    task_set: list[str] = option("env keywords KEY=VALUE on top of the task's (max_cycles=20 for a smoke "
                                 "run: the experiment is then no longer the task)", factory=list, nargs="*",
                                 metavar="KEY=VALUE")

    def validate(self) -> None:
        task_id(self.task)
        check_seed("--seed", self.seed)
        check_counts(self, ("max_frames", "frames_per_batch", "n_envs", "evaluation_episodes"))
        if self.sb3_ppo and self.algorithm not in ON_POLICY:
            raise InvalidParameterError(f"--sb3-ppo: needs --algorithm one of {list(ON_POLICY)}, "
                                        f"got {self.algorithm!r}")
        if self.log_std_init is not None and not self.sb3_ppo:
            raise InvalidParameterError("--log-std-init: needs --sb3-ppo")


def make_experiment(args: RunArgs, task: Any = None) -> Any:
    """The BenchMARL ``Experiment`` of ``args`` (built, not run); ``task`` (a BenchMARL
    ``TaskClass``) replaces ``args.task`` and ``args.task_set`` when given."""
    import benchmarl.algorithms as algorithms
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from consensus_env.benchmarl.task import make_task

    args.validate()
    if task is None:
        task = make_task(args.task, **parse_overrides(args.task_set, "--task-set"))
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
    for key, value in parse_overrides(args.set).items():
        if not hasattr(config, key):
            raise InvalidParameterError(f"--set: ExperimentConfig has no field {key!r}")
        setattr(config, key, value)
    Path(config.save_folder).mkdir(parents=True, exist_ok=True)
    algo = getattr(algorithms, ALGORITHMS[args.algorithm]).get_from_yaml()
    if args.sb3_ppo:
        from training.benchmarl.sb3_ppo import sb3_config

        algo = sb3_config(algo, BENCHMARK_LOG_STD_INIT if args.log_std_init is None else args.log_std_init)
    for key, value in parse_overrides(args.algo_set, "--algo-set").items():
        if not hasattr(algo, key):
            raise InvalidParameterError(f"--algo-set: {type(algo).__name__} has no field {key!r}")
        setattr(algo, key, value)
    model = MlpConfig.get_from_yaml()
    if args.hidden is not None:
        model.num_cells = list(args.hidden)
    with current_collector():
        return Experiment(task=task, algorithm_config=algo, model_config=model,
                          critic_model_config=dataclasses.replace(model), seed=args.seed, config=config)


def run(args: RunArgs) -> int:
    """Train, then write the saved policy into the experiment folder; prints where everything is."""
    from training.benchmarl.export import from_benchmarl, last_checkpoint

    experiment = make_experiment(args)
    experiment.run()
    folder = Path(experiment.folder_name)
    print(f"experiment: {folder}")
    print(f"checkpoint: {last_checkpoint(folder)} (BenchMARL's: resume and fine-tune trusted runs only)")
    try:
        print(f"policy:     {save_policy(folder / 'policy', *from_benchmarl(experiment))}")
    except InvalidParameterError as exc:  # an actor the format cannot hold (MADDPG's deterministic one)
        print(f"policy:     not exported ({exc})")
        return 0
    print(f"evaluate:   {evaluation_command(args, folder)}")
    return 0


def evaluation_command(args: RunArgs, folder: str | Path) -> str:
    """The ``consensus-eval`` command of a trained experiment: its task's test seeds and normalised
    score."""
    return f"consensus-eval --task {task_id(args.task)} --policy benchmarl:{folder}"


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point (exit status and one-line errors: :mod:`training.cli`)."""
    return cli.main(PROG, RunArgs, run, argv, description=RunArgs.__doc__)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
