"""Imperfect neighbour information: what agent ``i`` receives of its neighbours, for ``B`` rows.

Received value of neighbour ``j`` in agent ``i``'s slot at step ``k`` (the same for ``x_j``
and ``r_j``, each with its own noise)::

    x_j received = Q( x_j(t_{k-d}) + sigma n_ijk ),     n_ijk ~ N(0, 1) i.i.d.

* **delay** ``delay_steps = d >= 0`` (whole steps): neighbour values are ``d`` steps old
  (a ring buffer of the last ``d + 1`` states); before ``d`` steps have passed in an episode,
  the initial values ``x_j(0), r_j(0)`` are received. The mask is not delayed: it says whether
  the link is up now (a message arrives now), whatever the age of its content.
* **noise** ``obs_noise_std = sigma >= 0``: additive Gaussian measurement noise, independent per
  receiving agent, slot, quantity (``x``, ``r``) and step (two neighbours of ``j`` hear
  different noise).
* **own noise** ``own_noise_std = sigma_o >= 0``: agent ``i`` measures its own state as
  ``x_i + sigma_o n_ik`` (not delayed, not quantised); the observed tracking error is that
  measurement minus ``r_i``. The agent's own reference state ``r_i`` is exact.
* **quantisation** ``quantisation_step = q >= 0`` (``0`` = off): received neighbour values are
  rounded to the nearest multiple of ``q`` (``q * round(v / q)``, ties to even), after the noise.
  Where ``|v / q| >= 2**52`` (a step below the float64 resolution of ``v``, e.g. a subnormal
  ``q``) ``v`` is already such a multiple to float64 precision and is received unchanged.

Dropped links (the mask) and padded slots read ``0`` whatever was received. With all four at
their defaults the channel is absent and observations are exactly the noiseless ones.

Randomness: the noise of an observation is drawn once, when its state is reached (reset or
step), from the row's own generator, in the order: ``x`` neighbour noise ``(n, D)``, ``r``
neighbour noise ``(n, D)`` (both only if ``sigma > 0``), own noise ``(n,)`` (if ``sigma_o > 0``);
so repeated ``observe`` calls return the same observation, and a seed fixes the noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.checks import brief
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


#: ``|v / q|`` from which every float64 ``v`` is a multiple of ``q`` to its own precision.
_EXACT_RATIO = 2.0**52


def quantise(v: NDArray[Any], q: float) -> NDArray[Any]:
    """``q * round(v / q)`` (``q > 0``), elementwise; ``v`` itself for ``q = 0`` and where
    ``|v / q| >= 2**52`` (``q`` below ``v``'s float64 resolution, or ``v / q`` overflowing)."""
    if q == 0.0:
        return v
    with np.errstate(over="ignore", invalid="ignore"):
        ratio = v / q
        fine = np.abs(ratio) < _EXACT_RATIO  # False for an overflow to inf
        out: NDArray[Any] = np.where(fine, q * np.round(np.where(fine, ratio, 0.0)), v)
    return out


def channel_active(scenario: Any) -> bool:
    """True when the scenario's neighbour information is imperfect in any way
    (:attr:`Scenario.imperfect_information <consensus_env.scenarios.Scenario.imperfect_information>`)."""
    return bool(scenario.imperfect_information)


class Channel:
    """Delayed, noisy, quantised neighbour values and noisy own state of ``B`` rows.

    Args:
        graph: the designed graph (neighbour slots as in :class:`LocalObservation`).
        batch_size: ``B``.
        noise_std, own_noise_std, delay_steps, quantisation_step: see the module docstring.

    State: the ring buffers ``x_hist, r_hist (d + 1, B, n)`` and the noise of the current
    observation ``noise_x, noise_r (B, n, D)``, ``noise_own (B, n)``.
    """

    def __init__(self, graph: Graph, *, batch_size: int, noise_std: float = 0.0, own_noise_std: float = 0.0,
                 delay_steps: int = 0, quantisation_step: float = 0.0) -> None:
        for name, value in (("obs_noise_std", noise_std), ("own_noise_std", own_noise_std),
                            ("quantisation_step", quantisation_step)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not (math.isfinite(value) and value >= 0):
                raise InvalidParameterError(f"{name}: must be a finite number >= 0, got {brief(value)}")
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or delay_steps < 0:
            raise InvalidParameterError(f"delay_steps: must be an int >= 0 (whole steps), "
                                        f"got {brief(delay_steps)}")
        self.graph = graph
        self.batch_size = b = int(batch_size)
        self.noise_std = float(noise_std)
        self.own_noise_std = float(own_noise_std)
        self.delay_steps = d = int(delay_steps)
        self.quantisation_step = float(quantisation_step)
        n, dd = graph.n, graph.max_degree
        self._table = np.where(graph.neighbor_table >= 0, graph.neighbor_table, 0)  # (n, D)
        self.x_hist = np.zeros((d + 1, b, n))
        self.r_hist = np.zeros((d + 1, b, n))
        self._pos = 0
        self.noise_x = np.zeros((b, n, dd))
        self.noise_r = np.zeros((b, n, dd))
        self.noise_own = np.zeros((b, n))

    # ------------------------------------------------------------------ state
    def _draw(self, rows: IntArray, rngs: Sequence[np.random.Generator]) -> None:
        n, dd = self.graph.n, self.graph.max_degree
        for b, g in zip(rows.tolist(), rngs, strict=True):
            if self.noise_std > 0:
                self.noise_x[b] = g.standard_normal((n, dd))
                self.noise_r[b] = g.standard_normal((n, dd))
            if self.own_noise_std > 0:
                self.noise_own[b] = g.standard_normal(n)

    def reset_rows(self, rows: IntArray, x: FloatArray, r: FloatArray, rngs: Sequence[np.random.Generator]
                   ) -> None:
        """New episodes in ``rows (k,)`` starting at ``x, r (k, n)``: the whole delay history
        becomes the initial state; the first observation's noise is drawn."""
        rows = np.asarray(rows, dtype=np.intp)
        if rows.size == 0:
            return
        self.x_hist[:, rows] = x
        self.r_hist[:, rows] = r
        self._draw(rows, rngs)

    def push(self, x: FloatArray, r: FloatArray, rows: IntArray, rngs: Sequence[np.random.Generator]) -> None:
        """Record the states ``x, r (B, n)`` after a step of every row; draw the next
        observation's noise for ``rows`` (``rngs`` aligned with them)."""
        self._pos = (self._pos + 1) % (self.delay_steps + 1)
        self.x_hist[self._pos] = x
        self.r_hist[self._pos] = r
        self._draw(np.asarray(rows, dtype=np.intp), rngs)

    def delayed(self, rows: IntArray | slice = slice(None)) -> tuple[FloatArray, FloatArray]:
        """``x, r (k, n)`` of ``delay_steps`` steps ago (the initial state early in an episode)."""
        old = (self._pos - self.delay_steps) % (self.delay_steps + 1)
        return self.x_hist[old][rows], self.r_hist[old][rows]

    # ------------------------------------------------------------------ observation
    def apply(self, obs: NDArray[Any], slices: dict[str, slice], x: FloatArray, r: FloatArray,
              mask: NDArray[Any], rows: IntArray | slice = slice(None), bound: float = np.inf
              ) -> NDArray[Any]:
        """Overwrite, in ``obs (k, n, S)`` built from the true ``x, r (k, n)``, the neighbour
        values with the received ones (zero where ``mask (k, n, D)`` is 0) and the own state and
        tracking error with the measured ones, received and measured values clipped to
        ``+-bound`` (the observation space; it changes nothing before an episode diverges).
        Noise large enough to overflow float64 saturates at the bound, like any value beyond it.
        Returns ``obs``."""
        q = self.quantisation_step
        xd, rd = self.delayed(rows)
        xn, rn = xd[:, self._table], rd[:, self._table]  # (k, n, D)
        with np.errstate(over="ignore"):  # an overflow to +-inf is clipped to +-bound below
            if self.noise_std > 0:
                xn = xn + self.noise_std * self.noise_x[rows]
                rn = rn + self.noise_std * self.noise_r[rows]
            xn, rn = quantise(xn, q), quantise(rn, q)
            if bound < np.inf:
                xn, rn = np.clip(xn, -bound, bound), np.clip(rn, -bound, bound)
            obs[:, :, slices["x_nbr"]] = xn * mask
            obs[:, :, slices["r_nbr"]] = rn * mask
            if self.own_noise_std > 0:
                xm = x + self.own_noise_std * self.noise_own[rows]
                if bound < np.inf:
                    xm = np.clip(xm, -bound, bound)
                obs[:, :, slices["x"].start] = xm
                obs[:, :, slices["e"].start] = xm - r
        return obs


def make_channel(scenario: Any, *, batch_size: int) -> Channel | None:
    """The scenario's channel, or ``None`` when its information is perfect."""
    if not channel_active(scenario):
        return None
    return Channel(scenario.graph, batch_size=batch_size, noise_std=scenario.obs_noise_std,
                   own_noise_std=scenario.own_noise_std, delay_steps=scenario.delay_steps,
                   quantisation_step=scenario.quantisation_step)
