"""``simulate``: run one scenario instance under a policy, for control researchers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from consensus_env import metrics
from consensus_env.core import ConsensusCore
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import Scenario, make_scenario

FloatArray = NDArray[np.float64]


@runtime_checkable
class Controller(Protocol):
    """A policy acting on batched local observations (rows = agents), SB3 style."""

    def reset(self) -> None: ...

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[Any], Any]: ...


@dataclass(frozen=True)
class Trajectory:
    """A simulated run. ``t (K+1,)`` in seconds, ``x, r (K+1, n)``, ``u (K, n)`` the held inputs.

    ``diverged`` is True when the divergence guard stopped the run early; the arrays then end
    at the step where it tripped.
    """

    t: FloatArray
    x: FloatArray
    r: FloatArray
    u: FloatArray
    diverged: bool
    dt: float
    scenario: Scenario = field(repr=False)

    def metrics(self, eps: float = 0.01) -> dict[str, float]:
        """The consensus metrics of :mod:`consensus_env.metrics` for this run."""
        x0 = self.x[0]
        return {
            "final_error": float(metrics.final_error(self.x[-1], x0)),
            "disagreement": float(metrics.disagreement(self.x[-1])),
            "tracking_ise": float(metrics.tracking_ise(self.x, self.r, self.t)),
            "time_to_consensus": float(metrics.time_to_consensus(self.x, self.t, x0, eps)),
            "control_effort": float(metrics.control_effort(self.u, self.dt)),
            "diverged": bool(self.diverged),
        }


def num_steps(horizon: float, dt: float) -> int:
    """``K = horizon / dt``, which must be a whole number (to 1e-9 relative)."""
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise InvalidParameterError(f"dt: must be a finite number > 0 seconds, got {dt!r}")
    if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
        raise InvalidParameterError(f"horizon: must be a finite number > 0 seconds, got {horizon!r}")
    k = round(horizon / dt)
    if k < 1 or abs(k * dt - horizon) > 1e-9 * max(1.0, horizon):
        raise InvalidParameterError(
            f"horizon: must be a whole multiple of dt={dt}; got horizon={horizon} "
            f"({horizon / dt:.6g} steps). Use horizon={k * dt:g}."
        )
    return int(k)


def simulate(scenario: Scenario | str, policy: Any = None, *, horizon: float, dt: float,
             seed: int | None = None, method: str = "auto") -> Trajectory:
    """Simulate one instance of ``scenario`` for ``horizon`` seconds in steps of ``dt``.

    Args:
        scenario: a :class:`Scenario` or a registered name.
        policy: ``None`` (zero input), a callable ``policy(t, x, r) -> u`` on physical
            values (``x, r, u`` of shape ``(n,)``, ``u`` clipped to ``+-u_max``), or a
            :class:`Controller` acting on local observations ``(n, obs_dim)`` with actions in
            ``[-1, 1]`` scaled by ``u_max``. A controller with an ``attach(core)`` method is
            given the core first (privileged controllers read the true coefficients from it).
        horizon: seconds; a whole multiple of ``dt``.
        dt: step length in seconds.
        seed: seed of the instance's random draws (coefficients, ``x0``).
        method: the core's integration method.
    """
    sc = make_scenario(scenario) if isinstance(scenario, str) else scenario
    k = num_steps(horizon, dt)
    core = ConsensusCore(sc.graph, batch_size=1, dt=dt, xi=sc.xi_array(), variation=sc.variation,
                         amplitude=sc.amplitude if sc.time_varying else 0.0, method=method,
                         divergence_bound=sc.divergence_bound)
    x0, coeffs = sc.sample(np.random.default_rng(seed))
    core.reset_rows(np.array([0]), x0[None], [coeffs])
    n = sc.n_agents
    obs_builder: LocalObservation | None = None
    if policy is not None and isinstance(policy, Controller):
        obs_builder = LocalObservation(sc.graph, dtype=np.float64)
        if hasattr(policy, "attach"):
            policy.attach(core)
        policy.reset()
    elif policy is not None and not callable(policy):
        raise InvalidParameterError(
            f"policy: must be None, a callable policy(t, x, r) -> u, or a controller with "
            f"reset() and predict(); got {type(policy).__name__}"
        )
    ts = np.zeros(k + 1)
    xs = np.zeros((k + 1, n))
    rs = np.zeros((k + 1, n))
    us = np.zeros((k, n))
    xs[0], rs[0] = core.x[0], core.r[0]
    steps = k
    for step in range(k):
        if policy is None:
            u = np.zeros(n)
        elif obs_builder is not None:
            obs = obs_builder.build(core.x, core.r, t=core.t, horizon=horizon)[0]
            action, _ = policy.predict(obs, deterministic=True)
            u = sc.u_max * np.clip(np.asarray(action, dtype=np.float64).reshape(n), -1.0, 1.0)
        else:
            u = np.clip(np.asarray(policy(float(core.t[0]), core.x[0].copy(), core.r[0].copy()),
                                   dtype=np.float64).reshape(n), -sc.u_max, sc.u_max)
        us[step] = u
        core.step(u[None])
        ts[step + 1], xs[step + 1], rs[step + 1] = core.t[0], core.x[0], core.r[0]
        if core.diverged[0]:
            steps = step + 1
            break
    return Trajectory(t=ts[: steps + 1], x=xs[: steps + 1], r=rs[: steps + 1], u=us[:steps],
                      diverged=bool(core.diverged[0]), dt=float(dt), scenario=sc)
