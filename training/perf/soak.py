"""Soak test: a long run of the native vector env (or the SB3 adapter) with autoresets.

Checks what a days-long training loop needs and prints the figures:

* **memory stays flat**: resident set size (``VmRSS`` of ``/proc/self/status``; no psutil) after
  a warm-up and at the end, its peak (``VmHWM``), sampled every tenth of the run, plus the number
  of live Python objects (``gc.get_objects``);
* **no drift in the reset state**: after all the resets, ``reset(seed=s)`` gives bit for bit the
  first observation (and the first ``--replay`` steps under fixed actions) that it gave at the
  start, and that a freshly built env gives;
* **nothing non-finite**: every observation and reward of the run is checked.

Usage::

    python -m training.perf.soak --steps 1000000 --num-envs 64 --max-cycles 50

``--steps`` counts vector-env steps (each steps all ``--num-envs`` rows); with these defaults the
rows go through ``64 * 10^6 / 51`` ~ 1.25 * 10^6 resets. Exit status 0 when the RSS grew by at
most ``--max-rss-growth-mb`` and nothing drifted, else 1. OpenBLAS / OpenMP are limited to one
thread (small matrices, see the module body), as for any one-core-per-process training worker.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: on these small matrices BLAS threads only synchronise

import gc  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from consensus_env.envs.vector_env import ConsensusVectorEnv  # noqa: E402
from consensus_env.errors import InvalidParameterError  # noqa: E402
from training import cli  # noqa: E402
from training.args import check_finite, check_seed, flag, option, parse_overrides  # noqa: E402
from training.files import PROBE_BYTES, check_writable, write_json  # noqa: E402


def proc_status_kb(key: str) -> int:
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``, ``VmHWM``); -1 where unavailable."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:  # pragma: no cover - not Linux
        pass
    return -1


@dataclass
class SoakResult:
    """Figures of one soak run. Memory in MiB; ``rss_samples`` as ``(step, MiB)``."""

    view: str
    scenario: str
    num_envs: int
    max_cycles: int
    steps: int
    env_steps: int
    resets: int
    wall_s: float
    rss_start_mb: float
    rss_end_mb: float
    rss_peak_mb: float
    objects_start: int
    objects_end: int
    first_obs_equal: bool
    replay_equal: bool
    fresh_env_equal: bool
    nonfinite: int
    rss_samples: list[tuple[int, float]] = field(default_factory=list)

    @property
    def rss_growth_mb(self) -> float:
        return self.rss_end_mb - self.rss_start_mb

    def ok(self, max_rss_growth_mb: float) -> bool:
        return (
            self.first_obs_equal
            and self.replay_equal
            and self.fresh_env_equal
            and self.nonfinite == 0
            and self.rss_growth_mb <= max_rss_growth_mb
        )


class _View:
    """One stepping interface over the vector env and the SB3 adapter: ``reset(seed) -> obs``,
    ``step(a (B, n)) -> (obs, reward, done (B,))``."""

    def __init__(
        self, view: str, num_envs: int, scenario: str, max_cycles: int, overrides: dict[str, Any]
    ) -> None:
        self.view = view
        if view == "vector":
            self.env: Any = ConsensusVectorEnv(num_envs, scenario, max_cycles=max_cycles, **overrides)
        elif view == "sb3":
            from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

            self.env = SharedPolicyVecEnv(num_envs, scenario, max_cycles=max_cycles, **overrides)
        else:
            raise InvalidParameterError(f"--view: must be vector or sb3, got {view!r}")
        self.b = num_envs
        self.n = int(self.env.scenario.n_agents)

    def reset(self, seed: int) -> np.ndarray:
        if self.view == "vector":
            return np.asarray(self.env.reset(seed=seed)[0])
        self.env.seed(seed)
        return np.asarray(self.env.reset())

    def step(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.view == "vector":
            obs, rew, term, trunc, _ = self.env.step(a)
            return obs, rew, term | trunc
        obs, rew, done, _ = self.env.step(a.reshape(self.b * self.n, 1))
        return obs, rew, done.reshape(self.b, self.n)[:, 0]

    def close(self) -> None:
        self.env.close()


def _replay(view: _View, seed: int, actions: np.ndarray) -> list[np.ndarray]:
    out = [view.reset(seed)]
    for a in actions:
        obs, rew, _ = view.step(a)
        out += [obs, np.asarray(rew)]
    return out


def _same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def soak(
    *,
    steps: int = 1_000_000,
    num_envs: int = 64,
    max_cycles: int = 50,
    scenario: str = "time-varying",
    overrides: dict[str, Any] | None = None,
    seed: int = 0,
    view: str = "vector",
    replay: int = 20,
    warmup: int | None = None,
    samples: int = 10,
    progress: bool = False,
) -> SoakResult:
    """Run the soak; see the module docstring. ``warmup`` steps (default ``min(steps // 100,
    10^4)``, at least 1) run before the starting RSS is read."""
    overrides = dict(overrides or {})
    v = _View(view, num_envs, scenario, max_cycles, overrides)
    b, n = v.b, v.n
    replay = max(0, min(replay, max_cycles - 1))  # within the first episode: no autoreset to count
    fixed = np.random.default_rng(seed + 1).uniform(-1.0, 1.0, (replay, b, n)).astype(np.float32)
    first = _replay(v, seed, fixed)
    resets = b
    autoreset_pending = np.zeros(b, dtype=bool)  # vector env: the row restarts on its next step
    rng = np.random.default_rng(seed + 2)
    warmup = max(1, min(steps // 100, 10_000)) if warmup is None else max(1, warmup)
    v.reset(seed)
    resets += b
    nonfinite = 0
    chunk = 1000
    done_steps = 0
    rss_start = objects_start = 0
    rss_samples: list[tuple[int, float]] = []
    sample_every = max(1, steps // max(samples, 1))
    t0 = time.perf_counter()
    while done_steps < steps:
        k = min(chunk, steps - done_steps)
        acts = rng.uniform(-1.0, 1.0, (k, b, n)).astype(np.float32)
        for i in range(k):
            obs, rew, done = v.step(acts[i])
            if view == "vector":
                resets += int(autoreset_pending.sum())
                autoreset_pending = done
            else:
                resets += int(done.sum())  # the SB3 adapter resets in the same step
            if not (np.isfinite(obs).all() and np.isfinite(rew).all()):
                nonfinite += 1
            done_steps += 1
            if done_steps == warmup:
                gc.collect()
                rss_start, objects_start = proc_status_kb("VmRSS"), len(gc.get_objects())
                rss_samples.append((done_steps, rss_start / 1024))
            elif done_steps % sample_every == 0 and done_steps > warmup:
                rss_samples.append((done_steps, proc_status_kb("VmRSS") / 1024))
        if progress:
            print(
                f"\rsoak: {done_steps}/{steps} steps, {resets} resets, "
                f"RSS {proc_status_kb('VmRSS') / 1024:.1f} MiB",
                end="",
                file=sys.stderr,
                flush=True,
            )
    wall = time.perf_counter() - t0
    if progress:
        print(file=sys.stderr)
    gc.collect()
    rss_end, objects_end = proc_status_kb("VmRSS"), len(gc.get_objects())
    again = _replay(v, seed, fixed)  # the reset after all the others, same seed
    resets += b
    fresh = _View(view, num_envs, scenario, max_cycles, overrides)
    fresh_first = _replay(fresh, seed, fixed)
    v.close()
    fresh.close()
    return SoakResult(
        view=view,
        scenario=scenario,
        num_envs=b,
        max_cycles=max_cycles,
        steps=steps,
        env_steps=steps * b,
        resets=resets,
        wall_s=wall,
        rss_start_mb=rss_start / 1024,
        rss_end_mb=rss_end / 1024,
        rss_peak_mb=proc_status_kb("VmHWM") / 1024,
        objects_start=objects_start,
        objects_end=objects_end,
        first_obs_equal=bool(np.array_equal(first[0], again[0])),
        replay_equal=_same(first, again),
        fresh_env_equal=_same(first, fresh_first),
        nonfinite=nonfinite,
        rss_samples=rss_samples,
    )


def format_result(r: SoakResult) -> str:
    lines = [
        f"soak: {r.view} env, scenario {r.scenario!r}, {r.num_envs} envs, max_cycles {r.max_cycles}",
        f"  steps {r.steps} (env-steps {r.env_steps}), resets {r.resets}, wall {r.wall_s:.1f} s "
        f"({r.env_steps / r.wall_s:.0f} env-steps/s)"
        if r.wall_s > 0
        else "",
        f"  RSS start {r.rss_start_mb:.1f} MiB, end {r.rss_end_mb:.1f} MiB "
        f"(growth {r.rss_growth_mb:+.2f} MiB), peak {r.rss_peak_mb:.1f} MiB",
        f"  Python objects start {r.objects_start}, end {r.objects_end} "
        f"({r.objects_end - r.objects_start:+d})",
        "  RSS samples (step: MiB): " + ", ".join(f"{s}: {m:.1f}" for s, m in r.rss_samples),
        f"  reset drift: first obs after the last reset == after the first: {r.first_obs_equal}; "
        f"replayed steps equal: {r.replay_equal}; fresh env equal: {r.fresh_env_equal}",
        f"  steps with a non-finite observation or reward: {r.nonfinite}",
    ]
    return "\n".join(line for line in lines if line)


PROG = "python -m training.perf.soak"


@dataclass
class SoakArgs:
    """Soak test: a long run of the native vector env (or the SB3 adapter) with autoresets."""

    steps: int = option("vector-env steps", 1_000_000)
    num_envs: int = option("environments stepped together", 64)
    max_cycles: int = option("steps per episode", 50)
    scenario: str = option("scenario name", "time-varying")
    set: list[str] = option("scenario override KEY=VALUE", factory=list, metavar="KEY=VALUE")
    seed: int = option("seed of the resets and actions", 0)
    view: str = option("the env stepped: vector (Gymnasium) or sb3 (the SB3 adapter)", "vector",
                       choices=("vector", "sb3"))
    max_rss_growth_mb: float = option("largest RSS growth (MiB) that passes", 50.0)
    json: str | None = option("also write the figures as JSON", None, metavar="PATH")
    progress: bool = option("print progress on stderr", True)

    def validate(self) -> None:
        for name in ("steps", "num_envs", "max_cycles"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"{flag(name)}: must be >= 1, got {getattr(self, name)}")
        check_seed("--seed", self.seed)
        check_finite("--max-rss-growth-mb", self.max_rss_growth_mb)


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0 when the RSS grew by at most ``--max-rss-growth-mb`` and nothing drifted,
    1 otherwise; 2 on bad input, 130 on Ctrl-C (:mod:`training.cli`)."""
    def body(ns: SoakArgs) -> int:
        overrides = parse_overrides(ns.set)
        if ns.json:
            check_writable(ns.json, "--json", probe_bytes=PROBE_BYTES)
        result = soak(steps=ns.steps, num_envs=ns.num_envs, max_cycles=ns.max_cycles, scenario=ns.scenario,
                      overrides=overrides, seed=ns.seed, view=ns.view, progress=ns.progress)
        print(format_result(result))
        if ns.json:
            write_json(ns.json, {**asdict(result), "rss_growth_mb": result.rss_growth_mb,
                                 "cpu_count": os.cpu_count()}, what="--json")
        ok = result.ok(ns.max_rss_growth_mb)
        print("soak: OK" if ok else "soak: FAILED")
        return 0 if ok else 1

    return cli.main(PROG, SoakArgs, body, argv, description=(__doc__ or "").split("\n\n")[0])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
