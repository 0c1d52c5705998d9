"""PRIVILEGED oracle: eq. (5) generalised to the weighted reference model of Remark 2.

It reads the TRUE coefficients ``alpha(t), beta(t)`` from the env's core
(``core.coefficients()``), which no real agent knows. It is the upper reference of the
benchmark, not a baseline an agent could run.

Continuous form (``mode="continuous"``), eq. (5) with weights ``xi``::

    u_i = -(xi_ii - alpha_i(t)) x_i + sum_{j~i} (xi_ij - beta_ij(t)) x_j

which turns the plant into the reference model, ``dx/dt = -L_xi x``. Applied through a
zero-order hold it is exact only as ``dt -> 0`` (one-step error ``O(dt^2)``).

Sampled-data form (``mode="zoh"``): for constant coefficients the held input that makes
one ZOH step of the plant equal one step of the reference model exactly is::

    u_k = Gamma^{-1} (expm(-L_xi dt) - Phi) x_k,     Phi = expm(A dt),  Gamma = int_0^dt expm(A s) ds

with ``A = -diag(alpha) + B(beta)``. Starting from ``x(0) = r(0)`` it keeps ``x = r`` to
round-off under the core's exact method. It uses the whole state ``x_k`` (read as float64
from ``core.x`` when the observation rows match the core's batch), so it is centralised
as well as privileged.

``mode="auto"`` (default) picks ``zoh`` for constant coefficients with ``n <= 64`` and
``continuous`` otherwise (with time-varying coefficients no ZOH input tracks exactly).

Link failures (:mod:`consensus_env.links`): ``core.coefficients()`` returns the INSTANTANEOUS
plant coupling, ``beta_ij = 0`` on a lost link, so the oracle knows which links are down and
cancels exactly the coupling that acts (``zoh`` recomputes its gain whenever the link state
changes; with full state it keeps tracking the designed reference model, which no local agent
can). In ``continuous`` mode it takes ``x_i`` and the neighbour values from the observation,
so there noise, delay and quantisation reach it too; ``zoh`` reads the true state.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg

from baselines.adaptive import ideal_estimates
from baselines.base import BaseController, FloatArray
from consensus_env.core import EXACT_MAX_AGENTS, ConsensusCore, plant_matrix, zoh_discretise
from consensus_env.errors import InvalidParameterError

__all__ = ["ORACLE_MODES", "OracleController"]

ORACLE_MODES = ("auto", "zoh", "continuous")


class OracleController(BaseController):
    """PRIVILEGED: knows the true coefficients (eq. (5) with ``xi``); see the module docstring.

    Args:
        env: an env (or env-like) whose ``core`` holds the true coefficients; ``simulate`` and
            the evaluation bind their own core with :meth:`attach`.
        mode: ``"auto" | "zoh" | "continuous"``.
    """

    privileged = True

    def __init__(self, env: Any, *, mode: str = "auto") -> None:
        super().__init__(env)
        if mode not in ORACLE_MODES:
            raise InvalidParameterError(f"mode: must be one of {list(ORACLE_MODES)}, got {mode!r}")
        self.mode = mode
        g = self.graph
        xi = self.scenario.xi_array()
        self._xi = xi
        lxi = g.laplacian(xi)
        self._lxi = lxi
        self._cache_key: bytes | None = None
        self._gain: FloatArray | None = None  # (B, n, n) for zoh
        self._psi_dt: float | None = None
        self._psi: FloatArray | None = None

    def _require_core(self) -> ConsensusCore:
        core = self.core
        if core is None:
            raise InvalidParameterError(
                "env: OracleController is privileged and needs the env's core (true coefficients); "
                "the env has no 'core' attribute and none was attached"
            )
        return core

    def _resolved_mode(self, core: ConsensusCore) -> str:
        if self.mode != "auto":
            return self.mode
        return "zoh" if not core.coeffs.time_varying and self.n <= EXACT_MAX_AGENTS else "continuous"

    def _control(self, obs: FloatArray) -> FloatArray:
        core = self._require_core()
        b = obs.shape[0]
        if core.batch_size != b:
            raise InvalidParameterError(
                f"observation: {b} copies of the agents but the core has batch {core.batch_size}"
            )
        alpha, beta = core.coefficients()  # (B, n), (B, E) at the rows' current times
        alpha = np.asarray(alpha, dtype=np.float64)
        beta = np.asarray(beta, dtype=np.float64)
        if self._resolved_mode(core) == "continuous":
            x, _, x_nbr, mask = self._split(obs)
            w_self, w_edge = ideal_estimates(self.graph, self._xi, alpha, beta)
            # u_i = -(xi_ii - alpha_i) x_i - sum_j (beta_ij - xi_ij) x_j over live slots
            g = self.graph
            w_nbr = np.zeros((b, self.n, g.max_degree))
            w_nbr[:, g.row, g.slot] = w_edge
            u: FloatArray = -w_self * x - np.sum(w_nbr * mask * x_nbr, axis=2)
            return u
        x = np.asarray(core.x, dtype=np.float64)  # privileged float64 state (B, n)
        return np.einsum("bij,bj->bi", self._zoh_gain(core.dt, alpha, beta), x)

    def _zoh_gain(self, dt: float, alpha: FloatArray, beta: FloatArray) -> FloatArray:
        key = np.float64(dt).tobytes() + alpha.tobytes() + beta.tobytes()
        if key != self._cache_key or self._gain is None:
            if self._psi_dt != dt or self._psi is None:
                self._psi = scipy.linalg.expm(-self._lxi * dt)
                self._psi_dt = dt
            phi, gam = zoh_discretise(plant_matrix(self.graph, alpha, beta), dt)
            self._gain = np.linalg.solve(gam, self._psi[None] - phi)
            self._cache_key = key
        return self._gain
