"""Rendering of one consensus episode: the graph coloured by ``x_i`` and the recent trajectories.

matplotlib is imported only when a renderer is built. ``rgb_array`` draws on an off-screen Agg
canvas (no pyplot, works headless) and returns an RGB ``uint8`` frame ``(H, W, 3)``; ``human``
opens a pyplot window when the active backend is interactive, and otherwise draws off-screen
and shows nothing (headless machines and CI), without warnings.
"""

from __future__ import annotations

from typing import Any

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from consensus_env.graphs import Graph

MAX_LINES = 16  # trajectories drawn (the first agents); every node is drawn in the graph panel
FIGSIZE = (8.0, 4.0)
DPI = 80  # -> 640 x 320 pixel frames


def interactive_backend() -> bool:
    """True when matplotlib's active backend opens windows."""
    import matplotlib

    backend = str(matplotlib.get_backend()).lower()
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        names = backend_registry.list_builtin(BackendFilter.INTERACTIVE)
    except ImportError:  # matplotlib < 3.9
        from matplotlib import rcsetup

        names = getattr(rcsetup, "interactive_bk")  # noqa: B009 (absent from newer stubs)
    return backend in {b.lower() for b in names}


def graph_layout(graph: Graph) -> NDArray[np.float64]:
    """Node positions ``(n, 2)``: a row for a line, a circle for a ring or complete graph,
    else a seeded spring layout (deterministic)."""
    n = graph.n
    if graph.name == "line":
        return np.stack([np.linspace(-1.0, 1.0, n), np.zeros(n)], axis=1)
    if graph.name in ("ring", "complete"):
        pos = nx.circular_layout(graph.to_networkx())
        return np.array([pos[i] for i in range(n)], dtype=np.float64)
    pos = nx.spring_layout(graph.to_networkx(), seed=0)
    return np.array([pos[i] for i in range(n)], dtype=np.float64)


class ConsensusRenderer:
    """Draws frames of one episode on one persistent figure.

    Args:
        graph: the communication graph.
        mode: ``"rgb_array"`` or ``"human"``.
        title: shown above the figure with the current time.
    """

    def __init__(self, graph: Graph, *, mode: str, title: str = "") -> None:
        from matplotlib.collections import LineCollection

        self.mode = mode
        self.title = title
        self._plt: Any = None
        if mode == "human" and interactive_backend():
            import matplotlib.pyplot as plt

            self._plt = plt
            fig = plt.figure(figsize=FIGSIZE, dpi=DPI)
            fig.show()
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            fig = Figure(figsize=FIGSIZE, dpi=DPI)
            FigureCanvasAgg(fig)
        self.fig = fig
        ax_g, ax_t = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.4]})
        self._ax_t = ax_t
        n = graph.n
        pos = graph_layout(graph)
        ax_g.add_collection(LineCollection(list(pos[graph.edges]), colors="0.65", linewidths=1.0, zorder=1))
        self._nodes = ax_g.scatter(pos[:, 0], pos[:, 1], c=np.zeros(n), cmap="viridis",
                                   s=max(12.0, 300.0 * min(1.0, 8.0 / n)), edgecolors="k", zorder=2)
        fig.colorbar(self._nodes, ax=ax_g, label=r"$x_i$", shrink=0.8)
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        pad = 0.15 * max(float((hi - lo).max()), 1.0)
        ax_g.set_xlim(lo[0] - pad, hi[0] + pad)
        ax_g.set_ylim(lo[1] - pad, hi[1] + pad)
        ax_g.set_aspect("equal")
        ax_g.axis("off")
        colors = [f"C{i % 10}" for i in range(min(n, MAX_LINES))]
        self._x_lines = [ax_t.plot([], [], lw=1.3, color=c)[0] for c in colors]
        self._r_lines = [ax_t.plot([], [], lw=0.8, ls="--", color=c)[0] for c in colors]
        self._target = ax_t.axhline(0.0, color="k", ls=":", lw=1.0)
        ax_t.set_xlabel("t [s]")
        ax_t.set_ylabel(r"$x_i$ (solid), $r_i$ (dashed)")
        self._suptitle = fig.suptitle(title)
        fig.subplots_adjust(left=0.02, right=0.98, bottom=0.14, top=0.88, wspace=0.25)

    def draw(self, t: NDArray[Any], x: NDArray[Any], r: NDArray[Any], *, target: float
             ) -> NDArray[np.uint8] | None:
        """Draw the history ``t (k,)``, ``x, r (k, n)`` (k >= 1) and the consensus ``target``.

        Returns the RGB frame ``(H, W, 3)`` in ``rgb_array`` mode, ``None`` in ``human`` mode.
        """
        x_now = x[-1]
        self._nodes.set_array(x_now)
        lo = float(min(x.min(), r.min(), target))
        hi = float(max(x.max(), r.max(), target))
        span = max(hi - lo, 1e-6)
        self._nodes.set_clim(lo, hi if hi > lo else lo + span)
        for i, (lx, lr) in enumerate(zip(self._x_lines, self._r_lines, strict=True)):
            lx.set_data(t, x[:, i])
            lr.set_data(t, r[:, i])
        self._target.set_ydata([target, target])
        t0, t1 = float(t[0]), float(t[-1])
        self._ax_t.set_xlim(t0, t1 if t1 > t0 else t0 + 1.0)
        self._ax_t.set_ylim(lo - 0.08 * span, hi + 0.08 * span)
        self._suptitle.set_text(f"{self.title}   t = {t1:.2f} s")
        if self._plt is not None:  # a window: draw and let the GUI process its events
            self.fig.canvas.draw_idle()
            self.fig.canvas.start_event_loop(1e-3)
            return None
        self.fig.canvas.draw()
        if self.mode == "human":
            return None
        buf = np.asarray(self.fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
        return np.ascontiguousarray(buf[:, :, :3])

    def close(self) -> None:
        if self._plt is not None:
            self._plt.close(self.fig)
            self._plt = None
