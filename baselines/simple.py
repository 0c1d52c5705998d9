"""Non-adaptive baselines: zero input, fixed-gain tracking, and the standard consensus protocol."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.base import BaseController, FloatArray
from consensus_env.errors import InvalidParameterError

__all__ = ["ConsensusProtocolController", "FixedGainController", "ZeroController", "validate_gains"]


def validate_gains(k: Any, n: int, *, require_positive: bool = True) -> FloatArray:
    """Feedback gains ``k (n,)`` from a scalar or ``n`` numbers, all finite and ``>= 0``.

    With ``require_positive`` at least one gain must be ``> 0`` (Lemma 1: ``L + diag(k)`` is then
    positive definite). Raises :class:`InvalidParameterError` naming ``k``.
    """
    try:
        arr = np.asarray(k, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"k: must be a number or {n} numbers, got {k!r}") from None
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InvalidParameterError(f"k: must be a number or {n} numbers (one per agent), got shape "
                                    f"{arr.shape}: {np.asarray(k).tolist()!r}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise InvalidParameterError(f"k: gains must be finite and >= 0, got {arr.tolist()}")
    if require_positive and not np.any(arr > 0):
        raise InvalidParameterError(
            f"k: at least one gain must be > 0 (Lemma 1: L + diag(k) must be positive definite), "
            f"got {arr.tolist()}"
        )
    return arr


class ZeroController(BaseController):
    """Open loop, ``u_i = 0`` (Remark 1, the paper's Figure 1)."""

    def _control(self, obs: FloatArray) -> FloatArray:
        return np.zeros(obs.shape[:2])


class FixedGainController(BaseController):
    """Fixed-gain tracking of the reference model, no adaptation: ``u_i = -k_i (x_i - r_i)``.

    Args:
        env: an env (or :class:`~baselines.base.ControlContext`).
        k: scalar or ``(n,)`` gains ``>= 0``, at least one ``> 0``.
    """

    def __init__(self, env: Any, *, k: Any = 5.0) -> None:
        super().__init__(env)
        self.k = validate_gains(k, self.n)

    def _control(self, obs: FloatArray) -> FloatArray:
        _, e, _, _ = self._split(obs)
        return -self.k * e


class ConsensusProtocolController(BaseController):
    """The standard consensus protocol, which ignores the uncertain coefficients:
    ``u_i = -gain * sum_{j~i} (x_i - x_j)`` over agent ``i``'s live neighbour slots.

    On a nominal plant (``alpha = beta = 0``) this is the Olfati-Saber--Murray protocol that
    reaches average consensus; on the uncertain plant the closed loop is
    ``dx/dt = (A(t) - gain L) x``, which need not.
    """

    def __init__(self, env: Any, *, gain: float = 1.0) -> None:
        super().__init__(env)
        if isinstance(gain, bool) or not isinstance(gain, (int, float, np.integer, np.floating)) or not (
                np.isfinite(gain) and gain > 0):
            raise InvalidParameterError(f"gain: must be a finite number > 0, got {gain!r}")
        self.gain = float(gain)

    def _control(self, obs: FloatArray) -> FloatArray:
        x, _, x_nbr, mask = self._split(obs)
        diff: NDArray[np.float64] = (x[:, :, None] - x_nbr) * mask
        return -self.gain * diff.sum(axis=2)
