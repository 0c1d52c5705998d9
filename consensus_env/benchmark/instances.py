"""The benchmark's instance distribution: a scenario whose initial states are randomly negated,
scaled and shifted, so that the symmetry split (:data:`SYMMETRY_CASES`) lies in support.

:class:`TaskScenario` is a :class:`~consensus_env.scenarios.Scenario` with three more fields.
:meth:`TaskScenario.sample` draws the scenario's own instance (coefficients, ``x0``), then
three uniforms ``u_sign, u_scale, u_shift`` (always all three, whatever the fields say, so a
fixed transform of the same seed sees the same instance, link failures and noise), and returns

    x0' = sign * 10**ell * (x0 + shift * w),    w = the width of the x0 range,

``sign = x0_sign`` (``0``: ``-1`` if ``u_sign < 0.5`` else ``+1``), ``ell`` uniform in
``x0_log10_scale``, ``shift`` uniform in ``x0_shift``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from consensus_env.coefficients import CoefficientSample, FloatArray
from consensus_env.errors import InvalidParameterError
from consensus_env.scenarios import Scenario

#: The symmetry split: fixed transforms of the task's nominal initial states, name -> fields.
SYMMETRY_CASES: dict[str, dict[str, Any]] = {
    "nominal": {"x0_sign": 1, "x0_log10_scale": (0.0, 0.0), "x0_shift": (0.0, 0.0)},
    "negated": {"x0_sign": -1, "x0_log10_scale": (0.0, 0.0), "x0_shift": (0.0, 0.0)},
    "shifted": {"x0_sign": 1, "x0_log10_scale": (0.0, 0.0), "x0_shift": (1.0, 1.0)},
    "scaled-10x": {"x0_sign": 1, "x0_log10_scale": (1.0, 1.0), "x0_shift": (0.0, 0.0)},
}


@dataclass(frozen=True)
class TaskScenario(Scenario):
    """A :class:`Scenario` with the random initial-state transform of the module docstring.

    Attributes (beyond :class:`Scenario`'s):
        x0_sign: ``1``, ``-1``, or ``0`` for a random sign per episode.
        x0_log10_scale: range of ``log10`` of the scale factor.
        x0_shift: range of the shift, in widths of the x0 range (``x0_range``, or of a fixed ``x0``).
    """

    x0_sign: int = 1
    x0_log10_scale: tuple[float, float] = (0.0, 0.0)
    x0_shift: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.x0_sign not in (-1, 0, 1):
            raise InvalidParameterError(f"x0_sign: must be 1, -1 or 0 (random), got {self.x0_sign!r}")
        for name in ("x0_log10_scale", "x0_shift"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise InvalidParameterError(f"{name}: must be finite with low <= high, got {(lo, hi)!r}")

    @property
    def x0_width(self) -> float:
        """The width ``w`` the shift is measured in."""
        if self.x0 is None:
            return float(self.x0_range[1] - self.x0_range[0])
        return float(max(self.x0) - min(self.x0))

    @property
    def x0_reach(self) -> float:
        """The largest ``|x0'|`` the transform can produce."""
        lo, hi = self.x0_range if self.x0 is None else (min(self.x0), max(self.x0))
        w = self.x0_width
        ends = [v + s * w for v in (lo, hi) for s in self.x0_shift]
        return float(10.0 ** self.x0_log10_scale[1] * max(abs(v) for v in ends))

    def sample(self, rng: np.random.Generator) -> tuple[FloatArray, CoefficientSample]:
        """The scenario's instance, then the transform of ``x0`` (module docstring)."""
        x0, coeffs = super().sample(rng)
        u_sign, u_scale, u_shift = rng.random(3)
        sign = float(self.x0_sign) if self.x0_sign else (-1.0 if u_sign < 0.5 else 1.0)
        lo, hi = self.x0_log10_scale
        scale = 10.0 ** (lo + (hi - lo) * u_scale)
        slo, shi = self.x0_shift
        shift = (slo + (shi - slo) * u_shift) * self.x0_width
        return sign * scale * (x0 + shift), coeffs


def task_scenario(base: Scenario, **transform: Any) -> TaskScenario:
    """``base`` as a :class:`TaskScenario` with the given transform fields."""
    fields = {f: getattr(base, f) for f in base.__dataclass_fields__ if f != "description"}
    sc = TaskScenario(**fields, description=base.description, **transform)
    if sc.x0_reach > sc.divergence_bound:
        raise InvalidParameterError(f"x0 transform: initial states up to {sc.x0_reach:g} lie beyond "
                                    f"divergence_bound={sc.divergence_bound:g}")
    return sc
