"""Figures of the conditions beyond the paper: the adaptive controller on a 30-agent graph with
and without link failures, and under imperfect neighbour information.

``python -m training.evaluation.beyond_figures --out docs/figures`` writes

* ``links_adaptive.png``: the same instance (seed) under the adaptive controller, without link
  failures and with Markov link failures (mean up ``--mean-up`` s, down ``--mean-down`` s):
  ``x_i(t)`` with ``r_i(t)`` dotted, the tracking error ``||x - r||``, and the fraction of links
  up with the connectivity ``lambda_2`` of the instantaneous graph;
* ``information_adaptive.png``: ``||x - r||`` of the same instance under exact information,
  measurement noise, delay and quantisation.

Every run goes through :func:`consensus_env.simulate.simulate` (the path of ``consensus-eval``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baselines import AdaptiveController, make_context
from consensus_env.scenarios import Scenario, make_scenario
from consensus_env.simulate import Trajectory, simulate
from training import cli
from training.args import option
from training.files import save_with

PROG = "python -m training.evaluation.beyond_figures"


@dataclass
class FiguresArgs:
    """Figures of the conditions beyond the paper (link failures, imperfect information)."""

    out: str = option("output folder", "docs/figures")
    graph: str = option("graph family", "small-world")
    n_agents: int = option("agents", 30)
    seed: int = option("seed of the instance", 0)
    horizon: float = option("seconds", 20.0)
    dt: float = option("control step in seconds", 0.01)
    k: float = option("feedback gain of the adaptive controller", 5.0)
    gamma: float = option("learning rate of the adaptive controller", 5.0)
    mean_up: float = option("mean time a link stays up (s)", 2.0)
    mean_down: float = option("mean time a link stays down (s)", 0.5)


def _run(sc: Scenario, args: FiguresArgs) -> Trajectory:
    ctx = make_context(sc, dt=args.dt)
    ctl = AdaptiveController(ctx, k=args.k, gamma=args.gamma)
    return simulate(sc, ctl, horizon=args.horizon, dt=args.dt, seed=args.seed, method="rk4")


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def links_figure(args: FiguresArgs, out: Path) -> Path:
    """``links_adaptive.png`` (see the module docstring)."""
    base = make_scenario("constant", graph=args.graph, n_agents=args.n_agents)
    failing = base.replace(link_model="markov", link_mean_up=args.mean_up, link_mean_down=args.mean_down)
    clean, lossy = _run(base, args), _run(failing, args)
    plt = _pyplot()
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    lossy_title = f"Markov link failures (up {args.mean_up:g} s, down {args.mean_down:g} s)"
    for a, tr, title in ((ax[0, 0], clean, "no link failures"), (ax[0, 1], lossy, lossy_title)):
        a.plot(tr.t, tr.x, lw=0.7)
        a.set_prop_cycle(None)
        a.plot(tr.t, tr.r, lw=0.7, ls=":")
        a.set_title(title)
        a.set_ylabel("x_i (solid), r_i (dotted)")
    for tr, label in ((clean, "no failures"), (lossy, "link failures")):
        ax[1, 0].semilogy(tr.t[1:], np.linalg.norm(tr.x - tr.r, axis=1)[1:], label=label)
    ax[1, 0].set_ylabel("||x - r||")
    ax[1, 0].legend()
    assert lossy.links is not None
    m = lossy.metrics()
    ax[1, 1].plot(lossy.t, lossy.links["up_fraction"], lw=0.8, label="fraction of links up")
    ax[1, 1].plot(lossy.t, lossy.links["lambda2"] / base.graph.lambda2, lw=0.8,
                  label="λ2(t) / λ2 of the designed graph")
    ax[1, 1].set_title(f"connected {100 * m['link_connected_fraction']:.0f}% of the time, mean λ2 "
                       f"{m['link_mean_lambda2']:.3f} (designed {base.graph.lambda2:.3f})", fontsize=10)
    ax[1, 1].legend(loc="lower right")
    for a in ax[1]:
        a.set_xlabel("t [s]")
    fig.suptitle(f"adaptive controller (k={args.k:g}, γ={args.gamma:g}) on a {args.n_agents}-agent "
                 f"{args.graph} graph, seed {args.seed}")
    fig.tight_layout()
    path = save_with(out / "links_adaptive.png", lambda target: fig.savefig(target, dpi=110, format="png"))
    plt.close(fig)
    return path


def information_figure(args: FiguresArgs, out: Path) -> Path:
    """``information_adaptive.png`` (see the module docstring)."""
    base = make_scenario("constant", graph=args.graph, n_agents=args.n_agents)
    cases: dict[str, dict[str, Any]] = {
        "noise σ=0.02 (neighbours and own)": {"obs_noise_std": 0.02, "own_noise_std": 0.02},
        "delay 5 steps (0.05 s)": {"delay_steps": 5}, "delay 30 steps (0.3 s)": {"delay_steps": 30},
        "quantisation 0.05": {"quantisation_step": 0.05}, "exact": {}}
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, ov in cases.items():
        tr = _run(base.replace(**ov), args)
        style = {"color": "k", "ls": "--"} if label == "exact" else {}
        ax.semilogy(tr.t[1:], np.linalg.norm(tr.x - tr.r, axis=1)[1:], lw=0.9, label=label, **style)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("||x - r||")
    ax.set_title(f"adaptive controller, {args.n_agents}-agent {args.graph} graph, seed {args.seed}")
    ax.legend()
    fig.tight_layout()
    path = save_with(out / "information_adaptive.png",
                     lambda target: fig.savefig(target, dpi=110, format="png"))
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    def body(args: FiguresArgs) -> None:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for path in (links_figure(args, out), information_figure(args, out)):
            print(f"wrote {path}")

    return cli.main(PROG, FiguresArgs, body, argv, description=(__doc__ or "").split("\n\n")[0])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
