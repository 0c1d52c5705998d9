"""BenchMARL MAPPO and IPPO with the PPO details of Stable-Baselines3 (``--sb3-ppo``).

:class:`Sb3MappoConfig` / :class:`Sb3IppoConfig` are BenchMARL algorithm configs (subclasses of
``MappoConfig`` / ``IppoConfig``, used wherever those are) whose algorithms differ from
BenchMARL's in what SB3's ``PPO("MlpPolicy")`` does:

* the advantages of each minibatch are normalised (mean 0, std 1) in the clipped-PPO loss;
* the actor and critic MLPs are initialised orthogonally, as SB3's ``ortho_init``: hidden
  layers gain ``sqrt(2)``, the policy output gain ``0.01``, the value output gain ``1``, biases 0;
* for continuous actions the policy is a Gaussian (not tanh-squashed) whose log-std is one
  state-independent parameter per action dimension, initialised to ``log_std_init`` (SB3's 0.0;
  the benchmark's SB3 learners use ``-1.5``, std 0.22, see :mod:`training.learners`); the actor
  MLP outputs the mean only.

Everything else (GAE, clipping, value loss, the critic's input) is BenchMARL's, set by the
config fields as usual. :func:`sb3_config` turns a BenchMARL ``MappoConfig`` / ``IppoConfig``
into one of these.

We write these because BenchMARL (1.5) builds ``ClipPPOLoss(normalize_advantage=False)``
in MAPPO and IPPO with no option to change it, keeps PyTorch's default layer initialisation with
no option either, and its continuous actors output a state-dependent scale; a subclass of its
algorithm classes (its public extension point) changes exactly these three things.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from benchmarl.algorithms import Ippo, IppoConfig, Mappo, MappoConfig
from benchmarl.algorithms.common import Algorithm, AlgorithmConfig
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torchrl.data import Composite, Unbounded
from torchrl.modules import IndependentNormal, ProbabilisticActor

from consensus_env.errors import InvalidParameterError

#: SB3's ``ActorCriticPolicy`` gains: hidden layers, policy output, value output.
HIDDEN_GAIN = math.sqrt(2)
POLICY_GAIN = 0.01
VALUE_GAIN = 1.0


def orthogonal_init_(module: torch.nn.Module, output_gain: float) -> None:
    """Initialise every weight matrix of ``module`` orthogonally (gain ``sqrt(2)``, the last
    one ``output_gain``) and every bias to 0, in place. Stacked per-agent weights
    (``(n_agents, out, in)``, TorchRL's ``MultiAgentMLP``) get one orthogonal matrix per agent."""
    params = [p for p in module.parameters() if p.requires_grad]
    weights = [p for p in params if p.dim() >= 2]
    with torch.no_grad():
        for i, w in enumerate(weights):
            gain = output_gain if i == len(weights) - 1 else HIDDEN_GAIN
            for matrix in w.reshape(-1, *w.shape[-2:]):
                torch.nn.init.orthogonal_(matrix, gain=gain)
        for p in params:
            if p.dim() == 1:
                p.zero_()


class _Sb3Ppo:
    """What :class:`Sb3Mappo` and :class:`Sb3Ippo` add to BenchMARL's ``Mappo`` / ``Ippo``."""

    def __init__(self, log_std_init: float, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.log_std_init = log_std_init

    def _get_loss(self, group: str, policy_for_loss: Any, continuous: bool) -> Any:
        loss, target = super()._get_loss(group, policy_for_loss, continuous)  # type: ignore[misc]
        loss.normalize_advantage = True
        # statistics over the whole minibatch, every agent's samples together, as SB3 (one
        # policy for all agents); excluding the size-1 value dim changes nothing but tells
        # TorchRL that pooling the agent dim is meant (it warns otherwise)
        loss.normalize_advantage_exclude_dims = (-1,)
        return loss, target

    def get_critic(self, group: str) -> Any:
        critic = super().get_critic(group)  # type: ignore[misc]
        orthogonal_init_(critic, VALUE_GAIN)
        return critic

    def _get_policy_for_loss(self, group: str, model_config: Any, continuous: bool) -> Any:
        algo: Any = self
        if not continuous:
            policy = super()._get_policy_for_loss(group, model_config, continuous)  # type: ignore[misc]
            orthogonal_init_(policy, POLICY_GAIN)
            return policy
        action_spec = algo.action_spec[group, "action"]
        n_agents = len(algo.group_map[group])
        mean = model_config.get_model(
            input_spec=Composite({group: algo.observation_spec[group].clone().to(algo.device)}),
            output_spec=Composite({group: Composite({"loc": Unbounded(shape=action_spec.shape)},
                                                    shape=(n_agents,))}),
            agent_group=group, input_has_agent_dim=True, n_agents=n_agents, centralised=False,
            share_params=algo.experiment_config.share_policy_params, device=algo.device,
            action_spec=algo.action_spec)
        orthogonal_init_(mean, POLICY_GAIN)
        log_std = TensorDictModule(
            AddStateIndependentNormalScale(action_spec.shape[-1:], scale_mapping="exp",
                                           init_value=self.log_std_init, device=algo.device),
            in_keys=[(group, "loc")], out_keys=[(group, "loc"), (group, "scale")])
        return ProbabilisticActor(
            module=TensorDictSequential(mean, log_std), spec=action_spec,
            in_keys=[(group, "loc"), (group, "scale")], out_keys=[(group, "action")],
            distribution_class=IndependentNormal, return_log_prob=True, log_prob_key=(group, "log_prob"))


class Sb3Mappo(_Sb3Ppo, Mappo):
    """BenchMARL's MAPPO with SB3's PPO details (module docstring)."""


class Sb3Ippo(_Sb3Ppo, Ippo):
    """BenchMARL's IPPO with SB3's PPO details (module docstring)."""


@dataclass
class Sb3MappoConfig(MappoConfig):
    """``MappoConfig`` of :class:`Sb3Mappo`; ``log_std_init`` the initial log-std of the actions
    (``use_tanh_normal`` and ``scale_mapping`` are unused: the policy is an unsquashed Gaussian)."""

    log_std_init: float = 0.0

    @staticmethod
    def associated_class() -> type[Algorithm]:
        return Sb3Mappo


@dataclass
class Sb3IppoConfig(IppoConfig):
    """``IppoConfig`` of :class:`Sb3Ippo` (see :class:`Sb3MappoConfig`)."""

    log_std_init: float = 0.0

    @staticmethod
    def associated_class() -> type[Algorithm]:
        return Sb3Ippo


def sb3_config(config: AlgorithmConfig, log_std_init: float = 0.0) -> Sb3MappoConfig | Sb3IppoConfig:
    """The SB3-details config of a BenchMARL ``MappoConfig`` or ``IppoConfig`` (its fields kept,
    ``use_tanh_normal`` False)."""
    fields = {**dataclasses.asdict(config), "use_tanh_normal": False, "log_std_init": log_std_init}
    if isinstance(config, MappoConfig):
        return Sb3MappoConfig(**fields)
    if isinstance(config, IppoConfig):
        return Sb3IppoConfig(**fields)
    raise InvalidParameterError(f"config: must be a MappoConfig or IppoConfig, got {type(config).__name__}")
