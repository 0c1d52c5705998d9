"""The native Gymnasium vector env: ``B`` centralized episodes in one batched core.

Built by ``gym.make_vec("consensus_env/Consensus-v0", num_envs=B,
vectorization_mode="vector_entry_point", **kwargs)``. One :meth:`step` is one call of the core
for all ``B`` rows (no Python loop over environments); only the resets of finished rows loop,
to draw each row's new episode from that row's own generator.

Autoreset: ``AutoresetMode.NEXT_STEP`` (Gymnasium 1.x's default, in ``metadata``). The step on
which row ``b`` terminates or truncates returns its final observation; on the next ``step``
that row ignores its action, starts a new episode and returns its first observation with
reward 0 and ``terminated = truncated = False``.

Seeding: ``reset(seed=s)`` seeds row ``b`` with ``s + b`` (a list gives one seed per row), so
row ``b`` reproduces, bit for bit, a single ``Consensus-v0`` env after ``reset(seed=s + b)``
under the same actions, its later episodes included.
"""

from __future__ import annotations

from typing import Any, cast

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from consensus_env.checks import brief, check_seed
from consensus_env.envs.engine import BatchedConsensusEnv
from consensus_env.envs.gym_env import stacked_observation_space
from consensus_env.envs.options import check_render_mode
from consensus_env.envs.views import EngineView
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.rewards import mean_over_agents
from consensus_env.scenarios import Scenario


class ConsensusVectorEnv(EngineView, VectorEnv[Any, NDArray[np.float32], NDArray[Any]]):
    """``num_envs`` copies of ``consensus_env/Consensus-v0`` over one :class:`ConsensusCore` of
    batch ``num_envs`` (see the module docstring for autoreset and seeding).

    Observations ``(B, n * S)`` (row ``b`` as the single env's), actions
    ``(B, n)`` in ``[-1, 1]``, rewards ``(B,)`` float64 (the mean of the agents' rewards),
    ``terminated`` / ``truncated`` ``(B,)`` bool. ``infos`` holds arrays ``(B,)`` ``t``,
    ``disagreement``, ``tracking_error``, ``final_error``, ``diverged`` and Gymnasium's
    ``_key`` masks. Other arguments as :class:`~consensus_env.envs.gym_env.ConsensusGymEnv`;
    ``render_mode="rgb_array"`` renders every row (a tuple of frames).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50, "autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(self, num_envs: int = 1, scenario: Scenario | str = "paper-a", *, dt: float = 0.01,
                 max_cycles: int = 1000, render_mode: str | None = None, **options: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise InvalidParameterError(f"num_envs: must be an int >= 1, got {brief(num_envs)}")
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self._engine = eng = BatchedConsensusEnv(scenario, batch_size=int(num_envs), dt=dt,
                                                 max_cycles=max_cycles, where="ConsensusVectorEnv", **options)
        self.num_envs = eng.batch_size
        self.single_observation_space = stacked_observation_space(eng)
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (eng.n,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._all = np.arange(self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._every_row = np.ones(self.num_envs, dtype=bool)  # the infos' masks (copied)
        if self.render_mode is not None:
            eng.enable_history()

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        """Reset every row; ``seed`` int ``s`` seeds row ``b`` with ``s + b``; ``options`` must be
        ``None`` or empty (none are defined)."""
        self._engine.reset_options(options)
        b = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * b
        elif isinstance(seed, (list, tuple)):
            if len(seed) != b:
                raise InvalidParameterError(f"seed: a list of seeds needs one per environment ({b}), "
                                            f"got {len(seed)}")
            seeds = [check_seed(s) for s in seed]
        else:
            s = cast(int, check_seed(seed, also=f" (or a list of {b} such seeds, one per environment)"))
            seeds = [s + i for i in range(b)]
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(s)
        eng = self._engine
        eng.seed_rows(self._all, seeds)
        eng.reset_rows(self._all)
        self._autoreset[:] = False
        return self._observation(), self._infos()

    def step(self, actions: Any) -> tuple[Any, NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_],
                                          dict[str, Any]]:
        eng = self._engine
        a = eng.to_float_array(actions, "actions")
        if a.shape != (self.num_envs, eng.n):
            raise InvalidActionError(
                f"actions: must have shape (num_envs, n_agents) = {(self.num_envs, eng.n)}, got {a.shape}")
        restart = self._autoreset
        restarting = bool(restart.any())
        if restarting:  # the action of a restarting row is ignored (even a non-finite one)
            a = np.where(restart[:, None], 0.0, a)
        # (finite: checked by step_observe, which names the environment row and agent)
        obs, rewards, terminated, truncated, _, _ = eng.step_observe(a)
        reward = mean_over_agents(rewards)
        if restarting:
            rows = np.flatnonzero(restart)
            eng.reset_rows(rows)
            obs[rows] = eng.observe(rows)
            reward[rows] = 0.0
            terminated[rows] = False
            truncated[rows] = False
        self._autoreset = terminated | truncated
        return obs.reshape(self.num_envs, -1), reward, terminated, truncated, self._infos()

    def render(self) -> tuple[Any, ...] | None:
        if self.render_mode is None:
            gymnasium.logger.warn("You are calling render method without specifying any render mode.")
            return None
        return tuple(self._engine.render(b, self.render_mode) for b in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        engine = getattr(self, "_engine", None)  # absent when __init__ raised (then __del__ closes)
        if engine is not None:
            engine.close()

    def _observation(self) -> NDArray[Any]:
        return self._engine.observe().reshape(self.num_envs, -1)

    def _infos(self) -> dict[str, Any]:
        info: dict[str, Any] = self._engine.metrics()
        every = self._every_row  # one fresh mask per key (a copy of a prepared mask: cheaper than np.ones)
        for key in list(info):
            info["_" + key] = every.copy()
        return info
