"""BenchMARL MAPPO / IPPO actors into the safe policy format (:mod:`consensus_env.policies`).

:func:`from_benchmarl` reads the deterministic actor of an experiment trained by
``python -m consensus_env.benchmarl`` (parameter-shared MLP; BenchMARL's ``TanhNormal`` policy:
``squash="tanh"``, the ``--sb3-ppo`` Gaussian: ``"clip"``) and the observation of its task's env;
the runner writes it to ``EXPERIMENT/policy/`` at the end, ``consensus-export benchmarl PATH``
(:mod:`training.export`) from a finished folder. Reading a folder (:func:`load_benchmarl_experiment`)
unpickles its ``config.pkl`` and checkpoint: trusted files only.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from benchmarl.experiment import Experiment
from benchmarl.models.mlp import Mlp
from torchrl.modules import IndependentNormal, TanhNormal

from consensus_env.benchmark import get_task
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import NetworkSpec, PolicySpec, env_observation_spec, library_versions
from consensus_env.policies.exporting import activation_name, as_array, trained_on

#: Packages whose versions the saved policy records.
PACKAGES = ("torch", "benchmarl", "torchrl", "tensordict")
Weights = dict[str, np.ndarray]


def last_checkpoint(folder: str | Path) -> Path:
    """The checkpoint with the most frames in an experiment folder's ``checkpoints/``.

    Raises:
        InvalidParameterError: there is none.
    """
    files = sorted(Path(folder).glob("checkpoints/checkpoint_*.pt"),
                   key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    if not files:
        raise InvalidParameterError(f"policy: no checkpoints/checkpoint_*.pt in {folder}")
    return files[-1]


def load_benchmarl_experiment(path: str | Path) -> Any:
    """The BenchMARL ``Experiment`` of an experiment folder (its latest checkpoint) or a checkpoint
    file, rebuilt by ``Experiment.reload_from_file`` (unpickles ``config.pkl``: trusted files only)."""
    p = Path(path)
    if p.is_file() and p.suffix == ".pt":
        checkpoint = p
    elif p.is_dir():
        checkpoint = last_checkpoint(p)
    else:
        raise InvalidParameterError(f"benchmarl: {path}: no such experiment folder or checkpoint")
    # no logging, evaluation or checkpointing while the policy is only read
    patch = {"loggers": [], "create_json": False, "evaluation": False, "checkpoint_at_end": False,
             "restore_map_location": "cpu", "sampling_device": "cpu", "train_device": "cpu",
             "buffer_device": "cpu"}
    try:
        return Experiment.reload_from_file(str(checkpoint), experiment_patch=patch)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        raise InvalidParameterError(f"benchmarl: {path}: cannot load the experiment ({exc})") from None


_PARAM = re.compile(r"(?:^|\.)params\.(\d+)\.(weight|bias)$")


def from_benchmarl(experiment_or_folder: Any, *, group: str = "agents",
                   origin: Mapping[str, Any] | None = None) -> tuple[PolicySpec, Weights]:
    """The safe-format actor of a BenchMARL MAPPO / IPPO experiment (or its folder or checkpoint:
    :func:`load_benchmarl_experiment`) trained by ``python -m consensus_env.benchmarl``.

    Raises:
        InvalidParameterError: an actor this format cannot represent (per-agent parameters, another
            model or distribution; the message says what).
    """
    experiment = experiment_or_folder
    if isinstance(experiment_or_folder, (str, Path)):
        experiment = load_benchmarl_experiment(experiment_or_folder)
    where = f"benchmarl {experiment.algorithm_name}"
    mlps = [m for m in experiment.policy.modules() if isinstance(m, Mlp)]
    probs = [m for m in experiment.policy.modules() if hasattr(m, "distribution_class")]
    if len(mlps) != 1 or len(probs) != 1:
        raise InvalidParameterError(f"{where}: expected one MLP actor of group {group!r} (MAPPO / IPPO with "
                                    f"model mlp), got {len(mlps)} MLPs")
    mlp, prob = mlps[0], probs[0]
    net = mlp.mlp
    if not getattr(net, "share_params", False) or getattr(mlp, "centralised", False):
        raise InvalidParameterError(f"{where}: only a parameter-shared, decentralised actor is exportable "
                                    f"(share_policy_params=True)")
    mc = experiment.model_config
    if mc.layer_class.__name__ != "Linear" or mc.norm_class is not None:
        raise InvalidParameterError(f"{where}: only Linear layers without normalisation are exportable")
    act = activation_name(mc.activation_class, where)
    layers: dict[int, dict[str, np.ndarray]] = {}
    for key, value in mlp.state_dict().items():
        m = _PARAM.search(key)
        if m and hasattr(value, "shape"):
            layers.setdefault(int(m.group(1)), {})[m.group(2)] = as_array(value)
    order = sorted(layers)
    if not order or any(set(layers[i]) != {"weight", "bias"} or layers[i]["weight"].ndim != 2 for i in order):
        raise InvalidParameterError(f"{where}: unexpected actor parameters {sorted(mlp.state_dict())}")
    weights: Weights = {}
    for k, i in enumerate(order[:-1]):
        weights[f"pre.{k}.weight"], weights[f"pre.{k}.bias"] = layers[i]["weight"], layers[i]["bias"]
    last = layers[order[-1]]
    dist = prob.distribution_class
    kwargs = dict(getattr(prob, "distribution_kwargs", {}) or {})
    if dist is TanhNormal:
        low, high = (np.asarray(as_array(kwargs.get(b, d))) for b, d in (("low", -1.0), ("high", 1.0)))
        if kwargs.get("tanh_loc", False) or not (np.all(low == -1) and np.all(high == 1)):
            raise InvalidParameterError(f"{where}: a TanhNormal other than tanh(loc) on [-1, 1] is not "
                                        f"exportable")
        squash = "tanh"
    elif dist is IndependentNormal:
        squash = "clip"
    else:
        raise InvalidParameterError(f"{where}: distribution {dist.__name__} is not exportable (TanhNormal or "
                                    f"IndependentNormal of MAPPO / IPPO)")
    action_dim = int(experiment.action_spec[group, "action"].shape[-1])
    rows = last["weight"].shape[0]
    if rows not in (action_dim, 2 * action_dim):
        raise InvalidParameterError(f"{where}: the actor outputs {rows} values for {action_dim} actions")
    weights["head.weight"], weights["head.bias"] = last["weight"][:action_dim], last["bias"][:action_dim]
    config = dict(experiment.task.config)
    env = BatchedConsensusEnv(**config)
    observation = env_observation_spec(env)
    size = int(experiment.observation_spec[group, "observation"].shape[-1])
    if size != observation.size:
        raise InvalidParameterError(f"{where}: the actor reads {size} values, the task's env "
                                    f"{observation.size}")
    task = None
    try:
        candidate = get_task(experiment.task.name)
        task = candidate if candidate.make_env_kwargs("learner") == config else None
    except InvalidParameterError:
        pass
    scenario = None if task is not None else {"benchmarl_task": experiment.task.name, **config,
                                              "dt": env.dt, "max_cycles": env.max_cycles}
    network = NetworkSpec(pre=tuple(int(weights[f"pre.{k}.bias"].shape[0]) for k in range(len(order) - 1)),
                          activation=act, squash=squash)
    n = len(experiment.group_map[group])
    spec = PolicySpec(network=network, observation=observation, **trained_on(task, scenario),
                      origin={"framework": "benchmarl", "algo": str(experiment.algorithm_name),
                              "seed": int(experiment.seed), "agent_steps": int(experiment.total_frames) * n,
                              "benchmarl_task": str(experiment.task.name), **(origin or {})},
                      versions=library_versions(*PACKAGES))
    return spec, weights
