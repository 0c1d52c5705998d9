"""The backend seam: one small interface that steps cores and environments, two implementations.

* :mod:`consensus_env.backends.numpy` -- the reference: batched numpy, the formulas of
  :mod:`consensus_env.dynamics`, :mod:`consensus_env.rewards`, :mod:`consensus_env.metrics` and
  :mod:`consensus_env.observations` called as they are.
* :mod:`consensus_env.backends.numba` -- the compiled one (``pip install consensus_env[fast]``):
  the same operations as compiled kernels, one pass per row; its large-graph tricks (halo,
  padded edge slots, scratch layout) live there only. A test holds every kernel equal to the
  reference (bit for bit where the operations are the same, to round-off where numpy sums
  pairwise and the kernels in agent order).
* :mod:`consensus_env.backends.torch` -- the same step in torch, on the CPU or an accelerator
  (``pip install torch``; imported when asked for).

A :class:`Backend` offers:

* ``bind_core(core) -> CoreStep``: the core's step ``(x, r, u, t) -> CoreStepOutput`` (the new
  state before the divergence guard, which the core applies);
* ``bind_env(engine) -> EnvStep | None``: an environment's whole step in one call -- actions
  clipped and scaled, the core step, the step counter, the clipped state, local rewards,
  metrics and observations -> :class:`StepOutput`; ``None`` where the backend has no such step
  for that engine (the engine then composes it from the parts below);
* ``post_step(x, r, a, x0_mean, bound, control_cost, local) -> PostStep``: the clipped state,
  the local reward (``local``) and the metrics after a step;
* ``observe(builder, x, r, t, horizon, prev_action, scale=None) -> obs``: the local observations
  (``scale (B, n)``: the agents' scales of a scale-free builder).

:func:`get_backend` resolves a name (``"auto"``: numba when it is installed and not disabled by
``CONSENSUS_ENV_NUMBA=0``, else numpy; ``"torch"`` never by ``"auto"``) to its backend; the
engine and the core ask once.
"""

from __future__ import annotations

import importlib.util

from consensus_env.backends import numba as numba_backend
from consensus_env.backends import numpy as numpy_backend
from consensus_env.backends.base import (
    Backend,
    CoreResult,
    CoreStep,
    CoreStepOutput,
    EnvConstants,
    EnvStep,
    PostStep,
    StepMetrics,
    StepOutput,
)
from consensus_env.errors import InvalidParameterError

__all__ = ["BACKENDS", "Backend", "CoreResult", "CoreStep", "CoreStepOutput", "EnvConstants", "EnvStep",
           "PostStep", "StepMetrics", "StepOutput", "get_backend", "numba_available", "resolve_backend"]

BACKENDS = ("auto", "numpy", "numba", "torch")


def numba_available() -> bool:
    """Whether the compiled backend can run: numba installed and not disabled by
    ``CONSENSUS_ENV_NUMBA=0`` (:data:`consensus_env.backends.numba.AVAILABLE`)."""
    return bool(numba_backend.AVAILABLE)


def resolve_backend(backend: str) -> str:
    """``"auto"`` -> ``"numba"`` when :func:`numba_available`, else ``"numpy"``; ``"numba"``
    without numba, or ``"torch"`` without torch, raises
    :class:`~consensus_env.errors.InvalidParameterError`."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise InvalidParameterError(f"backend: must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "torch" and importlib.util.find_spec("torch") is None:
        raise InvalidParameterError("backend: 'torch' is not installed (pip install torch); "
                                    "use 'numpy' or 'auto'")
    if backend == "auto":
        return "numba" if numba_available() else "numpy"
    if backend == "numba" and not numba_available():
        why = ("not installed (pip install numba)" if not numba_backend.HAVE_NUMBA
               else "disabled by CONSENSUS_ENV_NUMBA=0")
        raise InvalidParameterError(f"backend: 'numba' is {why}; use 'numpy' or 'auto'")
    return backend


def get_backend(backend: str = "auto") -> Backend:
    """The backend module of a name (one of :data:`BACKENDS`; see :func:`resolve_backend`)."""
    name = resolve_backend(backend)
    if name == "torch":
        from consensus_env.backends import torch as torch_backend

        return torch_backend
    module: Backend = numba_backend if name == "numba" else numpy_backend
    return module
