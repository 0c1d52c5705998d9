"""The paper's distributed adaptive controller, eqs. (6)-(8), and its projection operator.

Control law and update laws (``e_i = x_i - r_i``)::

    u_i        = -k_i e_i - w_i x_i - sum_{j~i} w_ij x_j                       (6)
    dw_i/dt    = gamma_i  Proj(w_i,  x_i e_i)                                    (7)
    dw_ij/dt   = gamma_ij Proj(w_ij, x_j e_i)                                    (8)

(``w`` are the estimates, hats dropped.) Their ideal values, which make the plant follow the
reference model of Remark 2 exactly, are ``w_i* = xi_ii - alpha_i`` and ``w_ij* = beta_ij - xi_ij``
(``xi_ii = sum_j xi_ij``; with unit weights ``d_i - alpha_i`` and ``beta_ij - 1``).

Projection (Pomet & Praly 1992), scalar form applied to every estimate ``theta`` with its
bound ``w_max > 0`` and tolerance ``eps > 0``::

    f(theta)     = ((1 + eps) theta^2 - w_max^2) / (eps w_max^2)
    f'(theta)    = 2 (1 + eps) theta / (eps w_max^2)
    Proj(theta, y) = y (1 - f(theta))   if f(theta) > 0 and y f'(theta) > 0
                   = y                  otherwise

``f <= 0`` is the inner set ``|theta| <= w_max / sqrt(1 + eps)`` where the law is untouched;
``f <= 1`` is ``|theta| <= w_max``, which the continuous-time law leaves invariant (at
``|theta| = w_max`` the outward rate is zero).

Discretisation. Each ``predict`` call (one env step of ``dt``, input held) does, from the
observation ``(x_k, e_k, x_nbr,k)`` sampled at the step start:

1. one forward-Euler step of the update laws, ``w_{k+1} = w_k + dt gamma Proj(w_k, y_k)``
   (``y_k = x_k e_k`` resp. ``x_j,k e_k``), then every estimate is clipped to
   ``[-w_max, w_max]``: a finite Euler step can overshoot the bound that the continuous-time
   law keeps invariant, and the clip makes ``|theta| <= w_max`` hold at every step, exactly;
2. the held input ``u_k`` of eq. (6) from ``x_k, e_k`` and the fresh estimates ``w_{k+1}``.

Updating before acting removes a one-sample delay from the adaptation loop. With the other
order (act on ``w_k``, then update) the sampled loop oscillates at high learning rates (on the
``time-varying`` ring at ``dt = 0.01``, ``k = 1``, ``gamma = 100``, seed 3: late RMS tracking
error 0.068 instead of 0.0055) and is less accurate (paper cases, ``|x(5) - x_cont(5)|`` about
3e-4 instead of 2.5e-5 at ``dt = 0.01``).

Distributed: agent ``i``'s action and update use only agent ``i``'s own observation row
(``x_i, e_i``, neighbour states ``x_j`` and the neighbour mask) and agent ``i``'s own
estimates ``w_i`` and ``w_ij`` (stored per neighbour slot, ``(B, n, D)``).

Link failures and imperfect information (:mod:`consensus_env.links`, :mod:`consensus_env.channels`).
The controller uses only what the mask says was received: every neighbour term is multiplied
by the slot's mask, so a dropped neighbour's slot is never read (whatever it holds). While the
link ``i - j`` is down:

* the control term of that link is omitted: ``u_i = -k_i e_i - w_i x_i - sum_{j live} w_ij x_j``
  (the plant's ``beta_ij`` coupling is gone too, so nothing is there to cancel);
* the estimate ``w_ij`` is FROZEN: its regressor ``x_j e_i`` is unavailable, the update uses
  ``y = 0``, and ``Proj(w, 0) = 0`` leaves it unchanged (no data, no update). It resumes from
  the frozen value when the link comes back. ``w_i`` keeps adapting from ``x_i e_i``.

With noisy, delayed or quantised values the laws run unchanged on the received values (the
observed ``x_i`` and ``e_i`` include any own-measurement noise); the projection keeps every
estimate within ``w_max`` whatever the noise does.

Backends. ``backend="numpy"`` is the reference: the formulas above as batched array operations
(:func:`projection`, :func:`projected_euler_step`). ``"numba"`` (the default when numba is
installed, as for the core) runs the same operations in the same order in one compiled pass
over the agents (:func:`baselines.adaptive_compiled.law`): the same estimates and actions to
round-off (tested), some 30 array operations and their temporaries fewer per ``predict``.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.base import BaseController, FloatArray
from baselines.simple import validate_gains
from consensus_env.backends import resolve_backend
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph
from consensus_env.scenarios import Scenario

__all__ = [
    "PAPER_GAMMA",
    "PAPER_K",
    "AdaptiveController",
    "default_w_max",
    "ideal_estimates",
    "projected_euler_step",
    "projection",
    "projection_function",
]

PAPER_K: tuple[float, float, float] = (5.0, 5.0, 0.0)
"""Remark 5: ``(k_1, k_2, k_3)`` for the paper's 3-agent example."""
PAPER_GAMMA = 5.0
"""Remark 5: ``gamma_i = gamma_ij = 5``."""


# ---------------------------------------------------------------------------- projection
def projection_function(theta: NDArray[Any], w_max: NDArray[Any] | float, eps: float) -> NDArray[Any]:
    """``f(theta) = ((1 + eps) theta^2 - w_max^2) / (eps w_max^2)``, elementwise."""
    w2 = np.square(w_max)
    return ((1.0 + eps) * np.square(theta) - w2) / (eps * w2)


def projection(theta: NDArray[Any], y: NDArray[Any], w_max: NDArray[Any] | float, eps: float
               ) -> NDArray[Any]:
    """Pomet--Praly projection ``Proj(theta, y)`` (formula in the module docstring), elementwise."""
    theta = np.asarray(theta, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    f = projection_function(theta, w_max, eps)
    active = (f > 0.0) & (y * theta > 0.0)  # sign(y f'(theta)) = sign(y theta)
    return np.where(active, y * (1.0 - f), y)


def projected_euler_step(theta: NDArray[Any], y: NDArray[Any], gamma: NDArray[Any] | float,
                         dt: float, w_max: NDArray[Any] | float, eps: float) -> NDArray[Any]:
    """One forward-Euler step of ``dtheta/dt = gamma Proj(theta, y)``, then clipped to
    ``[-w_max, w_max]`` so the bound holds despite the finite step."""
    new = theta + dt * np.asarray(gamma) * projection(theta, y, w_max, eps)
    return np.clip(new, -np.asarray(w_max), np.asarray(w_max))


@cache
def _law() -> Any:
    """The compiled law, :func:`baselines.adaptive_compiled.law` (imported, and numba with it, on
    the numba backend's first ``predict``; compiled once, cached on disk)."""
    from baselines.adaptive_compiled import law

    return law


# ---------------------------------------------------------------------------- helpers
def _xi_dir_and_diag(graph: Graph, xi: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
    xi_dir = np.asarray(xi, dtype=np.float64)[graph.undirected_index]  # (E,)
    xi_ii = np.add.reduceat(xi_dir, graph.indptr[:-1])  # (n,)
    return xi_dir, xi_ii


def ideal_estimates(graph: Graph, xi: NDArray[Any], alpha: NDArray[Any], beta: NDArray[Any]
                    ) -> tuple[FloatArray, FloatArray]:
    """Ideal estimates (Remark 2): ``w_i* = xi_ii - alpha_i (B, n)``, ``w_ij* = beta_ij - xi_ij (B, E)``
    (directed-edge order) from ``xi (m,)``, ``alpha (B, n)``, ``beta (B, E)``."""
    xi_dir, xi_ii = _xi_dir_and_diag(graph, xi)
    return xi_ii - np.asarray(alpha, dtype=np.float64), np.asarray(beta, dtype=np.float64) - xi_dir


def default_w_max(scenario: Scenario) -> float:
    """Default projection bound: twice the largest ideal-estimate magnitude the scenario's
    coefficient model allows (``max(xi_ii + |alpha|max, xi_ij + |beta|max)``, the coefficient
    bounds scaled by ``1 + amplitude`` when time-varying). This uses only the *bounds* of the
    uncertainty, the prior knowledge every projection-based adaptive law assumes."""
    g = scenario.graph
    xi_dir, xi_ii = _xi_dir_and_diag(g, scenario.xi_array())
    scale = 1.0 + scenario.amplitude if scenario.time_varying else 1.0
    if scenario.alpha is not None:
        alpha_bd = float(np.max(np.abs(scenario.alpha)))
    else:
        alpha_bd = float(g.max_degree * max(abs(v) for v in scenario.alpha_range))
    if scenario.beta is not None:
        beta_bd = float(np.max(np.abs(scenario.beta)))
    else:
        beta_bd = float(max(abs(v) for v in scenario.beta_range))
    ideal = max(float(xi_ii.max()) + scale * alpha_bd, float(xi_dir.max()) + scale * beta_bd)
    return 2.0 * max(ideal, 0.5)


def _per_estimate(name: str, value: Any, graph: Graph, *, positive: bool, allow_zero: bool = False
                  ) -> tuple[FloatArray, FloatArray]:
    """Expand a scalar, ``(n,)`` (per agent) or ``(n + E,)`` (per estimate: the ``n`` self
    estimates, then the ``E`` edge estimates in directed-edge order) to ``(n,)`` and ``(n, D)``
    arrays (padded slots zero)."""
    n, e, d = graph.n, graph.num_directed_edges, graph.max_degree
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{name}: must be a number, {n} numbers (per agent) or {n + e} "
                                    f"numbers (per estimate), got {value!r}") from None
    if arr.ndim == 0:
        self_v, edge_v = np.full(n, float(arr)), np.full(e, float(arr))
    elif arr.shape == (n,):
        self_v, edge_v = arr.copy(), arr[graph.row]
    elif arr.shape == (n + e,):
        self_v, edge_v = arr[:n].copy(), arr[n:].copy()
    else:
        raise InvalidParameterError(
            f"{name}: must be a number, {n} numbers (per agent) or {n + e} numbers (per estimate: "
            f"{n} self then {e} edge estimates in directed-edge order), got shape {arr.shape}"
        )
    both = np.concatenate([self_v, edge_v])
    if not np.all(np.isfinite(both)):
        raise InvalidParameterError(f"{name}: must be finite, got {both.tolist()}")
    if positive and (np.any(both < 0) if allow_zero else np.any(both <= 0)):
        raise InvalidParameterError(f"{name}: must be {'>= 0' if allow_zero else '> 0'}, got {both.tolist()}")
    nbr = np.zeros((n, d))
    nbr[graph.row, graph.slot] = edge_v
    return self_v, nbr


# ---------------------------------------------------------------------------- controller
class AdaptiveController(BaseController):
    """The paper's distributed adaptive controller, eqs. (6)-(8) (see the module docstring).

    Args:
        env: an env or env-like object (``scenario, dt, u_max, observation_builder``).
        k: feedback gains ``k_i >= 0``, a scalar or ``(n,)``, at least one ``> 0`` (Lemma 1).
        gamma: learning rates ``> 0``: scalar, ``(n,)`` per agent, or ``(n + E,)`` per estimate
            (``gamma_i`` for the ``n`` agents, then ``gamma_ij`` in directed-edge order).
        w_max: projection bound(s) ``> 0`` (same formats as ``gamma``); default
            :func:`default_w_max` of the scenario.
        eps: projection tolerance ``> 0``; the law is untouched for ``|w| <= w_max/sqrt(1+eps)``.
        w0: initial estimates (same formats; default 0), within ``w_max``.
        backend: ``"auto"`` (``"numba"`` when installed and not disabled by
            ``CONSENSUS_ENV_NUMBA=0``, else ``"numpy"``), ``"numpy"`` (the reference) or
            ``"numba"`` (module docstring: the same values to round-off).

    Remark 5's settings for the paper's 3-agent example are ``k=(5, 5, 0)``, ``gamma=5``,
    ``w0=0``: :meth:`paper_settings`.

    State: ``w_self (B, n)`` and ``w_nbr (B, n, D)`` (per neighbour slot, zero where padded),
    allocated for ``B`` copies on the first ``predict`` after :meth:`reset`. Each ``predict``
    advances them by one Euler step of ``dt`` from the observation, then returns the action
    computed with the updated estimates (see the module docstring).
    """

    stateful = True

    def __init__(self, env: Any, *, k: Any = 5.0, gamma: Any = 5.0, w_max: Any = None,
                 eps: float = 0.1, w0: Any = 0.0, backend: str = "auto") -> None:
        super().__init__(env)
        if backend not in ("auto", "numpy", "numba"):  # (the law is numpy or compiled: no torch law)
            raise InvalidParameterError(f"backend: must be one of ['auto', 'numpy', 'numba'], "
                                        f"got {backend!r}")
        self.backend = resolve_backend(backend)
        g = self.graph
        self.k = validate_gains(k, self.n)
        self.gamma_self, self.gamma_nbr = _per_estimate("gamma", gamma, g, positive=True)
        if isinstance(eps, bool) or not isinstance(eps, (int, float, np.integer, np.floating)) or not (
                np.isfinite(eps) and eps > 0):
            raise InvalidParameterError(f"eps: projection tolerance must be a finite number > 0, got {eps!r}")
        self.eps = float(eps)
        wm = default_w_max(self.scenario) if w_max is None else w_max
        self.w_max_self, self.w_max_nbr = _per_estimate("w_max", wm, g, positive=True)
        live = g.neighbor_table >= 0
        self._live = live.astype(np.float64)  # (n, D)
        self.w_max_nbr = np.where(live, self.w_max_nbr, 1.0)  # padded slots: any positive bound
        self.w0_self, self.w0_nbr = _per_estimate("w0", w0, g, positive=False)
        if np.any(np.abs(self.w0_self) > self.w_max_self) or np.any(np.abs(self.w0_nbr) > self.w_max_nbr):
            raise InvalidParameterError(f"w0: initial estimates must satisfy |w0| <= w_max; got w0={w0!r}, "
                                        f"w_max={wm!r}")
        self.w_self = np.zeros((0, self.n))
        self.w_nbr = np.zeros((0, self.n, g.max_degree))

    @classmethod
    def paper_settings(cls, env: Any, **overrides: Any) -> AdaptiveController:
        """Remark 5: ``k = (5, 5, 0)``, ``gamma = 5``, zero initial estimates (3 agents)."""
        n = env.scenario.graph.n
        if n != len(PAPER_K):
            raise InvalidParameterError(f"paper_settings: Remark 5's k={PAPER_K} is for 3 agents, "
                                        f"the scenario has n={n}; pass k= explicitly")
        kwargs: dict[str, Any] = {"k": PAPER_K, "gamma": PAPER_GAMMA, "w0": 0.0, **overrides}
        return cls(env, **kwargs)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """New episode: estimates back to ``w0``. Attached to a core (``simulate``), the state is
        sized to its batch now; otherwise on the first ``predict``."""
        super().reset()
        if self._core is not None:
            self.batch_size = self._core.batch_size
            self._init_state(self._core.batch_size)

    def _init_state(self, batch_size: int) -> None:
        self.w_self = np.broadcast_to(self.w0_self, (batch_size, self.n)).copy()
        self.w_nbr = np.broadcast_to(self.w0_nbr, (batch_size, *self.w0_nbr.shape)).copy()

    def _reset_rows(self, rows: NDArray[np.bool_]) -> None:
        self.w_self[rows] = np.broadcast_to(self.w0_self, self.w_self.shape)[rows]
        self.w_nbr[rows] = np.broadcast_to(self.w0_nbr, self.w_nbr.shape)[rows]

    def estimates(self) -> dict[str, FloatArray]:
        """Current estimates: ``w_self (B, n)`` and ``w_edge (B, E)`` in directed-edge order."""
        g = self.graph
        return {"w_self": self.w_self.copy(), "w_edge": self.w_nbr[:, g.row, g.slot]}

    # ------------------------------------------------------------------ law
    def _actions(self, obs: NDArray[Any]) -> NDArray[np.float64]:
        if self.backend == "numpy":
            return super()._actions(obs)
        w_self, w_nbr = np.empty_like(self.w_self), np.empty_like(self.w_nbr)
        a = np.empty((w_self.size, 1))
        _law()(np.ascontiguousarray(obs), self._ix, self._ie, self._sx_nbr.start, self._smask.start,
               self.w_self, self.w_nbr, self.k, self.gamma_self, self.gamma_nbr, self.w_max_self,
               self.w_max_nbr, self._live, self.eps, self.dt, self.u_max, w_self, w_nbr, a)
        self.w_self, self.w_nbr = w_self, w_nbr
        return a

    def _control(self, obs: FloatArray) -> FloatArray:
        x, e, x_nbr, mask = self._split(obs)
        coupling = np.sum(self.w_nbr * mask * x_nbr, axis=2)  # (B, n)
        return -self.k * e - self.w_self * x - coupling

    def _advance(self, obs: FloatArray) -> None:
        x, e, x_nbr, mask = self._split(obs)
        y_self = x * e  # (B, n)
        y_nbr = x_nbr * e[:, :, None] * mask * self._live  # (B, n, D); dead slots frozen
        self.w_self = projected_euler_step(self.w_self, y_self, self.gamma_self, self.dt,
                                           self.w_max_self, self.eps)
        self.w_nbr = projected_euler_step(self.w_nbr, y_nbr, self.gamma_nbr, self.dt,
                                          self.w_max_nbr, self.eps)
