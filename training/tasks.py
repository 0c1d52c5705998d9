"""The benchmark suite: named training / evaluation tasks, each with its exact command.

``consensus-train --task NAME`` runs a task's command (further flags override it);
``python -m training.tasks`` prints the tasks and their commands, ``--table REPORT.json ...`` the
benchmark table of trained tasks.

Every task trains on one distribution (the *train split*) and reports on it and on held-out
distributions (the *held-out split*, its ``--heldout-*`` flags: other graphs, larger coefficient
ranges, other ``n``; :func:`training.evaluation.report.heldout_eval_args`) through the same
evaluation code as ``consensus-eval``, with paired seeds.
"""

from __future__ import annotations

import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from consensus_env.errors import InvalidParameterError
from training import cli
from training.args import TasksArgs, parse
from training.evaluation.report import benchmark_table


@dataclass(frozen=True)
class Task:
    """A benchmark task: ``argv`` is the full ``consensus-train`` argument list."""

    name: str
    description: str
    argv: tuple[str, ...]
    heldout: str
    """what the held-out split is, in words (its ``--heldout-*`` flags in ``argv`` define it)"""

    @property
    def command(self) -> str:
        """The exact shell command (what ``consensus-train --task NAME`` runs)."""
        return "consensus-train " + shlex.join(self.argv)


def _task(name: str, description: str, heldout: str, *argv: str) -> Task:
    return Task(name=name, description=description, argv=argv, heldout=heldout)


#: The scenario, observations, training guards and held-out split of ``ring10-tv`` and ``ring10-tv-lstm``.
_RING10_TV = ("--scenario", "time-varying", "--prev-action", "--time-feature", "--reward-floor", "1.0",
              "--train-divergence-bound", "10.0", "--dt", "0.05", "--max-cycles", "400", "--num-envs", "8",
              "--heldout-scenario", "time-varying", "--heldout-set", "n_agents=20",
              "--heldout-set", "alpha_range=(0.25,2.0)", "--heldout-set", "beta_range=(0.25,2.0)",
              "--heldout-set", "amplitude=0.3")


TASKS: dict[str, Task] = {t.name: t for t in (
    _task("paper-random",
          "the paper's 3-agent line with randomised coefficients (beta down to 0.1, 25% antagonistic "
          "edges, random x0), covering Remark 1's four cases; previous action observed; dt and horizon "
          "of consensus-eval's defaults (0.01 s, 20 s)",
          "the four exact paper cases paper-a..d (Remark 1 / Figure 2)",
          "--algo", "ppo", "--scenario", "paper-a", "--prev-action",
          "--set", "alpha=None", "--set", "beta=None", "--set", "x0=None",
          "--set", "alpha_range=(0.5,1.5)", "--set", "beta_range=(0.1,1.5)",
          "--set", "antagonistic_fraction=0.25", "--set", "x0_range=(0.0,1.5)",
          "--dt", "0.01", "--max-cycles", "2000", "--num-envs", "16", "--timesteps", "4000000",
          "--heldout-scenario", "paper-a", "--heldout-scenario", "paper-b",
          "--heldout-scenario", "paper-c", "--heldout-scenario", "paper-d",
          "--out", "runs/paper-random-ppo"),
    _task("ring10-tv",
          "10-agent ring, sinusoidally time-varying random coefficients (amplitude 0.2, 1 rad/s); "
          "previous action and time feature observed; open-loop unstable, so trained with a reward floor "
          "and a training divergence bound of 10",
          "20-agent ring, coefficient ranges (0.25, 2.0), amplitude 0.3",
          "--algo", "ppo", *_RING10_TV, "--timesteps", "1500000", "--out", "runs/ring10-tv-ppo"),
    _task("ring10-tv-lstm",
          "ring10-tv with recurrent PPO (the memory baseline)",
          "as ring10-tv",
          "--algo", "recurrent-ppo", *_RING10_TV, "--timesteps", "400000", "--out", "runs/ring10-tv-lstm"),
    _task("smallworld30",
          "30-agent small-world graph (Watts-Strogatz), random constant coefficients, "
          "observations padded to 6 neighbour slots; reward floor and training divergence bound as ring10-tv",
          "the same family on 50 agents (another graph)",
          "--algo", "ppo", "--scenario", "constant", "--set", "graph=small-world",
          "--set", "n_agents=30", "--max-degree", "6", "--reward-floor", "1.0",
          "--train-divergence-bound", "10.0",
          "--dt", "0.05", "--max-cycles", "200", "--num-envs", "4", "--timesteps", "1500000",
          "--heldout-scenario", "constant", "--heldout-set", "graph=small-world",
          "--heldout-set", "n_agents=50", "--heldout-set", "graph_seed=1",
          "--out", "runs/smallworld30-ppo"),
)}


def get_task(name: str) -> Task:
    """The task named ``name``."""
    try:
        return TASKS[name]
    except KeyError:
        raise InvalidParameterError(f"task: unknown name {name!r}; known: {sorted(TASKS)}") from None


PROG = "python -m training.tasks"


def main(argv: Sequence[str] | None = None) -> int:
    """Every task and its command; ``--table REPORT.json ...``: the benchmark table of those reports."""
    ns = parse(TasksArgs, argv, PROG, main.__doc__)

    def body() -> None:
        if ns.table:
            print(benchmark_table(ns.table))
            return
        for t in TASKS.values():
            print(f"{t.name}: {t.description}\n  held out: {t.heldout}\n  {t.command}\n")

    return cli.run(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
