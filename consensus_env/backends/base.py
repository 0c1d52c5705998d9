"""The backend interface (:class:`Backend`) and the records its steps return."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from consensus_env.observations import LocalObservation

Array = NDArray[Any]


class CoreStepOutput(NamedTuple):
    """One core step of every row, before the divergence guard: ``x, r (B, n)``, ``t (B,)``
    (``t + dt``), ``within (B,)`` (``|x| <= divergence_bound``, False for NaN), the number of rows
    whose input ``u`` was not finite (then nothing else is meaningful) and of rows not within."""

    x: Array
    r: Array
    t: Array
    within: NDArray[np.bool_]
    n_bad: int
    n_out: int


class EnvConstants(NamedTuple):
    """An environment's scalars that its fused step reads (:meth:`Backend.bind_env`):
    ``state_bound`` (where the state is clipped), ``control_cost``, ``horizon`` (seconds),
    ``max_cycles``, ``u_max``, and whether observations carry the previous action and the time
    feature."""

    state_bound: float
    control_cost: float
    horizon: float
    max_cycles: int
    u_max: float
    prev_action: bool
    time_feature: bool


class StepMetrics(NamedTuple):
    """The consensus metrics of a clipped state, each ``(B,)`` float64 (:mod:`consensus_env.metrics`)."""

    disagreement: NDArray[np.float64]
    tracking_error: NDArray[np.float64]
    final_error: NDArray[np.float64]


class PostStep(NamedTuple):
    """What follows a core step: the state clipped to ``+-bound`` ``xc, rc (B, n)``, the local
    rewards ``(B, n)`` float64 (``None`` unless asked for) and the metrics of the clipped state."""

    xc: Array
    rc: Array
    rewards: NDArray[np.float64] | None
    metrics: StepMetrics


class StepOutput(NamedTuple):
    """An environment step of every row (:meth:`Backend.bind_env`), all fresh arrays.

    ``x, r (B, n)``, ``t (B,)`` and ``within (B,)``: the core's new state before the guard, as in
    :class:`CoreStepOutput` (``ConsensusCore.commit`` takes either); ``rewards`` ``(B, n)`` (or
    ``(B n,)`` with agent rows) in the engine's reward dtype; ``rows (4, B)`` float64: ``t`` and the
    metrics of the clipped new state; ``flags (3, B)``: within the bound, terminated (False: the
    guard decides), truncated (``steps >= max_cycles``); ``obs`` the observations of the clipped new
    state; the numbers of rows with a non-finite action (then nothing was written, the step
    counter included), out of the bound, and truncated. A row out of the bound has the values of
    its unguarded state: the engine guards, then recomputes them.
    """

    x: Array
    r: Array
    t: NDArray[np.float64]
    within: NDArray[np.bool_]
    rewards: Array
    rows: NDArray[np.float64]
    flags: NDArray[np.bool_]
    obs: Array
    n_bad: int
    n_out: int
    n_ended: int

    @property
    def metrics(self) -> StepMetrics:
        """The metrics of the clipped new state (views of ``rows``)."""
        return StepMetrics(self.rows[1], self.rows[2], self.rows[3])


#: What ``ConsensusCore.commit`` reads of a step (``x, r, t, within, n_out``): either record.
CoreResult = CoreStepOutput | StepOutput
CoreStep = Callable[[Array, Array, Array, Array], CoreStepOutput]


class EnvStep(Protocol):
    """An engine's bound step: ``step(a, x, r, t, steps) -> StepOutput`` with ``steps (B,)``
    advanced in place. Its scratch ``xc, rc`` (the clipped new state) and ``action`` (the clipped
    actions) hold the last call's values and are overwritten by the next call."""

    xc: Array
    rc: Array
    action: NDArray[np.float64]

    def __call__(self, a: Array, x: Array, r: Array, t: Array, steps: NDArray[np.int64]) -> StepOutput: ...


class Backend(Protocol):
    """The interface of a backend module (see the module docstring)."""

    name: str

    def bind_core(self, core: Any) -> CoreStep: ...

    def bind_env(self, engine: Any) -> EnvStep | None: ...

    def post_step(self, x: Array, r: Array, a: Array | None, x0_mean: Array, bound: float,
                  control_cost: float, local: bool) -> PostStep: ...

    def observe(self, builder: LocalObservation, x: Array, r: Array, t: Array | None, horizon: float,
                prev_action: Array | None, scale: Array | None = None) -> Array: ...
