"""TEMPORARY shim of consensus_env.policies (the policy contract), until branch `policies` lands.
Deleted before the branch is finished."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class NetworkSpec:
    pre: tuple[int, ...] = (64, 64)
    cell: str | None = None
    cell_size: int = 0
    post: tuple[int, ...] = ()
    activation: str = "tanh"
    squash: str = "clip"


@dataclass(frozen=True)
class ObservationSpec:
    size: int
    max_degree: int
    prev_action: bool
    time_feature: bool
    scale_free: bool
    action_gain: float
    frame_stack: int = 1
    extras: tuple[str, ...] = ()


@dataclass(frozen=True)
class PolicySpec:
    network: NetworkSpec
    observation: ObservationSpec
    task: str | None
    definition_hash: str | None
    scenario: dict[str, Any] | None
    interface: str = "learner"
    residual: dict[str, Any] | None = None
    normalizer: dict[str, Any] | None = None
    origin: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, Any] = field(default_factory=dict)


class SavedPolicy:
    def __init__(self, spec: PolicySpec, weights: Mapping[str, np.ndarray]) -> None:
        self.spec = spec
        self.weights = {k: np.asarray(v) for k, v in weights.items()}

    def forward(self, obs: np.ndarray, state: Any = None) -> tuple[np.ndarray, Any]:
        w = {k: v.astype(np.float64) for k, v in self.weights.items()}
        net = self.spec.network
        act = np.tanh if net.activation == "tanh" else (lambda v: np.maximum(v, 0.0))
        z = np.asarray(obs, dtype=np.float64)
        if self.spec.normalizer is not None:
            z = np.clip((z - w["obs_mean"]) / np.sqrt(w["obs_var"] + self.spec.normalizer["eps"]),
                        -self.spec.normalizer["clip"], self.spec.normalizer["clip"])
        for k in range(len(net.pre)):
            z = act(z @ w[f"pre.{k}.weight"].T + w[f"pre.{k}.bias"])
        if net.cell == "gru":
            h = np.zeros((z.shape[0], net.cell_size)) if state is None else state
            gi = z @ w["cell.weight_ih"].T + w["cell.bias_ih"]
            gh = h @ w["cell.weight_hh"].T + w["cell.bias_hh"]
            hs = net.cell_size
            r = 1 / (1 + np.exp(-(gi[:, :hs] + gh[:, :hs])))
            u = 1 / (1 + np.exp(-(gi[:, hs:2 * hs] + gh[:, hs:2 * hs])))
            n = np.tanh(gi[:, 2 * hs:] + r * gh[:, 2 * hs:])
            h = (1 - u) * n + u * h
            z, state = h, h
        mean = z @ w["head.weight"].T + w["head.bias"]
        return mean, state


def save_policy(path: str | Path, spec: PolicySpec, weights: Mapping[str, np.ndarray]) -> Path:
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    (p / "policy.json").write_text(json.dumps(asdict(spec), sort_keys=True, default=list))
    np.savez(p / "weights.npz", **{k: np.asarray(v) for k, v in weights.items()})  # type: ignore[arg-type]
    return p


def load_policy(path: str | Path) -> SavedPolicy:
    p = Path(path)
    d = json.loads((p / "policy.json").read_text())
    nd = d["network"]
    net = NetworkSpec(**{**nd, "pre": tuple(nd["pre"]), "post": tuple(nd["post"])})
    obs = ObservationSpec(**{**d["observation"], "extras": tuple(d["observation"]["extras"])})
    spec = PolicySpec(**{**d, "network": net, "observation": obs})
    with np.load(p / "weights.npz", allow_pickle=False) as z:
        return SavedPolicy(spec, {k: z[k] for k in z.files})
