"""Generalised advantage estimation (Schulman et al. 2016) over a rollout of ``T`` steps x ``R`` rows."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def gae(rewards: NDArray[Any], values: NDArray[Any], dones: NDArray[Any], last_values: NDArray[Any],
        gamma: float, lam: float) -> tuple[FloatArray, FloatArray]:
    """``(advantages, returns)``, both ``(T, R)`` float64, of a rollout.

    ``rewards (T, R)``: reward of step ``t``; ``values (T, R)``: ``V(s_t)``; ``dones (T, R)``:
    the episode ended with step ``t`` (the next row state is a fresh episode: no bootstrap
    across it; a time limit that should bootstrap adds ``gamma V(s_final)`` to the reward);
    ``last_values (R,)``: ``V(s_T)`` after the last step. ``returns = advantages + values``
    (the value targets).

        delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t
        A_t = delta_t + gamma lam (1 - d_t) A_{t+1}
    """
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    keep = 1.0 - np.asarray(dones, dtype=np.float64)
    adv = np.empty_like(r)
    running = np.zeros(r.shape[1])
    next_v = np.asarray(last_values, dtype=np.float64)
    for t in range(r.shape[0] - 1, -1, -1):
        delta = r[t] + gamma * keep[t] * next_v - v[t]
        running = delta + gamma * lam * keep[t] * running
        adv[t] = running
        next_v = v[t]
    return adv, adv + v
