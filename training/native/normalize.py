"""Running statistics of the native learner: the observation normaliser and ValueNorm.

:class:`RunningMoments` holds the exact mean and (population) variance of every sample it has
been given, batch by batch (Chan, Golub and LeVeque's parallel update, in float64): after
batches ``X_1 .. X_k`` it equals ``np.mean`` / ``np.var`` of their concatenation. The
observation normaliser is SB3's VecNormalize transform on it,
``z = clip((o - mean) / sqrt(var + eps), -clip, clip)`` (what a saved policy's ``obs_mean``,
``obs_var`` and ``normalizer`` hold); :class:`ValueNorm` is MAPPO's value normaliser (the
critic predicts returns in units of the running statistics of the returns; no PopArt rescaling
of the output layer), here with the statistics of all returns seen (MAPPO's ``beta -> 1``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class RunningMoments:
    """Mean and variance of all samples seen, per feature (module docstring).

    Args:
        shape: the shape of one sample (``()`` for scalars).
    """

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        self.mean: FloatArray = np.zeros(shape)
        self.var: FloatArray = np.ones(shape)
        self.count = 0

    def update(self, batch: NDArray[Any]) -> None:
        """Add ``batch (k, *shape)`` (any float dtype; read as float64)."""
        x = np.asarray(batch, dtype=np.float64)
        k = x.shape[0]
        if k == 0:
            return
        b_mean = x.mean(axis=0)
        b_var = x.var(axis=0)
        if self.count == 0:
            self.mean, self.var, self.count = b_mean, b_var, k
            return
        total = self.count + k
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * k + delta * delta * (self.count * k / total)
        self.mean = self.mean + delta * (k / total)
        self.var = m2 / total
        self.count = total


class ObsNormalizer:
    """``z = clip((o - mean) / sqrt(var + eps), -clip, clip)`` on running statistics (float64
    math, float32 out); without ``enabled``, the observations as float32 (the same array when they
    already are)."""

    EPS = 1e-8

    def __init__(self, size: int, *, clip: float, enabled: bool) -> None:
        self.moments = RunningMoments((size,))
        self.clip = float(clip)
        self.enabled = bool(enabled)

    def __call__(self, obs: NDArray[Any]) -> NDArray[np.float32]:
        if not self.enabled:
            return np.asarray(obs, dtype=np.float32)
        m = self.moments
        z = (np.asarray(obs, dtype=np.float64) - m.mean) / np.sqrt(m.var + self.EPS)
        return np.clip(z, -self.clip, self.clip).astype(np.float32)

    def update(self, obs: NDArray[Any]) -> None:
        if self.enabled:
            self.moments.update(obs)

    def spec(self) -> dict[str, float] | None:
        """The policy spec's ``normalizer`` entry (``None`` when disabled)."""
        return {"clip": self.clip, "eps": self.EPS} if self.enabled else None

    def weights(self) -> dict[str, NDArray[np.float64]]:
        """``obs_mean``, ``obs_var`` (nothing when disabled)."""
        if not self.enabled:
            return {}
        return {"obs_mean": self.moments.mean.copy(), "obs_var": self.moments.var.copy()}


class ValueNorm:
    """Value targets in units of the returns' running statistics; identity when disabled.

    :meth:`update` adds returns; :meth:`normalize` maps returns to the critic's units,
    :meth:`denormalize` the critic's output back (``sqrt(var + eps)`` as the scale)."""

    EPS = 1e-5

    def __init__(self, *, enabled: bool) -> None:
        self.moments = RunningMoments(())
        self.enabled = bool(enabled)

    def update(self, returns: NDArray[Any]) -> None:
        if self.enabled:
            self.moments.update(np.asarray(returns).reshape(-1))

    def _affine(self) -> tuple[float, float]:
        if not self.enabled:
            return 0.0, 1.0
        return float(self.moments.mean), float(np.sqrt(self.moments.var + self.EPS))

    def normalize(self, values: Any) -> Any:
        mean, std = self._affine()
        return (values - mean) / std

    def denormalize(self, values: Any) -> Any:
        mean, std = self._affine()
        return values * std + mean
