"""BenchMARL policies as controllers: an in-memory policy module, and the ``benchmarl:PATH`` loader.

* :class:`BenchMARLPolicy`: a live BenchMARL policy module (an experiment being trained or timed)
  with deterministic actions (BenchMARL's evaluation mode: the mean of PPO's and SAC's Gaussians,
  no exploration noise for DDPG). Rows are agents, as for every controller
  (:mod:`baselines.base`): ``predict(obs (B n, S))`` -> ``(B n, 1)``, on the ``n`` agents and the
  observation size it was trained on.
* :func:`load_benchmarl_policy`: ``consensus-eval --policy benchmarl:PATH`` loads the saved policy
  (:mod:`consensus_env.policies`) that ``python -m consensus_env.benchmarl`` writes into its
  experiment folder (``PATH/policy/``) or ``consensus-export benchmarl PATH`` writes from one;
  BenchMARL's own checkpoints unpickle and are never read here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.policies import BoundPolicy, load_bound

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


def load_benchmarl_policy(spec: str, env: Any, *, task: Any = None) -> BoundPolicy:
    """The ``benchmarl:PATH`` loader: the saved policy (:mod:`consensus_env.policies`) in ``PATH`` or
    ``PATH/policy/`` bound to ``env``. An experiment folder holding only BenchMARL's checkpoints
    (``config.pkl`` and ``checkpoints/*.pt``, which unpickle) is refused, naming
    ``consensus-export benchmarl PATH``."""
    prefix, _, path = spec.partition(":")
    if prefix != PREFIX or not path:
        raise InvalidParameterError(f"policy: expected {PREFIX}:PATH, got {spec!r}")
    return load_bound(spec, env, task=task)
