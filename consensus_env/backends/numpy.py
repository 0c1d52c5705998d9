"""The reference backend: batched numpy, the package's formulas called as they are.

* :func:`bind_core` -- the core's step, the array-generic functions of :mod:`consensus_env.dynamics`
  on numpy arrays: ``method="exact"`` ``x+ = Phi x + Gamma u`` (the per-row transition matrices
  cached at reset), ``r+ = r Psi^T``; ``method="rk4"`` classical RK4 with ``substeps`` per step,
  the coefficients evaluated at the stage times ``t, t + h/2, t + h``, on the edge list
  (``kernel="sparse"``) or with dense matrices (``"dense"``, faster in numpy for small ``n``).
* :func:`post_step` -- :func:`~consensus_env.observations.clip_state`,
  :func:`~consensus_env.rewards.local_reward` and the metrics of :mod:`consensus_env.metrics`.
* :func:`observe` -- :meth:`LocalObservation.build <consensus_env.observations.LocalObservation.build>`
  (plain or scale-free).
* :func:`bind_env` -- ``None``: the engine composes its step from the parts above.

One ``(1, n) @ (n, n)`` product per row where a product is needed, not one ``(B, n) @ (n, n)``
GEMM: BLAS sums differently for different ``B``, and row ``b`` must not depend on ``B``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from consensus_env import metrics, rewards
from consensus_env.backends.base import CoreStepOutput, PostStep, StepMetrics
from consensus_env.dynamics import (
    coupling,
    plant_matrix,
    plant_rhs,
    reference_rhs,
    rk4_advance,
    within_bound,
    zoh_step,
)
from consensus_env.observations import clip_state

if TYPE_CHECKING:
    from consensus_env.observations import LocalObservation

name = "numpy"

Array = NDArray[Any]


class CoreStepper:
    """The numpy step of one :class:`~consensus_env.core.ConsensusCore` (:func:`bind_core`):
    :func:`~consensus_env.dynamics.zoh_step` or :func:`~consensus_env.dynamics.rk4_advance` on
    the core's arrays, then :func:`~consensus_env.dynamics.within_bound`. The torch backend's
    stepper is this one on tensors: it overrides the array module ``xp``, the conversions
    ``_put`` (numpy -> ``xp``) and ``_get`` (back), the neighbour sum ``_nsum`` and the
    coefficients and transition matrices it reads (``_coefficients``, ``_zoh``)."""

    xp: Any = np

    def __init__(self, core: Any) -> None:
        self.core = core
        g = core.graph
        if core.method == "rk4" and core.kernel == "dense":
            neg_l = -g.laplacian(core.xi).astype(core.dtype)  # L symmetric: r @ (-L) = (-L r^T)^T

            def plant(x: Array, u: Array, a: Array, b: Array) -> Array:
                return np.matmul(plant_matrix(g, a, b), x[:, :, None])[:, :, 0] + u

            def reference(r: Array) -> Array:
                return np.matmul(r[:, None, :], neg_l)[:, 0, :]  # per row, as above
        else:
            nsum, xi_dir, xi_diag = self._nsum, self._put(core.xi_dir), self._put(core.xi_diag)

            def plant(x: Array, u: Array, a: Array, b: Array) -> Array:
                return plant_rhs(nsum, x, u, a, b)

            def reference(r: Array) -> Array:
                return reference_rhs(nsum, r, xi_dir, xi_diag)

        self._plant, self._reference = plant, reference

    def _put(self, a: Array) -> Any:
        return a

    def _get(self, a: Any) -> Array:
        return a

    def _nsum(self, x: Any, w: Any) -> Any:
        return coupling(self.core.graph, x, w)

    def _coefficients(self) -> Callable[[Any], tuple[Any, Any]]:
        """``t -> (alpha, beta)`` of the core's coefficients."""
        return self.core.coeffs.evaluate

    def _zoh(self) -> tuple[Any, Any]:
        """The exact method's ``(Phi, Gamma)`` and ``Psi^T``."""
        return self.core.zoh, self.core.reference_transition

    def __call__(self, x: Array, r: Array, u: Array, t: Array) -> CoreStepOutput:
        core, put, get = self.core, self._put, self._get
        ok = np.isfinite(u)
        if not ok.all():
            return CoreStepOutput(x, r, t, np.ones(t.shape, np.bool_), int((~ok).any(axis=1).sum()), 0)
        with np.errstate(over="ignore", invalid="ignore"):
            uu = put(u.astype(core.dtype, copy=False))
            if core.method == "exact":
                x_new, r_new = zoh_step(self.xp, *self._zoh(), put(x), put(r), uu)
            else:
                fx, link = self._plant, core.link_up
                x_new, r_new = rk4_advance(lambda y, a, b: fx(y, uu, a, b), self._reference, put(x), put(r),
                                           put(t), core.dt / core.substeps, core.substeps,
                                           self._coefficients(), core.coeffs.time_varying,
                                           None if link is None else put(link))
            within = get(within_bound(x_new, core.divergence_bound))
        n_out = 0 if within.all() else int(within.size - np.count_nonzero(within))
        return CoreStepOutput(get(x_new), get(r_new), t + core.dt, within, 0, n_out)


def bind_core(core: Any) -> CoreStepper:
    """The numpy step of ``core``."""
    return CoreStepper(core)


def bind_env(engine: Any) -> None:
    """No fused step: the engine composes its step from :func:`bind_core`, :func:`post_step` and
    :func:`observe` (the reference of the compiled backend's fused step)."""
    return None


def post_step(x: Array, r: Array, a: Array | None, x0_mean: Array, bound: float, control_cost: float,
              local: bool) -> PostStep:
    """The state ``x, r (B, n)`` clipped to ``+-bound``, its local reward under actions ``a (B, n)``
    (when ``local``) and its metrics against the initial means ``x0_mean (B, 1)``, in float64
    whatever the state dtype."""
    xc, rc = clip_state(x, bound), clip_state(r, bound)
    rew = rewards.local_reward(xc, rc, a, control_cost) if local and a is not None else None
    x64, r64 = xc.astype(np.float64, copy=False), rc.astype(np.float64, copy=False)
    return PostStep(xc, rc, rew, StepMetrics(metrics.disagreement(x64), metrics.tracking_error(x64, r64),
                                             metrics.max_deviation(x64, x0_mean)))


def observe(builder: LocalObservation, x: Array, r: Array, t: Array | None, horizon: float,
            prev_action: Array | None, scale: Array | None = None) -> Array:
    """``builder.build(x, r, t=t, horizon=horizon, prev_action=prev_action, scale=scale)``
    (``scale (B, n)``: the agents' scales of a scale-free builder)."""
    return builder.build(x, r, t=t, horizon=horizon, prev_action=prev_action, scale=scale)
