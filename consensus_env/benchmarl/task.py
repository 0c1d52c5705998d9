"""The BenchMARL ``TaskClass`` of the consensus tasks, over the native batched TorchRL env.

``make_task("Ring10-v1")`` is a :class:`ConsensusTaskClass` whose environments are
:class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv` with ``num_envs`` rows (BenchMARL's
``*_n_envs_per_worker``), so BenchMARL collects from one vectorised env instead of a
``SerialEnv`` of single envs. One agent group ``"agents"``; continuous actions only; the global
state ``[x, r]`` is the centralised critics' input (MAPPO, MASAC, MADDPG); no action mask.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from benchmarl.environments.common import TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase

from consensus_env.benchmarl.tasks import task_config, task_id
from consensus_env.wrappers.torchrl import GROUP, ConsensusTorchEnv

ENV_NAME = "consensus"


class ConsensusTaskClass(TaskClass):
    """A consensus task for BenchMARL: ``name`` and ``config`` (the env keywords, see
    :func:`consensus_env.benchmarl.tasks.task_config`)."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], EnvBase]:
        config = dict(self.config)

        def make() -> EnvBase:
            env = ConsensusTorchEnv(num_envs=num_envs, device=device, **config)
            env.set_seed(seed)
            return env

        return make

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(env.max_cycles)

    def has_render(self, env: EnvBase) -> bool:
        return False

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return {group: list(agents) for group, agents in env.group_map.items()}

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()
        del spec["state"]
        return spec

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched.clone()

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    @staticmethod
    def env_name() -> str:
        return ENV_NAME


class PettingZooWrapperTaskClass(ConsensusTaskClass):
    """The same task over TorchRL's generic ``PettingZooWrapper`` of
    :func:`consensus_env.parallel_env` (one unbatched env, which BenchMARL runs ``num_envs`` of
    in a ``SerialEnv``): the path a user without this package's TorchRL env takes, kept for
    comparisons (``training.perf.throughput``)."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], EnvBase]:
        from torchrl.envs.libs.pettingzoo import PettingZooWrapper
        from torchrl.envs.utils import MarlGroupMapType

        from consensus_env import parallel_env

        config = dict(self.config)

        def make() -> EnvBase:
            return PettingZooWrapper(parallel_env(**config), return_state=True, use_mask=False,
                                     group_map=MarlGroupMapType.ALL_IN_ONE_GROUP, categorical_actions=False,
                                     seed=seed, device=device)

        return make

    def max_steps(self, env: EnvBase) -> int:
        return int(self.config.get("max_cycles", 1000))

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.observation_spec.clone()
        for key in list(spec[GROUP].keys()):
            if key != "observation":
                del spec[GROUP, key]
        del spec["state"]
        return spec

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec.clone()


def make_task(name: str, **overrides: Any) -> ConsensusTaskClass:
    """The benchmark task ``name`` (:func:`~consensus_env.benchmarl.tasks.list_tasks`, or any
    benchmark task id), its env keywords updated with ``overrides`` (e.g. ``max_cycles=100`` for a
    short run, which is then no longer the task)."""
    return ConsensusTaskClass(name=task_id(name), config={**task_config(name), **overrides})
