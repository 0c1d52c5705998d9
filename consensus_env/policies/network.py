"""The saved actor's arrays and its forward pass, in numpy (float64 math), as torch computes it.

Weight names and shapes (torch conventions: a ``Linear`` weight is ``(out, in)``; the cells' gate
rows in torch's order) for a :class:`~consensus_env.policies.spec.NetworkSpec` reading ``size``
inputs:

==============================================  ==========================  ==========================
name                                            shape                       role
==============================================  ==========================  ==========================
``obs_mean``, ``obs_var`` (with a normaliser)   ``(size,)``                 ``z = clip((o - mean) /
                                                                            sqrt(var + eps), +-clip)``
``pre.{k}.weight``, ``pre.{k}.bias``            ``(pre[k], in)``, ``(pre[k],)``   then the activation
``cell.weight_ih``, ``cell.weight_hh``          ``(G H, in)``, ``(G H, H)``  GRU: G = 3, rows r, z, n;
``cell.bias_ih``, ``cell.bias_hh``              ``(G H,)``                  LSTM: G = 4, rows i, f, g, o
``post.{k}.weight``, ``post.{k}.bias``          ``(post[k], in)``, ...      then the activation
``head.weight``, ``head.bias``                  ``(A, last)``, ``(A,)``     the action mean (A = 1, or
                                                                            ``joint_agents``)
==============================================  ==========================  ==========================

The cells, for input ``x`` and state ``h`` (GRU) or ``(h, c)`` (LSTM), ``W x`` meaning
``x @ W.T + b``::

    GRU:  r = σ(W_ir x + W_hr h), z = σ(W_iz x + W_hz h), n = tanh(W_in x + r ⊙ (W_hn h)),
          h' = (1 - z) ⊙ n + z ⊙ h
    LSTM: i, f, o = σ(...), g = tanh(...), c' = f ⊙ c + i ⊙ g, h' = o ⊙ tanh(c')

(each term with its own bias, ``b_hn`` inside ``r ⊙ (...)`` as torch). The action is
``clip(head, -1, 1)`` or ``tanh(head)`` (``squash``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.policies.spec import NetworkSpec

FloatArray = NDArray[np.float64]
#: Recurrent state: ``None`` (an MLP), ``h (rows, H)`` (GRU) or ``(h, c)`` (LSTM).
State = Any

_GATES = {"gru": 3, "lstm": 4}


def weight_shapes(net: NetworkSpec, size: int, actions: int = 1, *, normalizer: bool = False
                  ) -> dict[str, tuple[int, ...]]:
    """Every array name of a network reading ``size`` inputs and its shape (module docstring)."""
    shapes: dict[str, tuple[int, ...]] = {}
    if normalizer:
        shapes["obs_mean"] = shapes["obs_var"] = (size,)
    width = size
    for k, w in enumerate(net.pre):
        shapes[f"pre.{k}.weight"], shapes[f"pre.{k}.bias"] = (w, width), (w,)
        width = w
    if net.cell is not None:
        g, h = _GATES[net.cell], net.cell_size
        shapes.update({"cell.weight_ih": (g * h, width), "cell.weight_hh": (g * h, h),
                       "cell.bias_ih": (g * h,), "cell.bias_hh": (g * h,)})
        width = h
    for k, w in enumerate(net.post):
        shapes[f"post.{k}.weight"], shapes[f"post.{k}.bias"] = (w, width), (w,)
        width = w
    shapes["head.weight"], shapes["head.bias"] = (actions, width), (actions,)
    return shapes


def sigmoid(x: FloatArray) -> FloatArray:
    """``1 / (1 + exp(-x))`` without overflow for any finite ``x``."""
    e = np.exp(-np.abs(x))
    out: FloatArray = np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return out


def _activate(x: FloatArray, activation: str) -> FloatArray:
    return np.tanh(x) if activation == "tanh" else np.maximum(x, 0.0)


def _linear(w: Mapping[str, FloatArray], name: str, x: FloatArray) -> FloatArray:
    out: FloatArray = x @ w[f"{name}.weight"].T + w[f"{name}.bias"]
    return out


def _mlp(w: Mapping[str, FloatArray], prefix: str, widths: tuple[int, ...], x: FloatArray,
         activation: str) -> FloatArray:
    for k in range(len(widths)):
        x = _activate(_linear(w, f"{prefix}.{k}", x), activation)
    return x


def zero_state(net: NetworkSpec, rows: int) -> State:
    """The state at an episode start for ``rows`` rows."""
    if net.cell is None:
        return None
    h = np.zeros((rows, net.cell_size))
    return h if net.cell == "gru" else (h, h.copy())


def cell_step(net: NetworkSpec, w: Mapping[str, FloatArray], x: FloatArray, state: State
              ) -> tuple[FloatArray, State]:
    """One step of the recurrent cell: ``(output h', new state)``."""
    hid = net.cell_size
    gi = x @ w["cell.weight_ih"].T + w["cell.bias_ih"]
    if net.cell == "gru":
        h = state
        gh = h @ w["cell.weight_hh"].T + w["cell.bias_hh"]
        r = sigmoid(gi[:, :hid] + gh[:, :hid])
        z = sigmoid(gi[:, hid:2 * hid] + gh[:, hid:2 * hid])
        n = np.tanh(gi[:, 2 * hid:] + r * gh[:, 2 * hid:])
        h_new: FloatArray = (1.0 - z) * n + z * h
        return h_new, h_new
    h, c = state
    gates = gi + h @ w["cell.weight_hh"].T + w["cell.bias_hh"]
    i = sigmoid(gates[:, :hid])
    f = sigmoid(gates[:, hid:2 * hid])
    g = np.tanh(gates[:, 2 * hid:3 * hid])
    o = sigmoid(gates[:, 3 * hid:])
    c_new = f * c + i * g
    h_new = o * np.tanh(c_new)
    return h_new, (h_new, c_new)


def forward(net: NetworkSpec, w: Mapping[str, FloatArray], z: FloatArray, state: State
            ) -> tuple[FloatArray, State]:
    """The squashed action ``(rows, A)`` and the next state from (normalised) inputs ``z``."""
    x = _mlp(w, "pre", net.pre, z, net.activation)
    if net.cell is not None:
        x, state = cell_step(net, w, x, state)
        x = _mlp(w, "post", net.post, x, net.activation)
    mean = _linear(w, "head", x)
    action: FloatArray = np.clip(mean, -1.0, 1.0) if net.squash == "clip" else np.tanh(mean)
    return action, state
