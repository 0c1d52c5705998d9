"""A trained BenchMARL experiment as a policy of the evaluation (``consensus-eval --policy benchmarl:PATH``).

``PATH`` is an experiment folder written by ``python -m consensus_env.benchmarl`` (its latest
``checkpoints/checkpoint_*.pt`` is loaded) or one checkpoint file. BenchMARL rebuilds the
experiment from the folder's ``config.pkl`` and the checkpoint
(``Experiment.reload_from_file``); :class:`BenchMARLPolicy` then runs its policy with
deterministic actions (BenchMARL's evaluation mode: the mean of PPO's and SAC's Gaussians, no
exploration noise for DDPG).

Rows are agents, as for every controller (:mod:`baselines.base`): ``predict(obs (B n, S))`` ->
``(B n, 1)``. The policy acts on the ``n`` agents and the observation layout it was trained on:
the evaluated scenario must have that many agents and the same observation size.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.benchmarl.run import last_checkpoint
from consensus_env.errors import InvalidParameterError

PREFIX = "benchmarl"


class BenchMARLPolicy:
    """A BenchMARL policy module as a controller: ``reset()`` and SB3-style ``predict``.

    Args:
        module: the experiment's policy (a TensorDict module reading ``("agents", "observation")``
            ``(B, n, S)`` and writing ``("agents", "action")`` ``(B, n, 1)``).
        n_agents, obs_size: what the module was trained on.
        info: where it came from (algorithm, task, checkpoint), for reports.
    """

    def __init__(self, module: Any, n_agents: int, obs_size: int, info: dict[str, Any] | None = None) -> None:
        self.module = module
        self.n_agents = int(n_agents)
        self.obs_size = int(obs_size)
        self.info = dict(info or {})

    def reset(self) -> None:
        """Stateless (an MLP policy): nothing to clear."""

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], None]:
        """Actions ``(B n, 1)`` in ``[-1, 1]`` for local observations ``(B n, S)``."""
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        obs = np.asarray(observation, dtype=np.float32)
        n, s = self.n_agents, self.obs_size
        if obs.ndim != 2 or obs.shape[1] != s or obs.shape[0] % n:
            raise InvalidParameterError(f"policy: benchmarl: observations must be (B * {n}, {s}), "
                                        f"got {obs.shape}")
        b = obs.shape[0] // n
        td = TensorDict({"agents": TensorDict({"observation": torch.from_numpy(obs).reshape(b, n, s)},
                                              batch_size=(b, n))}, batch_size=(b,))
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with torch.no_grad(), set_exploration_type(mode):
            action = self.module(td).get(("agents", "action"))
        a = action.detach().cpu().numpy().reshape(b * n, 1)
        return np.clip(a, -1.0, 1.0).astype(np.float32), None


def resolve_checkpoint(path: str | Path) -> Path:
    """The checkpoint file of ``path``: itself if a ``.pt`` file, else the folder's latest."""
    p = Path(path)
    if p.is_file() and p.suffix == ".pt":
        return p
    if not p.is_dir():
        raise InvalidParameterError(f"policy: {PREFIX}:{path}: no such experiment folder or checkpoint")
    return last_checkpoint(p)


def load_experiment_policy(path: str | Path) -> BenchMARLPolicy:
    """The policy of the BenchMARL experiment at ``path`` (folder or checkpoint file)."""
    from benchmarl.experiment import Experiment

    checkpoint = resolve_checkpoint(path)
    # no logging, evaluation or checkpointing while the policy is only read
    patch = {"loggers": [], "create_json": False, "evaluation": False, "checkpoint_at_end": False,
             "restore_map_location": "cpu", "sampling_device": "cpu", "train_device": "cpu",
             "buffer_device": "cpu"}
    try:
        experiment = Experiment.reload_from_file(str(checkpoint), experiment_patch=patch)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        raise InvalidParameterError(f"policy: {PREFIX}:{path}: cannot load the experiment ({exc})") from None
    spec = experiment.observation_spec["agents", "observation"]
    n, s = int(spec.shape[-2]), int(spec.shape[-1])
    info = {"algorithm": experiment.algorithm_name, "task": experiment.task.name,
            "checkpoint": str(checkpoint), "frames": experiment.total_frames}
    policy = BenchMARLPolicy(experiment.policy, n, s, info)
    experiment.close()
    return policy


def load_benchmarl_policy(spec: str, env: Any) -> BenchMARLPolicy:
    """The ``benchmarl:PATH`` loader of ``consensus-eval`` (``training.evaluate.POLICY_LOADERS``):
    the experiment's policy, checked against ``env``'s agent count and observation size."""
    prefix, _, path = spec.partition(":")
    if prefix != PREFIX or not path:
        raise InvalidParameterError(f"policy: expected {PREFIX}:PATH, got {spec!r}")
    policy = load_experiment_policy(path)
    n, size = int(env.scenario.n_agents), int(env.observation_builder.size)
    if n != policy.n_agents or size != policy.obs_size:
        raise InvalidParameterError(
            f"policy: {spec} was trained on {policy.n_agents} agents with observations of size "
            f"{policy.obs_size}; the evaluated scenario has {n} agents and size {size} (evaluate it on "
            "the task's scenario, with the same graph and observation options)")
    return policy
