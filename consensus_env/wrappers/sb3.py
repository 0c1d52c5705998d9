"""Stable-Baselines3 parameter sharing: one ``VecEnv`` row per (environment, agent).

:class:`SharedPolicyVecEnv` runs ``B`` episodes of the PettingZoo env's problem in one batched
core and presents its ``B * n`` agents to SB3 as ``B * n`` single-agent rows, so one policy
(``PPO("MlpPolicy", venv)``) is shared by every agent. Row ``b * n + i`` is agent ``i`` of
environment ``b``; its observation is that agent's local observation, its action that agent's
``Box(-1, 1, (1,))`` action, its reward that agent's reward.

We do not use SuperSuit's generic adapter (``pettingzoo_env_to_vec_env_v1`` +
``concat_vec_envs_v1``), because it mishandles both truncation and seeding:

* truncation: it reports ``done = terminated or truncated`` without
  ``info["TimeLimit.truncated"]``, so SB3 does not bootstrap the value at the ``max_cycles``
  time limit and treats it as a true end (PettingZoo issue #1126), and it long had no
  ``terminal_observation`` at all (SuperSuit PR #233);
* seeding: its seed goes through generic per-copy plumbing and its own internal resets, not
  ``reset(seed=s + b)`` of each environment, so environment ``b`` is not reproducible from the
  seed (see the seeding discussion in SuperSuit PR #233).

This adapter does both: ``seed(s)`` gives environment ``b`` the seed ``s + b`` (the same
episodes as ``consensus_v0.parallel_env().reset(seed=s + b)``), and a finished environment's
rows get ``infos[row]["terminal_observation"]`` (the final observation) and
``infos[row]["TimeLimit.truncated"]`` (True at the time limit, False on divergence) before
being reset in the same step, as SB3's own VecEnvs do.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from types import MappingProxyType
from typing import Any, cast

import gymnasium
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from consensus_env.checks import brief, check_seed, is_integer
from consensus_env.envs.engine import KERNEL_DTYPES, BatchedConsensusEnv
from consensus_env.envs.options import check_render_mode
from consensus_env.envs.views import EngineView
from consensus_env.errors import InvalidActionError, InvalidParameterError, UnknownAttributeError
from consensus_env.scenarios import Scenario

# The info of a row whose episode goes on: one shared *read-only* empty mapping, so a step
# builds no per-agent dicts (``[EMPTY_INFO] * rows`` is one C-level list repeat).
EMPTY_INFO: Any = MappingProxyType({})


class SharedPolicyVecEnv(EngineView, VecEnv):
    """SB3 ``VecEnv`` with ``num_envs * n_agents`` rows over one batched core (no loop over agents).

    Args:
        num_envs: ``B``, the number of independent environments (episodes run in parallel).
        scenario, dt, max_cycles, render_mode, **options: as
            :func:`consensus_env.parallel_env` (``render_mode`` ``None`` or ``"rgb_array"``).

    Attributes: ``num_envs`` is SB3's row count ``B * n``; ``batch_size`` is ``B``;
    ``n_agents`` is ``n``; plus the env contract (``scenario``, ``dt``, ``max_cycles``,
    ``u_max``, ``observation_builder``, ``core``).

    Step: ``actions (B * n, 1)`` (or ``(B * n,)``) in ``[-1, 1]``; returns observations
    ``(B * n, S)``, rewards ``(B * n,)`` float32, dones ``(B * n,)`` (in a step in which no
    episode ended, one shared read-only all-False array) and ``infos`` (a list of ``B * n``
    mappings; rows whose episode goes on
    share one read-only empty mapping, rows that just finished get a fresh dict with
    ``terminal_observation``, ``TimeLimit.truncated`` and the consensus metrics). Actions of the
    wrong shape or type raise :class:`~consensus_env.errors.InvalidActionError` in
    ``step_async``; a non-finite one (found in the compiled step's pass) in ``step_wait``, before
    any state changes. ``step`` is one call (no hand-over through ``step_async``).
    """

    def __init__(self, num_envs: int = 1, scenario: Scenario | str = "paper-a", *, dt: float = 0.01,
                 max_cycles: int = 1000, render_mode: str | None = None, **options: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise InvalidParameterError(f"num_envs: must be an int >= 1, got {brief(num_envs)}")
        self.render_mode = check_render_mode(render_mode, ["rgb_array"])
        self._engine = eng = BatchedConsensusEnv(scenario, batch_size=int(num_envs), dt=dt,
                                                 max_cycles=max_cycles, where="SharedPolicyVecEnv",
                                                 reward_dtype=np.float32, agent_rows=True, **options)
        self.batch_size = eng.batch_size
        self.n_agents = eng.n
        self._rows = eng.batch_size * eng.n
        self._all = np.arange(eng.batch_size)
        self._env_seeds: list[int | None] = [None] * eng.batch_size
        self._actions: NDArray[Any] | None = None
        self._shape = (self._rows, 1)
        # the dones of a step in which no episode ended (nearly every step): one shared read-only
        # all-False array, not a fresh one per step (SB3 and its wrappers only read dones)
        self._no_dones = np.zeros(self._rows, np.bool_)
        self._no_dones.flags.writeable = False
        if render_mode is not None:
            eng.enable_history()
        super().__init__(self._rows, eng.agent_observation_space, eng.new_agent_action_space())

    def __setstate__(self, state: dict[str, Any]) -> None:
        """A copy or an unpickled adapter: its shared all-False dones read-only again (copies of
        arrays are writeable)."""
        self.__dict__.update(state)
        self._no_dones.flags.writeable = False

    # ------------------------------------------------------------------ seeding and reset
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed environment ``b`` with ``seed + b`` at the next :meth:`reset` (a random base
        seed if ``None``); returns the ``B`` per-environment seeds."""
        if seed is None:
            # the legacy global generator, as SB3's own VecEnv.seed: set_random_seed() fixes it
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))  # noqa: NPY002
        base = cast(int, check_seed(seed))  # (None: drawn above)
        self._env_seeds = [base + b for b in range(self.batch_size)]
        return list(self._env_seeds)

    def reset(self) -> Any:
        eng = self._engine
        eng.seed_rows(self._all, self._env_seeds)
        self._env_seeds = [None] * self.batch_size
        self._reset_seeds()
        self._reset_options()
        eng.reset_rows(self._all)
        self.reset_infos = [{} for _ in range(self._rows)]
        return eng.observe().reshape(self._rows, -1)

    # ------------------------------------------------------------------ step
    def step(self, actions: NDArray[Any]) -> VecEnvStepReturn:
        """``step_async`` + ``step_wait`` in one call (what SB3's algorithms call)."""
        return self._step(self._checked(actions))

    def step_async(self, actions: NDArray[Any]) -> None:
        self._actions = self._checked(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise InvalidActionError("step_wait: call step_async(actions) first")
        a, self._actions = self._actions, None
        return self._step(a)

    def _checked(self, actions: NDArray[Any]) -> NDArray[Any]:
        """``(B * n, 1)`` or ``(B * n,)`` real actions, in their dtype (SB3's float32 is read as it
        is; finite: checked by the step; the engine reads them by agent row)."""
        if type(actions) is np.ndarray and actions.shape == self._shape and actions.dtype in KERNEL_DTYPES:
            return actions  # SB3's own (B * n, 1) float32 actions: nothing more to check
        a = self._engine.real_array(actions, "actions")
        if a.shape != self._shape and a.shape != (self._rows,):
            raise InvalidActionError(
                f"actions: must have shape (num_envs * n_agents, 1) = ({self._rows}, 1), got {a.shape}")
        return a

    def _step(self, a: NDArray[Any]) -> VecEnvStepReturn:
        eng = self._engine
        # (agent rows: obs (B n, S), float32 rewards (B n,))
        obs, rew, terminated, truncated, done, any_done = eng.step_observe(a)
        infos: list[Any] = [EMPTY_INFO] * self._rows
        if not any_done:
            return obs, rew, self._no_dones, infos
        rows = np.flatnonzero(done)
        by_env = obs.reshape(self.batch_size, self.n_agents, -1)  # (a view)
        final = list(by_env[rows].reshape(-1, obs.shape[-1]).copy())  # (k n) rows
        metrics = eng.metrics(rows)
        eng.reset_rows(rows)
        by_env[rows] = eng.observe(rows)
        # what SuperSuit's generic adapter gets wrong (module docstring): the true final
        # observation, and TimeLimit.truncated so that SB3 bootstraps at the time limit
        time_limit = truncated & ~terminated
        n = self.n_agents
        for k, b in enumerate(rows.tolist()):  # finished environments only
            base = {key: v[k].item() for key, v in metrics.items()}
            base["TimeLimit.truncated"] = bool(time_limit[b])
            for i in range(n):
                infos[b * n + i] = {**base, "terminal_observation": final[k * n + i]}
        return obs, rew, done.repeat(n), infos

    # ------------------------------------------------------------------ VecEnv plumbing
    def close(self) -> None:
        self._engine.close()

    def get_images(self) -> Sequence[NDArray[Any] | None]:
        """One frame per environment (not per row) in ``rgb_array`` mode."""
        if self.render_mode is None:
            return [None] * self.batch_size
        return [self._engine.render(b, self.render_mode) for b in range(self.batch_size)]

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        """The rows ``indices`` names (SB3's ``VecEnvIndices``: ``None`` for all, an int, or an
        iterable of ints), each in ``0..num_envs-1``; else InvalidParameterError naming ``indices``."""
        rows = list(self._get_indices(indices))
        bad = [i for i in rows if not is_integer(i) or not 0 <= i < self._rows]
        if bad:
            raise InvalidParameterError(f"indices: must be None, an int or a sequence of ints in "
                                        f"0..{self._rows - 1} (rows: num_envs * n_agents), "
                                        f"got {brief(indices)}")
        return [int(i) for i in rows]

    def _get_indices(self, indices: VecEnvIndices) -> Iterable[Any]:
        if indices is None:
            return range(self._rows)
        if is_integer(indices) or not isinstance(indices, Iterable) or isinstance(indices, (str, bytes)):
            return [indices]
        return indices

    def _named(self, name: Any, what: str) -> Any:
        """``getattr(self, name)``, or UnknownAttributeError naming ``what`` (``attr_name`` /
        ``method_name``) and ``name``."""
        if not isinstance(name, str):
            raise UnknownAttributeError(f"{what}: must be a str, got {brief(name)}")
        try:
            return getattr(self, name)
        except AttributeError:
            raise UnknownAttributeError(f"{what}: {name!r} is not an attribute of {type(self).__name__}"
                                        ) from None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attributes are shared by all rows (one engine): the value repeated per row."""
        rows = self._indices(indices)
        return [self._named(attr_name, "attr_name")] * len(rows)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set a shared attribute (e.g. ``max_cycles``); only for all rows at once."""
        if len(self._indices(indices)) != self._rows:
            raise InvalidParameterError(f"indices: {attr_name} is shared by all rows; set it for all of them")
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        rows = self._indices(indices)
        method = self._named(method_name, "method_name")
        if not callable(method):
            raise UnknownAttributeError(f"method_name: {method_name!r} is not a method of "
                                        f"{type(self).__name__} (an attribute: read it with get_attr)")
        result = method(*method_args, **method_kwargs)
        return [result] * len(rows)

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper[Any, Any, Any, Any]],
                       indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._indices(indices))
