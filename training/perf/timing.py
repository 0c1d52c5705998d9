"""The timing harness of ``consensus-bench``: best-of-N timings, interleaved comparisons, a memory
bandwidth probe, and the model of the bytes an agent-step must move.

Every figure is the best of ``repeats`` timed runs of about ``budget_s / repeats`` seconds each,
after a warm-up call; wall and CPU seconds per call are both kept (CPU time, all threads, is the
steadier figure on a machine shared with other jobs).
"""

from __future__ import annotations

import contextlib
import itertools
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np

from consensus_env.backends import numba as kernels


class Timing(NamedTuple):
    """One figure: ``rate`` agent-steps/s, ``step_s`` wall and ``cpu_s`` CPU seconds per call (best
    of the repeats; CPU time counts all threads and is the steadier figure on a shared machine)."""

    rate: float
    step_s: float
    cpu_s: float


# ---------------------------------------------------------------------------- timing
def _calibrate(fn: Callable[[], Any], share_s: float) -> int:
    """Calls of ``fn`` that take about ``share_s`` seconds (after one warm-up call)."""
    fn()
    t0 = time.perf_counter()
    calls = 0
    while True:  # calibrate on a tenth of the share, at least one call
        fn()
        calls += 1
        if time.perf_counter() - t0 >= 0.1 * share_s:
            break
    return max(1, int(share_s / ((time.perf_counter() - t0) / calls)))


def _timed(fn: Callable[[], Any], calls: int) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls, (time.process_time() - c0) / calls


def cycling(step: Callable[[Any], Any], inputs: Iterable[Any]) -> Callable[[], None]:
    """``step(a)`` on the next of ``inputs`` (cycled), for :func:`measure`: the harness costs one
    ``next()`` per call, so the figures of fast candidates are not its overhead."""
    nxt = itertools.cycle(list(inputs)).__next__

    def call() -> None:
        step(nxt())

    return call


#: Calls of :func:`bounded_stepper` between restores of the initial state. Under ``u = 0`` the
#: uncontrolled plant grows (the paper's point): the core section's rows leave the divergence bound
#: after 900-1400 steps, and a diverged row is frozen, after which every step would time the guard
#: (numpy ``clip``/``where``) instead of the step. In 50 steps (``t = 0.5``) ``max |x|`` grows at
#: most ~2x from ``max |x0| = 1`` on those scenarios.
RESTORE_EVERY = 50


def bounded_stepper(core: Any, u: Any, after: Callable[[], Any] | None = None) -> Callable[[], None]:
    """``core.step(u)`` (then ``after()``), the core's initial ``x, r, t`` put back every
    :data:`RESTORE_EVERY` calls, so that the timed steps stay in the normal regime (no row diverged).
    The saved arrays stay valid: a step replaces the core's state arrays, it never writes them."""
    x0, r0, t0 = core.x, core.r, core.t
    restore = itertools.cycle([False] * (RESTORE_EVERY - 1) + [True]).__next__

    def step() -> None:
        core.step(u)
        if after is not None:
            after()
        if restore():
            core.x, core.r, core.t = x0, r0, t0

    return step


def diverged_note(core: Any) -> str:
    """A row's note when some row of ``core`` diverged while being timed (then the figure is not
    the step's): empty otherwise. Works for the numpy and the torch core."""
    if bool(core.diverged.any()):
        return "a row diverged while timed: the figure includes the guard path"
    return ""


def measure(fn: Callable[[], Any], agents: int, budget_s: float, repeats: int) -> Timing:
    """Best-of-``repeats`` seconds per call of ``fn`` (each repeat ~``budget_s / repeats``), after
    one warm-up call, as a :class:`Timing` of ``agents`` agent-steps per call."""
    calls = _calibrate(fn, budget_s / repeats)
    runs = [_timed(fn, calls) for _ in range(repeats)]
    best = min(w for w, _ in runs)
    return Timing(agents / best, best, min(c for _, c in runs))


def measure_group(fns: Sequence[tuple[Callable[[], Any], int]], budget_s: float, repeats: int
                  ) -> list[Timing]:
    """:func:`measure` of several candidates ``(fn, agents)``, their repeats interleaved
    (a, b, c, a, b, c, ...) so that a change of the machine's load during the run hits all alike:
    for the ratios."""
    calls = [_calibrate(fn, budget_s / repeats) for fn, _ in fns]
    runs: list[list[tuple[float, float]]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, (fn, _) in enumerate(fns):
            runs[k].append(_timed(fn, calls[k]))
    out = []
    for (_, agents), rk in zip(fns, runs, strict=True):
        best = min(w for w, _ in rk)
        out.append(Timing(agents / best, best, min(c for _, c in rk)))
    return out


def bandwidth_probe(megabytes: int, repeats: int = 5) -> float:
    """Memory bandwidth in GB/s from a large ``np.copyto``: (bytes read + bytes written) / time."""
    n = megabytes * 2**20 // 8
    src = np.ones(n)
    dst = np.empty_like(src)
    np.copyto(dst, src)  # fault the pages in
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return 2 * src.nbytes / best / 1e9


@contextlib.contextmanager
def numpy_fallback() -> Iterator[None]:
    """Run the block as if numba were absent: cores built inside take the numpy path, and the
    observation builder its numpy code."""
    saved = kernels.AVAILABLE
    kernels.AVAILABLE = False
    try:
        yield
    finally:
        kernels.AVAILABLE = saved


# ---------------------------------------------------------------------------- traffic model
def core_bytes(n: int, e: int, *, method: str, modes: int, itemsize: int, batch: int) -> float:
    """Bytes one agent-step of the core must at least read + write: the row's state ``x, r, u`` in
    and ``x, r`` out, ``t``, its coefficients (``alpha, beta``, plus ``cos, sin`` of the phases and
    weights when time-varying; ``Phi, Gamma`` for ``exact``), and the graph arrays shared by all
    rows (``indptr, col`` int64, ``xi``) once per step."""
    s = itemsize
    if method == "exact":
        row = 2 * n * n * s + 5 * n * s + 16
        shared = n * n * s
    else:
        row = 5 * n * s + 16 + (n + e) * s + (2 * (n + e) * modes * s + modes * (8 + s))
        shared = 8 * (n + 1) + 8 * e + e * s + n * s
    return (row + shared / batch) / n


def env_bytes(n: int, obs_size: int) -> float:
    """Bytes per agent-step an env adds to the core's: the action in (float64), the observation
    out (float32), the clipped state copies and the reward (float64)."""
    return 8 + 4 * obs_size + 16 + 8
