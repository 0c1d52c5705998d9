"""Memory and work estimates, checked before anything large is allocated or run.

A graph, a scenario or an environment whose arrays cannot fit is refused with a
:class:`~consensus_env.errors.MemoryLimitError` (a ``ValueError`` and a ``MemoryError``) that
names the parameter, the estimated size and the limit, instead of being killed by the
operating system's out-of-memory killer part-way through.

The limit is half of the memory available when the check runs (``MemAvailable`` of
``/proc/meminfo``, capped by a cgroup's ``memory.max``; ``os.sysconf`` elsewhere). Override it
with the environment variable ``CONSENSUS_ENV_MEMORY_LIMIT``: a size in bytes (suffixes ``K``,
``M``, ``G``, ``T``, powers of 1024, e.g. ``64G``), or ``off`` to switch the check off.

The estimates are pure functions of the sizes (no allocation) and err on the large side; they
count the arrays an environment keeps per row (core state, coefficients, observations, link
and channel state) and what building a graph costs. The environment engine calls
:func:`check_memory` with :func:`scenario_bytes` for its batch size.

Work: one step of a core must finish. :func:`check_work` (called by every
:class:`~consensus_env.core.ConsensusCore` before it allocates its state) refuses more than
:data:`MAX_SUBSTEPS` RK4 substeps per step, and a step whose work, :func:`step_work` (about one
unit per row, node or directed edge and substep; a compiled kernel does some 10^8 units a second
on one core), exceeds :data:`DEFAULT_WORK_LIMIT`. The message names the sizes and how to ask for
a smaller run. ``CONSENSUS_ENV_WORK_LIMIT`` sets the work limit (a number of units, e.g.
``1e12``) or ``off`` switches both checks off.
"""

from __future__ import annotations

import math
import os
from typing import Any

from consensus_env.checks import brief
from consensus_env.errors import InvalidParameterError, MemoryLimitError

ENV_VAR = "CONSENSUS_ENV_MEMORY_LIMIT"
#: Fraction of the available memory one object may claim by default.
DEFAULT_FRACTION = 0.5
#: Bytes per node plus edge of a networkx graph while a family is generated (at peak: ~250 to
#: ~560 for rings, grids, stars and complete graphs, ~800 for scale-free ones).
NETWORKX_BYTES = 1000
#: Bytes per node plus edge of a :class:`~consensus_env.graphs.Graph`'s own arrays and their
#: construction (sorting, CSR order, connectivity), at peak.
GRAPH_BYTES = 200
#: Bytes of dense Laplacians a link model's connectivity check builds at once (links.py).
_LAPLACIANS_AT_ONCE = 64 * 2**20
_SUFFIX = {"": 1, "B": 1, "K": 1024, "M": 1024**2, "G": 1024**3, "T": 1024**4}

WORK_ENV_VAR = "CONSENSUS_ENV_WORK_LIMIT"
#: Most RK4 substeps per step: ten times what ``substeps="auto"`` ever picks
#: (:data:`consensus_env.core.MAX_AUTO_SUBSTEPS`).
MAX_SUBSTEPS = 100_000
#: Most work units (:func:`step_work`) in one step by default: a minute or two of one core.
DEFAULT_WORK_LIMIT = 1e10
#: Work units of one RK4 substep whatever its size (the per-substep cost of the numpy backend's
#: array calls, about 70 us, at the compiled kernel's ~10 ns per unit).
SUBSTEP_OVERHEAD = 1000


def available_bytes() -> int | None:
    """Memory available now, in bytes, or ``None`` where it cannot be read."""
    avail: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (AttributeError, ValueError, OSError):
            avail = None
    cgroup = _cgroup_headroom()
    if cgroup is not None:
        avail = cgroup if avail is None else min(avail, cgroup)
    return avail


def _cgroup_headroom() -> int | None:
    """``memory.max - memory.current`` of this process's cgroup (v2), if it has a limit."""
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current", encoding="ascii") as f:
            current = int(f.read().strip())
        return max(int(limit) - current, 0)
    except (OSError, ValueError):
        return None


def parse_size(text: str) -> int:
    """``"64G"`` -> bytes (suffixes K, M, G, T are powers of 1024)."""
    s = text.strip().upper().removesuffix("IB").removesuffix("B")
    unit = s[-1:] if s[-1:] in _SUFFIX else ""
    number = s[: len(s) - len(unit)]
    value = float(number) * _SUFFIX[unit]
    if not (math.isfinite(value) and value > 0):
        raise ValueError(text)
    return int(value)


def memory_limit() -> tuple[int | None, str]:
    """The limit in bytes (``None``: no limit) and where it comes from, for messages."""
    raw = os.environ.get(ENV_VAR, "").strip()
    if raw.lower() in ("off", "none", "unlimited"):
        return None, f"{ENV_VAR}={raw}"
    if raw:
        try:
            return parse_size(raw), f"{ENV_VAR}={raw}"
        except (ValueError, IndexError):
            raise MemoryLimitError(
                f"{ENV_VAR}: must be a size in bytes (e.g. 8G, 512M) or 'off', got {brief(raw)}"
            ) from None
    avail = available_bytes()
    if avail is None:
        return None, "available memory unknown"
    return int(avail * DEFAULT_FRACTION), f"{DEFAULT_FRACTION:.0%} of the {format_bytes(avail)} available"


def format_bytes(nbytes: float) -> str:
    """``1.5 TB``-style size (powers of 1000, three significant digits)."""
    if not math.isfinite(nbytes):
        return "more than any machine has"
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.3g} {unit}"
    return f"{int(nbytes)} B"


def check_memory(nbytes: float, *, param: str, what: str) -> None:
    """Raise :class:`MemoryLimitError` if ``nbytes`` exceeds :func:`memory_limit`.

    Args:
        nbytes: the estimate.
        param: the parameter(s) that set the size, named first in the message (``"n_agents"``).
        what: what would be allocated (``"a 'ring' graph on 3000000000 agents"``).
    """
    limit, source = memory_limit()
    if limit is None or nbytes <= limit:
        return
    raise MemoryLimitError(
        f"{param}: {what} needs about {format_bytes(nbytes)}, more than the limit of "
        f"{format_bytes(limit)} ({source}); reduce {param}, or set {ENV_VAR} to a larger size "
        "(or 'off') if the machine really has the memory"
    )


# ---------------------------------------------------------------------------- estimates
def as_float(v: Any) -> float:
    """``float(v)``, or ``inf`` for an int too large for a float (sizes beyond any memory)."""
    try:
        return float(v)
    except OverflowError:
        return math.inf


def graph_bytes(n: float, m: float, *, networkx: bool = False) -> float:
    """Peak bytes of building a graph on ``n`` nodes with ``m`` undirected edges (``networkx``:
    generated as a networkx graph first, as the named families are)."""
    per = GRAPH_BYTES + (NETWORKX_BYTES if networkx else 0)
    return float(per) * (as_float(n) + as_float(m))


def env_bytes(n: float, m: float, max_degree: float, *, batch_size: float = 1, num_modes: float = 0,
              method: str = "rk4", delay_steps: float = 0, channel: bool = False, links: bool = False,
              obs_extra: float = 0) -> float:
    """Peak bytes of an environment of ``batch_size`` rows on a graph of ``n`` nodes, ``m``
    undirected edges and maximum degree ``max_degree`` (excluding the graph itself), while it
    is built, reset and stepped.

    Counted in float64 entries (8 bytes) per row: the core's state, its RK4 stages and the
    step's copies (``24 n``), the coefficients and their phases (``(n + 2m) (1 + 4 num_modes)``),
    the observations of ``S = 3 + 3 max_degree + obs_extra`` entries per agent and their
    temporaries (``4 n S``), rewards and metrics (``8 n``); the exact method's ``Phi, Gamma``
    and the matrix exponentials that make them (``32 n^2``); a channel's delay buffers
    (``2 n (delay_steps + 1)``), noise and received values (``n (6 max_degree + 1)``); a link
    model's states (``m``). Shared by all rows: the reference model's ``expm`` (``8 n^2``, exact
    method), the dense Laplacians of a link model's connectivity check (``3 n^2`` per link
    state, as many at once as fit in 64 MB, at least one) and 1 MiB of Python objects.
    """
    b, n, e, d = as_float(batch_size), as_float(n), 2.0 * as_float(m), as_float(max_degree)
    per_row = 24 * n + (n + e) * (1 + 4 * as_float(num_modes)) + 4 * n * (3 + 3 * d + obs_extra) + 8 * n
    if method == "exact":
        per_row += 32 * n * n
    if channel:
        per_row += 2 * n * (as_float(delay_steps) + 1) + n * (6 * d + 1)
    if links:
        per_row += e / 2
    total = 8 * b * per_row + 2**20
    if method == "exact":
        total += 8 * 8 * n * n
    if links:
        at_once = min(b, max(1.0, _LAPLACIANS_AT_ONCE / (8 * n * n)))
        total += 8 * 3 * n * n * at_once
    return total


def trajectory_bytes(steps: float, rows: float, n_agents: float) -> float:
    """Bytes of a recorded run of ``rows`` episodes of ``steps`` steps on ``n_agents`` agents
    (:func:`consensus_env.simulate.record`): ``x``, ``r`` and ``u`` per agent and two link
    statistics per row, float64, at each of the ``steps + 1`` times."""
    return 8.0 * (as_float(steps) + 1) * as_float(rows) * (3 * as_float(n_agents) + 2)


def check_trajectory(steps: float, rows: float, n_agents: float, *, param: str) -> None:
    """Raise :class:`MemoryLimitError` if a recorded run (:func:`trajectory_bytes`) would not fit;
    ``param`` names the parameters that set its size (``"seeds, horizon, dt"``)."""
    check_memory(trajectory_bytes(steps, rows, n_agents), param=param,
                 what=f"a trajectory of {int(steps) + 1} steps x {int(rows)} rows x {int(n_agents)} agents")


def _env_sizes(scenario: Any, method: str) -> dict[str, Any]:
    """:func:`env_bytes` arguments (other than ``batch_size``) of an environment over ``scenario``."""
    g = scenario.graph
    tv = scenario.time_varying
    if method == "auto":
        method = "exact" if not tv and scenario.link_model == "none" and g.n <= 64 else "rk4"
    return {"n": g.n, "m": g.m, "max_degree": g.max_degree,
            "num_modes": scenario.num_modes, "method": method,
            "delay_steps": scenario.delay_steps, "channel": scenario.imperfect_information,
            "links": scenario.link_model != "none"}


def scenario_bytes(scenario: Any, *, batch_size: int = 1, method: str = "auto", obs_extra: int = 0) -> float:
    """:func:`env_bytes` of an environment of ``batch_size`` rows over ``scenario`` (a
    :class:`~consensus_env.scenarios.Scenario`); ``method="auto"`` counts the exact method's
    matrices where the engine would pick it (constant coefficients, ``n <= 64``, no link model)."""
    return env_bytes(**_env_sizes(scenario, method), batch_size=batch_size, obs_extra=obs_extra)


def check_scenario(scenario: Any, *, batch_size: int = 1, method: str = "auto", obs_extra: int = 0) -> None:
    """Raise :class:`MemoryLimitError` if an environment of ``batch_size`` rows over ``scenario``
    would not fit (:func:`scenario_bytes`); the message names the parameter whose arrays
    dominate (``n_agents``, ``delay_steps`` or ``link_model``; ``batch_size`` first for more
    than one row).

    The environment engine calls this with its batch size and method (``obs_extra``: the
    observation entries beyond :class:`~consensus_env.observations.LocalObservation`'s
    ``3 + 3 D``); :func:`~consensus_env.scenarios.make_scenario` calls it for one row.
    """
    sizes = _env_sizes(scenario, method)
    total = env_bytes(**sizes, batch_size=batch_size, obs_extra=obs_extra)
    limit, _ = memory_limit()
    if limit is None or total <= limit:
        return
    rest: dict[str, Any] = {"batch_size": batch_size, "obs_extra": obs_extra}
    no_delay = env_bytes(**{**sizes, "delay_steps": 0}, **rest)
    plain = env_bytes(**{**sizes, "delay_steps": 0, "links": False}, **rest)
    parts = {"n_agents": plain, "delay_steps": total - no_delay, "link_model": no_delay - plain}
    param = max(parts, key=lambda k: parts[k])
    many = as_float(batch_size) > 1
    g = scenario.graph
    rows = f"{brief(batch_size)} rows" if many else "one episode"
    check_memory(total, param=f"batch_size, {param}" if many else param,
                 what=f"{rows} of scenario {scenario.name!r} (n_agents={g.n}, max degree {g.max_degree}, "
                      f"delay_steps={brief(scenario.delay_steps)}, link_model={scenario.link_model!r})")


# ---------------------------------------------------------------------------- work per step
def work_limit() -> tuple[float | None, str]:
    """The work limit in units per step (``None``: no limit, and no substeps bound) and where it
    comes from, for messages."""
    raw = os.environ.get(WORK_ENV_VAR, "").strip()
    if not raw:
        return DEFAULT_WORK_LIMIT, f"the default; {WORK_ENV_VAR} sets it"
    if raw.lower() in ("off", "none", "unlimited"):
        return None, f"{WORK_ENV_VAR}={raw}"
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise InvalidParameterError(f"{WORK_ENV_VAR}: must be a number of work units per step > 0 (e.g. "
                                    f"1e12) or 'off', got {raw[:40]!r}")
    return value, f"{WORK_ENV_VAR}={raw}"


def step_work(n: float, e: float, *, batch_size: float, method: str, substeps: float) -> float:
    """Work units of one step of ``batch_size`` rows on ``n`` nodes and ``e`` directed edges:
    ``substeps (B (n + e) + SUBSTEP_OVERHEAD)`` for RK4, ``B (2 n^2 + n)`` for the exact method
    (``Phi x + Gamma u`` per row)."""
    b, n, e = as_float(batch_size), as_float(n), as_float(e)
    if method == "exact":
        return b * (2.0 * n * n + n)
    return as_float(substeps) * (b * (n + e) + SUBSTEP_OVERHEAD)


def check_work(n: int, e: int, *, batch_size: int, method: str, substeps: int) -> None:
    """Raise :class:`InvalidParameterError` when a core asks for more than :data:`MAX_SUBSTEPS`
    RK4 substeps per step, or one step's :func:`step_work` exceeds
    :func:`work_limit`; the message names the parameters, the size and how to make the run
    smaller."""
    limit, source = work_limit()
    if limit is None:
        return
    if substeps > MAX_SUBSTEPS:
        raise InvalidParameterError(
            f"substeps: {brief(substeps)} RK4 substeps per step; at most {MAX_SUBSTEPS} are allowed; use "
            "substeps='auto' (the fewest that integrate the scenario accurately) or fewer substeps (a "
            f"smaller dt needs fewer per step), or set {WORK_ENV_VAR}=off")
    work = step_work(n, e, batch_size=batch_size, method=method, substeps=substeps)
    if work <= limit:
        return
    raise InvalidParameterError(
        f"batch_size, n_agents, substeps: one step of {brief(batch_size)} rows x ({n} agents + {e} directed "
        f"edges){f' x {brief(substeps)} substeps' if method != 'exact' else ' (exact method)'} is about "
        f"{work:.3g} work units, more than the limit of {limit:.3g} ({source}); use fewer rows, agents "
        f"or substeps, or set {WORK_ENV_VAR} to a larger number (or 'off')")
