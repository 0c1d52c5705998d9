"""The adaptive controller's compiled law (numba): :class:`baselines.adaptive.AdaptiveController`
with ``backend="numba"`` imports it on its first ``predict``. Compiled on first use, cached on
disk next to this module."""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray


@numba.njit(inline="always", cache=True)
def _proj_euler(theta: float, y: float, gamma: float, dt: float, w_max: float, eps: float, c: float) -> float:
    """Scalar :func:`baselines.adaptive.projected_euler_step` (``c = 1 + eps``), the same operations
    in the same order."""
    w2 = w_max * w_max
    f = (c * (theta * theta) - w2) / (eps * w2)
    p = y * (1.0 - f) if (f > 0.0 and y * theta > 0.0) else y
    new = theta + dt * gamma * p
    return min(max(new, -w_max), w_max)


@numba.njit(cache=True)
def law(obs: NDArray[Any], ix: int, ie: int, ixn: int, im: int, w_self: NDArray[Any], w_nbr: NDArray[Any],
        k: NDArray[Any], g_self: NDArray[Any], g_nbr: NDArray[Any], wm_self: NDArray[Any],
        wm_nbr: NDArray[Any], live: NDArray[Any], eps: float, dt: float, u_max: float,
        w_self_out: NDArray[Any], w_nbr_out: NDArray[Any], a_out: NDArray[Any]) -> None:
    """The numba backend's ``predict`` after validation: from ``obs (B, n, S)`` (float32 or
    float64, each value widened to float64 as it is read), the estimates
    ``w_self (B, n)``, ``w_nbr (B, n, D)`` advanced by one projected Euler step into the ``*_out``
    arrays, then ``a_out (B n, 1) = clip(u / u_max, -1, 1)`` with ``u`` of eq. (6) on the new
    estimates; per agent, the operations of :func:`baselines.adaptive.projected_euler_step` and
    :meth:`baselines.adaptive.AdaptiveController._control` in their order (``ix, ie, ixn, im``:
    where ``x``, ``e``, the neighbour states and the mask start in an observation row)."""
    bsz, n = w_self.shape
    d = w_nbr.shape[2]
    c = 1.0 + eps
    for b in range(bsz):
        for i in range(n):
            x = np.float64(obs[b, i, ix])  # float32 observations: widened, as the numpy path does
            e = np.float64(obs[b, i, ie])
            w = _proj_euler(w_self[b, i], x * e, g_self[i], dt, wm_self[i], eps, c)
            w_self_out[b, i] = w
            coupling = 0.0
            for s in range(d):
                m = np.float64(obs[b, i, im + s])
                xn = np.float64(obs[b, i, ixn + s])
                y = xn * e * m * live[i, s]
                wn = _proj_euler(w_nbr[b, i, s], y, g_nbr[i, s], dt, wm_nbr[i, s], eps, c)
                w_nbr_out[b, i, s] = wn
                coupling = coupling + wn * m * xn
            a = (-k[i] * e - w * x - coupling) / u_max
            a_out[b * n + i, 0] = min(max(a, -1.0), 1.0)
