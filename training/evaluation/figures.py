"""Paper-style figures of evaluation runs (matplotlib, Agg backend, imported lazily).

* ``figure1_zero.png``: ``x_i(t)`` under zero input, one panel per scenario (the paper's Figure 1);
* ``figure2_adaptive.png``: ``x_i(t)`` under the adaptive controller (Figure 2);
* ``figure2_estimates.png``: the adaptive estimates ``w_i(t)`` (solid) and ``w_ij(t)`` (dashed);
* ``trajectories_<policy>.png`` (and ``estimates_<policy>.png``) for any other policy.

The dotted line in trajectory panels is the average-consensus value ``mean(x(0))``.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.simulate import Trajectory
from training.files import save_with

PAPER_NAMES = {"zero": ("figure1_zero.png", None),
               "adaptive": ("figure2_adaptive.png", "figure2_estimates.png")}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "policy"


def _panel_title(tr: Trajectory) -> str:
    sc = tr.scenario
    if sc.name.startswith("paper-") and sc.alpha is not None and sc.beta is not None:
        a = ", ".join(f"{v:g}" for v in sc.alpha)
        b = ", ".join(f"{v:g}" for v in sc.beta)
        return f"({sc.name[6:]}) α=({a}), β=({b})"
    return f"{sc.name} (n={sc.n_agents})"


def _grid(count: int) -> tuple[int, int]:
    cols = 2 if count > 1 else 1
    return math.ceil(count / cols), cols


def _save(fig: Any, path: Path) -> None:
    save_with(path, lambda target: fig.savefig(target, dpi=110, format="png"), what="--plot")


def _panels(trajs: Sequence[Trajectory], title: str, path: Path, draw: Any) -> Path:
    """One figure with a panel per trajectory, ``draw(ax, trajectory)`` filling each; saved to ``path``."""
    plt = _pyplot()
    rows, cols = _grid(len(trajs))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows), squeeze=False)
    for ax, tr in zip(axes.flat, trajs, strict=False):
        draw(ax, tr)
    for ax in list(axes.flat)[len(trajs):]:
        ax.set_visible(False)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def plot_trajectories(trajs: Sequence[Trajectory], title: str, path: Path) -> Path:
    """``x_i(t)`` panels, one per trajectory."""
    def draw(ax: Any, tr: Trajectory) -> None:
        n = tr.x.shape[1]
        lw = 1.6 if n <= 6 else 0.6
        for i in range(n):
            ax.plot(tr.t, tr.x[:, i], lw=lw, label=f"$x_{{{i + 1}}}$" if n <= 6 else None)
        ax.axhline(float(np.mean(tr.x[0])), color="k", ls=":", lw=1.0, label="mean $x(0)$")
        ax.set_title(_panel_title(tr) + (" — diverged" if tr.diverged else ""), fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("$x_i(t)$")
        ax.grid(alpha=0.3)
        if n <= 6:
            ax.legend(fontsize=8, loc="best")

    return _panels(trajs, title, path, draw)


def plot_estimates(trajs: Sequence[Trajectory], title: str, path: Path) -> Path:
    """Estimate panels: ``w_i`` solid, ``w_ij`` dashed (labels when few)."""
    def draw(ax: Any, tr: Trajectory) -> None:
        est = tr.estimates or {}
        g = tr.scenario.graph
        few = g.n <= 6
        if "w_self" in est:
            for i in range(est["w_self"].shape[1]):
                ax.plot(tr.t, est["w_self"][:, i], lw=1.4 if few else 0.5,
                        label=f"$\\hat w_{{{i + 1}}}$" if few else None)
        if "w_edge" in est:
            for e in range(est["w_edge"].shape[1]):
                i, j = int(g.row[e]) + 1, int(g.col[e]) + 1
                ax.plot(tr.t, est["w_edge"][:, e], ls="--", lw=1.2 if few else 0.4,
                        label=f"$\\hat w_{{{i}{j}}}$" if few else None)
        ax.set_title(_panel_title(tr), fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("estimate")
        ax.grid(alpha=0.3)
        if few:
            ax.legend(fontsize=7, ncol=2, loc="best")

    return _panels(trajs, title, path, draw)


def write_figures(trajectories: dict[tuple[str, str], Trajectory], out_dir: str | os.PathLike[str]
                  ) -> list[Path]:
    """All figures for the evaluated (scenario, policy) runs; returns the written paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policies: list[str] = []
    for _, pol in trajectories:
        if pol not in policies:
            policies.append(pol)
    written: list[Path] = []
    for pol in policies:
        trajs = [tr for (_, p), tr in trajectories.items() if p == pol]
        traj_name, est_name = PAPER_NAMES.get(pol, (f"trajectories_{_safe(pol)}.png",
                                                    f"estimates_{_safe(pol)}.png"))
        label = {"zero": "zero input (Figure 1)", "adaptive": "adaptive controller (Figure 2)"}.get(pol, pol)
        written.append(plot_trajectories(trajs, f"Trajectories under {label}", out / traj_name))
        if est_name and any(tr.estimates for tr in trajs):
            written.append(plot_estimates([tr for tr in trajs if tr.estimates],
                                          f"Estimates of the {pol} controller", out / est_name))
    return written
