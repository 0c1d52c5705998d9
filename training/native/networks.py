"""The native learner's actor and critic: an MLP, optionally followed by a GRU cell, and a linear head.

Layers are named as the saved policy format names its weights (:mod:`consensus_env.policies`):
``pre.{k}`` (Linear, then the activation), ``cell`` (``torch.nn.GRUCell``, gates ``r, z, n``),
``head`` (Linear to the output, no activation), so :meth:`Network.arrays` is what the policy
file stores. Initialisation as SB3's PPO: orthogonal weights, gain ``sqrt 2`` on the hidden
layers, the head's gain given (0.01 for the policy mean, 1 for the value), zero biases; the
GRU cell orthogonal with gain 1 (CleanRL's recurrent PPO). The actor's Gaussian has a
state-independent log-std (:class:`Actor`).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

ACTIVATION_MODULES = {"tanh": nn.Tanh, "relu": nn.ReLU}
HIDDEN_GAIN = math.sqrt(2.0)
POLICY_GAIN = 0.01
VALUE_GAIN = 1.0
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _ortho(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


class Network(nn.Module):
    """``in_size -> pre (MLP) -> [GRU cell of cell_size] -> head (out_size)``.

    Args:
        in_size: input width; pre: hidden widths (the activation after each); activation:
            ``"tanh"`` or ``"relu"``; cell_size: a GRU cell after ``pre`` (0: none);
            out_size: the head's width; head_gain: its orthogonal gain.
    """

    def __init__(self, in_size: int, pre: tuple[int, ...], activation: str, *, cell_size: int = 0,
                 out_size: int = 1, head_gain: float = 1.0) -> None:
        super().__init__()
        widths = [in_size, *pre]
        self.pre = nn.ModuleList(_ortho(nn.Linear(a, b), HIDDEN_GAIN) for a, b in itertools.pairwise(widths))
        self.act = ACTIVATION_MODULES[activation]()
        self.cell: nn.GRUCell | None = None
        last = widths[-1]
        if cell_size:
            self.cell = nn.GRUCell(last, cell_size)
            for name, p in self.cell.named_parameters():
                if name.startswith("weight"):
                    nn.init.orthogonal_(p, gain=1.0)
                else:
                    nn.init.zeros_(p)
            last = cell_size
        self.head = _ortho(nn.Linear(last, out_size), head_gain)

    @property
    def cell_size(self) -> int:
        return 0 if self.cell is None else self.cell.hidden_size

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The ``pre`` MLP of ``x (..., in_size)``."""
        for layer in self.pre:
            x = self.act(layer(x))
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The feed-forward network (no cell): ``(..., out_size)``."""
        return self.head(self.features(x))

    def step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One recurrent step of ``x (R, in_size)`` from ``h (R, cell_size)``: ``(out, h')``."""
        assert self.cell is not None  # (internal: only recurrent networks are stepped)
        h = self.cell(self.features(x), h)
        return self.head(h), h

    def sequence(self, x: torch.Tensor, h0: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """Outputs ``(M, L, out_size)`` of chunks ``x (M, L, in_size)`` from ``h0 (M, cell_size)``;
        ``starts (M, L)``: an episode starts at that step (the state is zeroed first)."""
        assert self.cell is not None
        f = self.features(x)
        keep = 1.0 - starts.to(f.dtype)
        h, out = h0, []
        for k in range(x.shape[1]):
            h = self.cell(f[:, k], h * keep[:, k, None])
            out.append(h)
        return self.head(torch.stack(out, dim=1))

    def arrays(self) -> dict[str, NDArray[np.float32]]:
        """The weights under the policy format's names, float32 numpy copies."""
        out = {}
        for name, p in self.state_dict().items():
            out[name] = p.detach().cpu().numpy().astype(np.float32, copy=True)
        return out


class Actor(nn.Module):
    """The policy: a :class:`Network` giving the mean of a Gaussian whose log-std is one learned
    number per action (state-independent, SB3's ``log_std``)."""

    def __init__(self, net: Network, log_std_init: float) -> None:
        super().__init__()
        self.net = net
        self.log_std = nn.Parameter(torch.full((1,), float(log_std_init)))

    def log_prob(self, actions: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """``log N(actions; mean, exp(log_std)^2)``, shapes ``(...)`` of ``actions``."""
        z = (actions - mean) * torch.exp(-self.log_std)
        return -0.5 * z * z - self.log_std - LOG_SQRT_2PI

    def entropy(self) -> torch.Tensor:
        """The Gaussian's entropy (the same for every state)."""
        return (0.5 + LOG_SQRT_2PI + self.log_std).sum()
