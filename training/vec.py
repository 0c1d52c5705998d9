"""SB3 VecEnv adapters of the training pipeline (observation re-layout; the centralised view).

Neither touches the dynamics: both only re-arrange what the envs of ``consensus_env`` return.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.policies import relayout


def _padded_space(source: LocalObservation, max_degree: int, space: Any) -> Any:
    import gymnasium

    low = relayout(np.asarray(space.low, dtype=np.float32), source, max_degree)
    high = relayout(np.asarray(space.high, dtype=np.float32), source, max_degree)
    d0 = source.max_degree
    # empty slots read 0 (mask 0): widen the padded slots' bounds to the live ones'
    for k in range(3):
        lo, hi = 3 + k * max_degree, 3 + (k + 1) * max_degree
        if d0 > 0:
            low[lo + d0:hi] = low[lo]
            high[lo + d0:hi] = high[lo]
    return gymnasium.spaces.Box(low, high, dtype=np.float32)


def make_pad_neighbours(venv: Any, source: LocalObservation, max_degree: int) -> Any:
    """Wrap ``venv`` (rows of local observations in ``source``'s layout) so that its
    observations have ``max_degree`` neighbour slots, padded with zeros (mask 0) — what an agent
    with fewer neighbours sees anyway. Lets one model serve graphs of maximum degree
    ``<= max_degree``."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    if max_degree < source.max_degree:
        raise InvalidParameterError(f"--max-degree: must be >= the training graph's maximum degree "
                                    f"{source.max_degree}, got {max_degree}")

    class PadNeighbours(VecEnvWrapper):
        def __init__(self) -> None:
            space = _padded_space(source, max_degree, venv.observation_space)
            super().__init__(venv, observation_space=space)

        def reset(self) -> Any:
            return relayout(np.asarray(self.venv.reset()), source, max_degree)

        def step_wait(self) -> Any:
            obs, rew, done, infos = self.venv.step_wait()
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = relayout(info["terminal_observation"], source, max_degree)
            return relayout(np.asarray(obs), source, max_degree), rew, done, infos

    return PadNeighbours()


def make_centralized_vec_env(num_envs: int, **env_kwargs: Any) -> Any:
    """SB3 ``VecEnv`` over the native Gymnasium vector env ``consensus_env/Consensus-v0``
    (``B`` rows, each the ``n`` stacked local observations, action ``(n,)``): the centralised
    baseline. The env contract (``scenario``, ``dt``, ``max_cycles``, ``u_max``,
    ``observation_builder``, ``core``) is forwarded.

    Autoreset: the vector env uses Gymnasium's ``NEXT_STEP`` mode, SB3 expects the reset
    observation in the same step. When every row ends on the same step (the usual case: all
    episodes start together and truncate at ``max_cycles``) the adapter resets the vector env at
    once, which is exact. When only some rows end (a divergence) their reset observation only
    comes with the next ``step``: the adapter returns the final observation in their place, and
    the next transition of those rows (reward 0, action ignored by the env) is a filler one per
    such episode — a small, documented bias of this baseline only.
    """
    import gymnasium
    from stable_baselines3.common.vec_env import VecEnv


    venv = gymnasium.make_vec("consensus_env/Consensus-v0", num_envs=num_envs,
                              vectorization_mode="vector_entry_point", **env_kwargs)
    inner: Any = venv.unwrapped if hasattr(venv, "unwrapped") else venv

    class CentralizedVecEnv(VecEnv):
        def __init__(self) -> None:
            self.render_mode = None
            super().__init__(num_envs, venv.single_observation_space, venv.single_action_space)
            self._seed: int | None = None
            self._actions: NDArray[Any] | None = None

        # env contract
        scenario = property(lambda self: inner.scenario)
        dt = property(lambda self: inner.dt)
        max_cycles = property(lambda self: inner.max_cycles)
        u_max = property(lambda self: inner.u_max)
        observation_builder = property(lambda self: inner.observation_builder)
        core = property(lambda self: inner.core)

        def seed(self, seed: int | None = None) -> list[int | None]:
            self._seed = seed
            return [None if seed is None else seed + b for b in range(num_envs)]

        def reset(self) -> Any:
            obs, _ = venv.reset(seed=self._seed)
            self._seed = None
            return np.asarray(obs)

        def step_async(self, actions: NDArray[Any]) -> None:
            self._actions = np.asarray(actions, dtype=np.float32).reshape(num_envs, -1)

        def step_wait(self) -> Any:
            obs, rew, term, trunc, _ = venv.step(self._actions)
            obs = np.array(obs)
            done = np.asarray(term) | np.asarray(trunc)
            infos: list[dict[str, Any]] = [{} for _ in range(num_envs)]
            for b in np.flatnonzero(done):
                infos[b] = {"terminal_observation": obs[b].copy(),
                            "TimeLimit.truncated": bool(trunc[b] and not term[b])}
            if done.all():
                obs, _ = venv.reset()
                obs = np.asarray(obs)
            return obs, np.asarray(rew, dtype=np.float32), done, infos

        def close(self) -> None:
            venv.close()

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            return [getattr(self, attr_name)] * len(list(self._get_indices(indices)))

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            setattr(self, attr_name, value)

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
            return [getattr(self, method_name)(*args, **kwargs)] * len(list(self._get_indices(indices)))

        def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
            return [False] * len(list(self._get_indices(indices)))

        def _get_indices(self, indices: Any) -> Any:
            if indices is None:
                return range(num_envs)
            return [indices] if isinstance(indices, int) else indices

    return CentralizedVecEnv()


def make_reward_floor(venv: Any, floor: float, gamma: float, max_cycles: int) -> Any:
    """Bound the training reward from below, without rewarding divergence.

    Every row's reward becomes ``max(r, -floor)``; a row whose episode *terminates* (the
    divergence guard, not the time limit) also gets ``-floor`` for each of the ``k`` steps it
    would still have run, discounted: ``-floor * gamma * (1 - gamma**k) / (1 - gamma)``. So ending
    an episode by diverging is never cheaper than staying at the floor. Without a floor a few
    runaway episodes (``(x - r)^2`` of ``1e10``) dominate the return statistics of VecNormalize
    and drown the signal of the well-controlled ones. Evaluation is unaffected (it reads the
    consensus metrics, not rewards).
    """
    from stable_baselines3.common.vec_env import VecEnvWrapper

    if not (floor > 0 and np.isfinite(floor)):
        raise InvalidParameterError(f"--reward-floor: must be a finite number > 0, got {floor}")

    class RewardFloor(VecEnvWrapper):
        def __init__(self) -> None:
            super().__init__(venv)
            self.steps = np.zeros(self.num_envs, dtype=np.int64)

        def reset(self) -> Any:
            self.steps[:] = 0
            return self.venv.reset()

        def step_wait(self) -> Any:
            obs, rew, done, infos = self.venv.step_wait()
            self.steps += 1
            rew = np.maximum(np.asarray(rew, dtype=np.float64), -floor)
            for i in np.flatnonzero(done):
                if not infos[i].get("TimeLimit.truncated", False):
                    k = max(int(max_cycles - self.steps[i]), 0)
                    rew[i] -= floor * gamma * (1.0 - gamma**k) / (1.0 - gamma) if gamma < 1 else floor * k
                self.steps[i] = 0
            return obs, rew.astype(np.float32), done, infos

    return RewardFloor()
