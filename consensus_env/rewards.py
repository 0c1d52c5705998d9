"""Per-agent rewards of the consensus environments, batched over ``(B, n)``.

Both rewards are evaluated at the state *after* a step, ``x, r (B, n)``, and charge the
normalised action ``a (B, n)`` in ``[-1, 1]`` that was held during the step (the applied input
is ``u = u_max a``, so ``a = u / u_max``):

* ``"local"`` (default): agent ``i`` gets ``-(x_i - r_i)^2 - c a_i^2``, its own tracking error
  against the reference model, which converges to ``mean(x(0))`` (paper, Remark 2).
* ``"shared"``: every agent gets ``-(1/n) sum_j (x_j - mean(x))^2 - c (1/n) sum_j a_j^2``, the
  global disagreement ``||x - mean(x) 1||^2 / n`` plus the mean control cost.
* ``"log_error"`` (the benchmark tasks' reward, :mod:`consensus_env.benchmark`): every agent gets
  ``-log10(eps + min(RMS_j |x_j - mean(x(0))| / s0, cap))``, minus the term of
  :func:`consensus_env.metrics.log_consensus_error`, so the undiscounted episode return is
  ``-K J`` (``K = max_cycles``). On the step where an episode ends by divergence the reward is
  that term times ``1 + `` the steps left, which the metric counts at the same value. No control
  cost (``c`` is ignored): the metric does not charge the input.

``c`` (``control_cost``) defaults to :data:`DEFAULT_CONTROL_COST`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env import metrics

REWARDS: tuple[str, ...] = ("local", "shared", "log_error")
DEFAULT_CONTROL_COST = 0.01

Array = NDArray[Any]


def local_reward(x: Array, r: Array, a: Array, control_cost: float) -> NDArray[np.float64]:
    """``-(x_i - r_i)^2 - c a_i^2``, shape ``(B, n)``, in float64 (the compiled backend's fused
    step mirrors it: :mod:`consensus_env.backends.numba`)."""
    e = np.asarray(x, dtype=np.float64) - r
    return -(e * e) - control_cost * (a * a)


def shared_reward(x: Array, a: Array, control_cost: float) -> NDArray[np.float64]:
    """``-||x - mean(x)||^2 / n - c ||a||^2 / n`` for every agent, shape ``(B, n)``."""
    x = np.asarray(x, dtype=np.float64)
    d = x - x.mean(axis=1, keepdims=True)
    value = -np.mean(d * d, axis=1) - control_cost * np.mean(a * a, axis=1)  # (B,)
    return np.repeat(value[:, None], x.shape[1], axis=1)


def log_error_reward(x: Array, x0_mean: Array, s0: Array, remaining: Array | None = None
                     ) -> NDArray[np.float64]:
    """``-log_error_term(x, x0_mean, s0)`` for every agent, shape ``(B, n)``, from ``x (B, n)``,
    ``x0_mean (B, 1)``, ``s0 (B,)``; ``remaining (B,)`` (steps an ended episode would still have
    run, 0 where it goes on) multiplies the row's reward by ``1 + remaining``."""
    value = -metrics.log_error_term(x, x0_mean, s0)  # (B,)
    if remaining is not None:
        value = value * (1.0 + remaining)
    return np.repeat(value[:, None], np.shape(x)[1], axis=1)


def mean_over_agents(rewards: Array) -> NDArray[Any]:
    """``rewards (B, n)`` averaged over the agents, ``(B,)`` in their dtype (the Gymnasium envs'
    team reward), with the values of ``rewards.mean(axis=1)`` and ``rewards[b].mean()`` bit for
    bit: the same pairwise sum, then a division by ``n`` in the dtype where ``mean`` divides in
    float64 and rounds (the same value: float64 has more than ``2 * 24 + 2`` bits, so rounding
    twice gives float32's correctly rounded quotient; tested), without ``mean``'s Python layer
    (which costs a noticeable share of a vector-env step at ``B = 1``)."""
    return np.add.reduce(rewards, 1) / rewards.shape[1]


def compute_reward(kind: str, x: Array, r: Array, a: Array, control_cost: float, *,
                   x0_mean: Array | None = None, s0: Array | None = None,
                   remaining: Array | None = None) -> NDArray[np.float64]:
    """Dispatch on ``kind`` (one of :data:`REWARDS`); returns ``(B, n)`` float64. ``"log_error"``
    needs ``x0_mean (B, 1)`` and ``s0 (B,)`` (and takes ``remaining``, see :func:`log_error_reward`)."""
    if kind == "local":
        return local_reward(x, r, a, control_cost)
    if kind == "log_error":
        if x0_mean is None or s0 is None:
            raise TypeError("compute_reward('log_error'): needs x0_mean and s0")
        return log_error_reward(x, x0_mean, s0, remaining)
    return shared_reward(x, a, control_cost)
