"""TorchRL: ``B`` consensus episodes as one batched multi-agent ``EnvBase`` (``batch_size=[B]``).

:class:`ConsensusTorchEnv` runs ``B`` episodes in one
:class:`~consensus_env.envs.batched.BatchedConsensusEnv` (one engine call per step for all rows,
no Python loop over environments or agents) and hands its arrays to TorchRL with
``torch.from_numpy`` (no copy on the CPU). The ``n`` agents form one group, ``"agents"``, the
layout of TorchRL's multi-agent envs (VMAS, PettingZoo), so BenchMARL, TorchRL's
``MultiAgentMLP`` and its multi-agent losses use it unchanged.

Keys (``B`` = ``num_envs``, ``n`` agents, ``S`` the local observation size):

| key                                              | shape         | dtype                |
|--------------------------------------------------|---------------|----------------------|
| ``("agents", "observation")``                    | ``(B, n, S)`` | ``obs_dtype`` (f32)  |
| ``("agents", "action")`` (input)                 | ``(B, n, 1)`` | float32 in [-1, 1]   |
| ``("agents", "reward")``                         | ``(B, n, 1)`` | float32              |
| ``("agents", "done" / "terminated" / "truncated")`` | ``(B, n, 1)`` | bool             |
| ``"done"``, ``"terminated"``, ``"truncated"``    | ``(B, 1)``    | bool                 |
| ``"state"`` (for centralised critics)            | ``(B, 2n)``   | ``obs_dtype``        |

Observation, action, reward and episode end are those of the PettingZoo env
(:class:`~consensus_env.envs.consensus_v0.ConsensusParallelEnv`): the same engine. All agents of
a row end together (truncated after ``max_cycles`` steps, terminated when the divergence guard
trips), so the per-agent flags repeat the row's.

Resets: ``reset()`` starts every row; ``reset(td)`` with a ``"_reset"`` mask ``(B, 1)`` (or
``("agents", "_reset")`` ``(B, n, 1)``) starts only the masked rows and returns the current
observations of the others, as TorchRL's partial resets expect; collectors
(``SyncDataCollector``, ``env.rollout(..., break_when_any_done=False)``) reset finished rows this
way right after the step that ended them.

Seeding: ``set_seed(s)`` seeds row ``b`` with ``s + b`` for its next reset and returns ``s + B``,
so row ``b`` reproduces, bit for bit, a single env after ``reset(seed=s + b)`` (and so row ``b``
of the Gymnasium vector env seeded ``s``), its later episodes included; in
``ParallelEnv(k, ...)`` worker ``w`` gets ``s + w B`` and the rows count on across workers.

Devices: the engine runs in numpy on the host. With ``device="cpu"`` (default) every output
tensor shares memory with the engine's fresh output arrays; with another device (``"cuda"``)
outputs are copied to it and actions copied back, one transfer each way per step. With
``backend="torch"`` the core's step runs in torch on ``device`` too
(:mod:`consensus_env.backends.torch`).

Arguments: ``scenario="paper-a"``, ``num_envs=1``, ``dt=0.01``, ``max_cycles=1000``,
``device="cpu"``, and every option and scenario override of
:func:`consensus_env.parallel_env` (``reward``, ``prev_action``, ``time_feature``,
``graph_obs``, ``control_cost``, ``obs_dtype``, ``method``, ``substeps``, ``backend``, ``n_agents``,
``graph``, ``link_model``, ...); unknown keywords raise
:class:`~consensus_env.errors.UnknownParameterError`::

    from consensus_env.wrappers.torchrl import ConsensusTorchEnv
    env = ConsensusTorchEnv("time-varying", num_envs=256, max_cycles=200, n_agents=20)
    td = env.rollout(200)                      # (256, 200) steps of 20 agents

Needs ``torchrl`` (the ``torchrl`` extra).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from consensus_env.checks import brief, check_seed
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.envs.views import EngineView
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.scenarios import Scenario

__all__ = ["GROUP", "ConsensusTorchEnv"]

GROUP = "agents"
_TORCH_DTYPES = {np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64}


class ConsensusTorchEnv(EnvBase, EngineView):
    """``num_envs`` consensus episodes as a TorchRL multi-agent env; see the module docstring.

    Attributes: ``engine`` (the :class:`BatchedConsensusEnv`), ``n_agents``, ``agent_names``,
    ``group_map`` (``{"agents": agent_names}``), ``num_envs``, plus the env contract of the other
    shells (:class:`~consensus_env.envs.views.EngineView`: ``scenario``, ``dt``, ``max_cycles``,
    ``u_max``, ``observation_builder``, ``obs_slices``, ``core``).
    """

    def __init__(self, scenario: Scenario | str = "paper-a", *, num_envs: int = 1, dt: float = 0.01,
                 max_cycles: int = 1000, device: str | torch.device = "cpu", **options: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise InvalidParameterError(f"num_envs: must be an int >= 1, got {brief(num_envs)}")
        dev = _available_device(device)
        if options.get("backend") == "torch":  # the core steps on the env's device
            options = {**options, "device": dev}
        eng = BatchedConsensusEnv(scenario, batch_size=int(num_envs), dt=dt, max_cycles=max_cycles,
                                  where="ConsensusTorchEnv", reward_dtype=np.float32, **options)
        super().__init__(device=dev, batch_size=torch.Size([eng.batch_size]))
        self._engine = eng
        self.num_envs = b = eng.batch_size
        self.n_agents = eng.n
        self.agent_names = list(eng.agents)
        self.group_map = {GROUP: list(eng.agents)}
        self._host = self.device.type == "cpu"
        self._all = np.arange(b)
        self._obs_dtype = _TORCH_DTYPES[eng.options.obs_dtype]
        self._obs: NDArray[Any] | None = None  # the latest observations (B, n, S), handed out as they are
        self._make_specs()

    @property
    def engine(self) -> BatchedConsensusEnv:
        """The :class:`BatchedConsensusEnv` that runs the ``num_envs`` rows."""
        return self._engine

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        eng, b, n, dev = self.engine, self.num_envs, self.n_agents, self.device
        s, dtype = eng.obs_size, self._obs_dtype
        low = torch.as_tensor(eng.obs_low, dtype=dtype).expand(b, n, s).clone()
        high = torch.as_tensor(eng.obs_high, dtype=dtype).expand(b, n, s).clone()
        state_high = torch.as_tensor(eng.state_space.high, dtype=dtype).expand(b, 2 * n).clone()
        self.full_observation_spec = Composite(
            {GROUP: Composite({"observation": Bounded(low, high, (b, n, s), dtype=dtype, device=dev)},
                              shape=(b, n), device=dev),
             "state": Bounded(-state_high, state_high, (b, 2 * n), dtype=dtype, device=dev)},
            shape=(b,), device=dev)
        self.full_action_spec = Composite(
            {GROUP: Composite({"action": Bounded(-1.0, 1.0, (b, n, 1), dtype=torch.float32, device=dev)},
                              shape=(b, n), device=dev)},
            shape=(b,), device=dev)
        self.full_reward_spec = Composite(
            {GROUP: Composite({"reward": Unbounded((b, n, 1), dtype=torch.float32, device=dev)},
                              shape=(b, n), device=dev)},
            shape=(b,), device=dev)

        def flags(*shape: int) -> dict[str, Categorical]:
            return {k: Categorical(2, shape, dtype=torch.bool, device=dev)
                    for k in ("done", "terminated", "truncated")}

        self.full_done_spec = Composite(
            {**flags(b, 1), GROUP: Composite(flags(b, n, 1), shape=(b, n), device=dev)},
            shape=(b,), device=dev)

    # ------------------------------------------------------------------ seeding
    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed row ``b`` with ``seed + b`` at its next reset; returns ``seed + num_envs`` (the
        next env's first seed; ``seed`` itself with ``static_seed``)."""
        self._set_seed(seed)
        if seed is None or static_seed:
            return seed
        return int(seed) + self.num_envs

    def _set_seed(self, seed: int | None) -> None:
        base = check_seed(seed)
        if base is not None:
            self.engine.seed_rows(self._all, [base + b for b in range(self.num_envs)])

    # ------------------------------------------------------------------ reset and step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        eng = self.engine
        rows = self._reset_rows(tensordict)  # (the masks validated: bool, one entry per row / agent)
        if rows is None or self._obs is None:
            eng.reset_rows(self._all)
            obs = eng.observe()
        else:
            eng.reset_rows(rows)
            # a new array: the previous one is the final observation of the finished rows' last step
            obs = self._obs.copy()
            obs[rows] = eng.observe(rows)
        self._obs = obs
        false = torch.zeros((self.num_envs, 1), dtype=torch.bool)
        agent_false = false.expand(self.num_envs, self.n_agents)[..., None]
        td = TensorDict(
            {GROUP: TensorDict({"observation": torch.from_numpy(obs), "done": agent_false,
                                "terminated": agent_false, "truncated": agent_false},
                               batch_size=(self.num_envs, self.n_agents)),
             "state": self._state(), "done": false, "terminated": false, "truncated": false},
            batch_size=self.batch_size)
        return td if self._host else td.to(self.device)

    def _reset_rows(self, tensordict: TensorDictBase | None) -> NDArray[np.intp] | None:
        """The rows a partial reset asks for, or ``None`` for all rows."""
        if tensordict is None:
            return None
        mask = _reset_mask(tensordict.get("_reset", None), "_reset", "(num_envs, 1)", (self.num_envs, 1))
        agent_mask = _reset_mask(tensordict.get((GROUP, "_reset"), None), f"{(GROUP, '_reset')}",
                                 "(num_envs, n_agents, 1)", (self.num_envs, self.n_agents, 1))
        if mask is None and agent_mask is None:
            return None
        m = torch.zeros(self.num_envs, dtype=torch.bool, device=tensordict.device)
        if mask is not None:
            m = m | mask.reshape(self.num_envs, -1).any(-1)
        if agent_mask is not None:
            m = m | agent_mask.reshape(self.num_envs, -1).any(-1)
        m_np = m.cpu().numpy()
        return None if m_np.all() else np.flatnonzero(m_np)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b, n = self.num_envs, self.n_agents
        a_np = _action_array(tensordict.get((GROUP, "action"), None), b, n)
        obs, rewards, terminated, truncated, done, _ = self.engine.step_observe(a_np)
        self._obs = obs
        term_t = torch.from_numpy(terminated)[:, None]
        trunc_t = torch.from_numpy(truncated)[:, None]
        done_t = torch.from_numpy(done)[:, None]
        td = TensorDict(
            {GROUP: TensorDict({"observation": torch.from_numpy(obs),
                                "reward": torch.from_numpy(rewards)[..., None],
                                "done": done_t.expand(b, n)[..., None],
                                "terminated": term_t.expand(b, n)[..., None],
                                "truncated": trunc_t.expand(b, n)[..., None]},
                               batch_size=(b, n)),
             "state": self._state(), "done": done_t, "terminated": term_t, "truncated": trunc_t},
            batch_size=self.batch_size)
        return td if self._host else td.to(self.device)

    def _state(self) -> torch.Tensor:
        """``(B, 2n)`` = ``[x, r]`` of every row, clipped (:meth:`BatchedConsensusEnv.states`, a
        fresh array: the tensor owns it)."""
        return torch.from_numpy(self.engine.states())

    # ------------------------------------------------------------------ metrics, rendering
    def metrics(self) -> dict[str, torch.Tensor]:
        """The engine's consensus metrics of every row (:meth:`BatchedConsensusEnv.metrics`) as
        ``(B,)`` tensors: ``t``, ``disagreement``, ``tracking_error``, ``final_error``, ``diverged``."""
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.engine.metrics().items()}

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.engine.close()
        super().close(raise_if_closed=raise_if_closed)


# ---------------------------------------------------------------------------- input validation
ACTION_KEY = f"{(GROUP, 'action')}"


def _available_device(device: Any) -> torch.device:
    """``device`` as a ``torch.device`` this process can put tensors on, or InvalidParameterError."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise InvalidParameterError(f"device: not a torch device, got {brief(device)}; use 'cpu' or an "
                                    "available accelerator such as 'cuda'") from None
    if dev.type == "meta":
        raise InvalidParameterError("device: 'meta' tensors hold no values; use 'cpu' or an available "
                                    "accelerator such as 'cuda'")
    try:
        torch.empty(1, device=dev)
    except (RuntimeError, AssertionError, ValueError, TypeError) as exc:  # (no CUDA: an AssertionError)
        raise InvalidParameterError(f"device: {str(dev)!r} is not available here ({brief(str(exc))}); use "
                                    "'cpu'") from None
    return dev


def _action_array(action: Any, b: int, n: int) -> NDArray[Any]:
    """The ``("agents", "action")`` entry as a ``(B, n)`` float32 or float64 numpy array (any real
    dtype's values, in float64 unless float32 or float64: what the engine steps), or
    :class:`InvalidActionError` naming the key."""
    if action is None:
        raise InvalidActionError(f"{ACTION_KEY}: missing from the input tensordict; it must hold the actions "
                                 f"of every agent, shape (num_envs, n_agents, 1) = {(b, n, 1)}")
    if not isinstance(action, torch.Tensor):
        raise InvalidActionError(f"{ACTION_KEY}: must be a tensor of real numbers, got {brief(action)}")
    if tuple(action.shape) not in ((b, n, 1), (b, n)):
        raise InvalidActionError(f"{ACTION_KEY}: must have shape (num_envs, n_agents, 1) = "
                                 f"{(b, n, 1)}, got {tuple(action.shape)}")
    dtype = action.dtype
    if dtype is torch.bool or dtype.is_complex:
        raise InvalidActionError(f"{ACTION_KEY}: must be real numbers (int or float), got a tensor of "
                                 f"dtype {dtype}")
    if action.device.type == "meta":
        raise InvalidActionError(f"{ACTION_KEY}: a tensor on the meta device holds no values; pass the "
                                 "actions on the env's device")
    a = action.detach()
    if dtype not in (torch.float32, torch.float64):  # float16, bfloat16, float8, ints: their float64 values
        a = a.to(torch.float64)
    return a.cpu().numpy().reshape(b, n)


def _reset_mask(mask: Any, name: str, layout: str, shape: tuple[int, ...]) -> torch.Tensor | None:
    """A ``_reset`` entry: ``None``, or a bool tensor of ``shape``'s size; else InvalidParameterError
    naming ``name`` and the ``layout`` it must have."""
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor) or mask.dtype is not torch.bool:
        got = f"a tensor of dtype {mask.dtype}" if isinstance(mask, torch.Tensor) else brief(mask)
        raise InvalidParameterError(f"{name}: must be a bool tensor (True: reset that row), got {got}")
    if mask.numel() != math.prod(shape):
        raise InvalidParameterError(f"{name}: must have shape {layout} = {shape}, got {tuple(mask.shape)}")
    return mask
