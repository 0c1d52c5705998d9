"""Coefficient models of the uncertain plant ``dx_i/dt = -alpha_i(t) x_i + sum_j beta_ij(t) x_j + u_i``.

Draws happen once per reset (:func:`sample_coefficients`, one instance from one generator);
the batched container :class:`CoefficientBatch` stacks instances row by row and evaluates
``alpha (B, n)`` and ``beta (B, E)`` at any per-row time ``t (B,)``, which the integrator
calls at its own stage times.

Time variation (``A`` = amplitude, ``omega`` = frequency in rad/s, phases drawn per coefficient):

* ``"constant"``:       ``alpha_i(t) = abar_i``.
* ``"sinusoidal"``:     ``alpha_i(t) = abar_i (1 + A sin(omega t + phi_i))``.
* ``"smooth-random"``:  ``alpha_i(t) = abar_i (1 + A sum_k c_k sin(omega_k t + phi_ik))`` with
  ``K`` modes, ``omega_k ~ U(0.2 omega, omega)`` (band-limited), ``c_k >= 0``, ``sum_k c_k = 1``.

and likewise each ``beta_ij`` with its own phases. Every model is bounded by
``|abar| (1 + A)`` and its derivative by ``|abar| A omega``, as the paper assumes.

Evaluation (:func:`consensus_env.dynamics.coefficients_at`, the one definition, array-generic)
uses ``sin(omega t + phi) = sin(omega t) cos(phi) + cos(omega t) sin(phi)`` with ``cos(phi)``,
``sin(phi)`` stored per coefficient when a row is assigned: a call costs ``2 K`` sines per row
plus a few multiply-adds per coefficient, instead of one sine per coefficient and mode (the
compiled RK4 kernel of :mod:`consensus_env.backends.numba` does the same at its stage times).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.checks import brief, check_choice, real_value
from consensus_env.dynamics import CoefficientArrays, FloatArray, coefficients_at
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph

VARIATIONS: tuple[str, ...] = ("constant", "sinusoidal", "smooth-random")
SMOOTH_RANDOM_MODES = 4


@dataclass(frozen=True)
class CoefficientSample:
    """One drawn instance. Shapes: ``alpha_bar (n,)``, ``beta_bar (E,)``, ``omega, weight (K,)``,
    ``phase_alpha (n, K)``, ``phase_beta (E, K)``; ``K = 0`` for constant coefficients."""

    alpha_bar: FloatArray
    beta_bar: FloatArray
    omega: FloatArray
    weight: FloatArray
    phase_alpha: FloatArray
    phase_beta: FloatArray


def num_modes(variation: str) -> int:
    """Number of sinusoidal modes ``K`` of a variation."""
    return {"constant": 0, "sinusoidal": 1, "smooth-random": SMOOTH_RANDOM_MODES}[variation]


def sample_coefficients(
    rng: np.random.Generator,
    graph: Graph,
    *,
    alpha: FloatArray | None,
    beta: FloatArray | None,
    alpha_range: tuple[float, float],
    beta_range: tuple[float, float],
    antagonistic_fraction: float,
    variation: str,
    frequency: float,
) -> CoefficientSample:
    """Draw one instance of the plant's coefficients.

    ``alpha``/``beta`` fix the nominal values (shapes ``(n,)``, ``(E,)``); when ``None`` they are
    drawn: ``abar_i = d_i * U(alpha_range)`` and each directed ``bbar_ij ~ U(beta_range)``
    independently (so ``bbar_ij != bbar_ji``). Each undirected edge is then antagonistic with
    probability ``antagonistic_fraction``: both of its directions are negated (as in the paper's
    case (c)). The order of draws is fixed, so a seed fixes the instance.
    """
    if not isinstance(variation, str) or variation not in VARIATIONS:
        raise InvalidParameterError(f"variation: must be one of {list(VARIATIONS)}, got {brief(variation)}")
    n, e = graph.n, graph.num_directed_edges
    if alpha is None:
        alpha_bar = graph.degrees * rng.uniform(*alpha_range, size=n)
    else:
        alpha_bar = np.array(alpha, dtype=np.float64)
    if beta is None:
        beta_bar = rng.uniform(*beta_range, size=e)
    else:
        beta_bar = np.array(beta, dtype=np.float64)
    if antagonistic_fraction > 0.0:
        negative = rng.random(graph.m) < antagonistic_fraction  # per undirected edge
        beta_bar = np.where(negative[graph.undirected_index], -np.abs(beta_bar), beta_bar)
    k = num_modes(variation)
    if variation == "sinusoidal":
        omega = np.full(1, float(frequency))
        weight = np.ones(1)
    elif variation == "smooth-random":
        omega = rng.uniform(0.2 * frequency, frequency, size=k)
        weight = rng.dirichlet(np.ones(k))
    else:
        omega = weight = np.zeros(0)
    phase_alpha = rng.uniform(0.0, 2 * np.pi, size=(n, k))
    phase_beta = rng.uniform(0.0, 2 * np.pi, size=(e, k))
    return CoefficientSample(alpha_bar, beta_bar, omega, weight, phase_alpha, phase_beta)


class CoefficientBatch:
    """Coefficients of ``B`` instances, one row each; rows are replaced at reset.

    Arrays: ``alpha_bar (B, n)``, ``beta_bar (B, E)``, ``omega, weight (B, K)``,
    ``phase_alpha (B, n, K)``, ``phase_beta (B, E, K)``.
    """

    def __init__(self, batch_size: int, graph: Graph, variation: str, amplitude: float,
                 dtype: Any = np.float64) -> None:
        check_choice("variation", variation, VARIATIONS)
        a = real_value(amplitude)
        if not (math.isfinite(a) and a >= 0.0):
            raise InvalidParameterError(f"amplitude: must be a finite number >= 0, got {brief(amplitude)}")
        n, e = graph.n, graph.num_directed_edges
        self.n, self.num_edges = n, e
        self.variation = variation
        self.amplitude = a
        self.time_varying = variation != "constant" and self.amplitude != 0.0
        # A batch that does not vary in time keeps no modes (K = 0), whatever ``variation`` says.
        k = num_modes(variation) if self.time_varying else 0
        self.num_modes = k
        self.alpha_bar = np.zeros((batch_size, n), dtype=dtype)
        self.beta_bar = np.zeros((batch_size, e), dtype=dtype)
        # Frequencies stay float64: ``omega t`` is formed in float64 and wrapped to [0, 2 pi)
        # before any float32 rounding, so a float32 core keeps its phase accuracy at large t.
        self.omega = np.zeros((batch_size, k), dtype=np.float64)
        self.weight = np.zeros((batch_size, k), dtype=dtype)
        self.phase_alpha = np.zeros((batch_size, n, k), dtype=dtype)
        self.phase_beta = np.zeros((batch_size, e, k), dtype=dtype)
        # cos/sin of the phases (computed in float64 at assign, stored in ``dtype``)
        self.cos_phase_alpha = np.zeros((batch_size, n, k), dtype=dtype)
        self.sin_phase_alpha = np.zeros((batch_size, n, k), dtype=dtype)
        self.cos_phase_beta = np.zeros((batch_size, e, k), dtype=dtype)
        self.sin_phase_beta = np.zeros((batch_size, e, k), dtype=dtype)

    def assign(self, rows: NDArray[np.intp], samples: list[CoefficientSample]) -> None:
        """Write ``samples[k]`` into row ``rows[k]``.

        A batch without time variation reads only ``alpha_bar`` and ``beta_bar`` of each sample.

        Raises:
            InvalidParameterError: a sample's shapes do not fit this batch's graph and variation,
                or its nominal coefficients are not finite.
        """
        if len(samples) != len(rows):
            raise InvalidParameterError(f"samples: need one per row ({len(rows)}), got {len(samples)}")
        if len(samples) == 0:
            return
        k = self.num_modes
        want: dict[str, tuple[int, ...]] = {"alpha_bar": (self.n,), "beta_bar": (self.num_edges,)}
        if self.time_varying:
            want.update(omega=(k,), weight=(k,), phase_alpha=(self.n, k), phase_beta=(self.num_edges, k))
        for name, shape in want.items():
            stacked = np.stack([np.asarray(getattr(s, name), dtype=np.float64) for s in samples])
            if stacked.shape[1:] != shape:
                raise InvalidParameterError(
                    f"samples: {name} must have shape {shape} for a {self.variation!r} batch "
                    f"(amplitude {self.amplitude}) on n={self.n}, E={self.num_edges}; "
                    f"got {stacked.shape[1:]}"
                )
            if not np.all(np.isfinite(stacked)):
                raise InvalidParameterError(f"samples: {name} must be finite")
            getattr(self, name)[rows] = stacked
            if name.startswith("phase_"):
                getattr(self, "cos_" + name)[rows] = np.cos(stacked)
                getattr(self, "sin_" + name)[rows] = np.sin(stacked)

    def arrays(self, rows: NDArray[np.intp] | slice = slice(None)) -> CoefficientArrays:
        """The arrays of the selected rows, as :func:`~consensus_env.dynamics.coefficients_at` reads them."""
        return CoefficientArrays(self.alpha_bar[rows], self.beta_bar[rows], self.omega[rows],
                                 self.weight[rows], self.cos_phase_alpha[rows], self.sin_phase_alpha[rows],
                                 self.cos_phase_beta[rows], self.sin_phase_beta[rows])

    def evaluate(self, t: FloatArray, rows: NDArray[np.intp] | slice = slice(None)
                 ) -> tuple[FloatArray, FloatArray]:
        """``alpha (b, n)`` and ``beta (b, E)`` at per-row times ``t (b,)`` for the selected rows
        (:func:`~consensus_env.dynamics.coefficients_at`; without time variation the stored
        arrays themselves)."""
        if not self.time_varying:
            return self.alpha_bar[rows], self.beta_bar[rows]
        return coefficients_at(np, self.arrays(rows), self.amplitude, np.asarray(t, dtype=np.float64))
