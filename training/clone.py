"""The interface ceilings: a tuned classical controller cloned into the learners' own policy class.

:func:`clone` fits the native learner's actor (:class:`training.native.networks.Network`: the MLP of
``native-ppo``'s shipped config, its observation normaliser, the head's clipped mean as the action)
on the task's learner interface to an expert controller of :mod:`baselines.tuned`, by regression of
the expert's input in the learner's action units: the expert acts on the engine's plain values
(:meth:`~consensus_env.envs.batched.BatchedConsensusEnv.observe_plain`, the same received values)
and its input ``u`` becomes the label ``a* = clip(u / g, -1, 1)``, ``g`` the engine's
``input_gain`` (``min(10 s_i, u_max)`` on the scale-free tasks), the action the learner would have
to take. What the clone cannot represent is therefore what the learners' interface cannot.

* A stateless expert (``fixed-gain-tuned``) is cloned with DAgger (Ross et al. 2011): round 0 rolls
  out the expert, every later round the current clone, the expert labelling the states the clone
  visits; the data are aggregated and the clone refitted. The observation normaliser keeps the
  statistics of round 0 (the expert's own states): an early clone on an open-loop-unstable plant
  drives some rows far out, and statistics of those states would squash every state the expert
  visits to about zero.
* A stateful expert (``adaptive-tuned``: its estimates adapt along the trajectory it sees) is cloned
  from its own trajectories (behaviour cloning, one round of as many episodes as DAgger's rounds
  together): labels on states another policy drove would come from estimates that trajectory made.

Episodes: engine row ``b`` of round ``k`` draws instance seed ``seed_base + 200 k + b`` (the learner
table passes the task's training seeds, :meth:`consensus_env.benchmark.Task.train_seed_base`).
Budget (:class:`CloneConfig`): rounds, episodes per round (fewer on many
agents: at most ``max_samples`` agent-samples per round), epochs of Adam on the aggregate.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import (
    NetworkSpec,
    PolicySpec,
    SavedPolicy,
    env_observation_spec,
    library_versions,
    save_policy,
)
from training.native.networks import POLICY_GAIN, Network

EXPERTS: tuple[str, ...] = ("adaptive-tuned", "fixed-gain-tuned")
STATELESS: tuple[str, ...] = ("fixed-gain-tuned",)


@dataclass(frozen=True)
class CloneConfig:
    """The cloning budget: ``rounds`` DAgger rounds for a stateless expert (1 for a stateful one),
    ``episodes`` per round (at most ``max_samples`` agent-samples), ``epochs`` over the aggregate in
    minibatches of ``minibatch``, Adam's ``lr``."""

    rounds: int = 4
    episodes: int = 64
    max_samples: int = 400_000
    epochs: int = 30
    minibatch: int = 4096
    lr: float = 1e-3


class ExpertView:
    """The engine as a classical controller's env: its scenario, ``dt``, ``u_max``, core and
    agents' scales, with the plain-valued observation builder (what ``observe_plain`` lays out)."""

    def __init__(self, engine: BatchedConsensusEnv) -> None:
        self._engine = engine
        self.scenario, self.dt, self.max_cycles = engine.scenario, engine.dt, engine.max_cycles
        self.u_max, self.core = engine.u_max, engine.core
        self.observation_builder = engine.observation_builder.plain

    @property
    def obs_scale(self) -> NDArray[np.float64]:
        return self._engine.obs_scale


def clone(
    task: Task,
    expert: str,
    *,
    seed: int,
    seed_base: int,
    out: str | Path | None = None,
    hidden: tuple[int, ...] = (64, 64),
    activation: str = "tanh",
    threads: int = 1,
    config: CloneConfig | None = None,
) -> dict[str, Any]:
    """Clone ``expert`` (one of :data:`EXPERTS`) on ``task`` (module docstring) into an MLP of
    ``hidden`` widths and ``activation`` (the native learner's); the episodes' instance seeds start at
    ``seed_base``. Saves the policy to ``out`` (the safe format) and returns the summary
    (``agent_steps``: the agent-samples collected)."""
    if expert not in EXPERTS:
        raise InvalidParameterError(f"expert: must be one of {list(EXPERTS)}, got {expert!r}")
    cfg = config or CloneConfig()
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    k = task.max_cycles
    rounds = cfg.rounds if expert in STATELESS else 1
    wanted = cfg.episodes if expert in STATELESS else cfg.episodes * cfg.rounds  # (the same data budget)
    episodes = max(2, min(wanted, rounds * cfg.max_samples // (k * task.n_agents)))
    base = seed_base
    t0 = time.perf_counter()
    obs_parts: list[NDArray[np.float32]] = []
    label_parts: list[NDArray[np.float32]] = []
    net: Network | None = None
    mean = var = None
    for r in range(rounds):
        engine = BatchedConsensusEnv(batch_size=episodes, where="clone", **task.make_env_kwargs("learner"))
        engine.seed_rows(range(episodes), list(range(base + 200 * r, base + 200 * r + episodes)))
        engine.reset_rows(np.arange(episodes))
        factory = baseline_factory(expert, task)
        assert factory is not None  # (the experts are controllers)
        ctrl = factory(ExpertView(engine))
        ctrl.reset()
        rows = episodes * task.n_agents
        for step in range(k):
            obs = engine.observe().reshape(rows, -1).astype(np.float32)
            plain = engine.observe_plain().reshape(rows, -1)
            a_ctrl, _ = ctrl.predict(plain, episode_start=np.full(rows, step == 0))
            u = engine.u_max * np.asarray(a_ctrl, dtype=np.float64).reshape(episodes, -1)
            label = np.clip(u / engine.input_gain, -1.0, 1.0)
            obs_parts.append(obs)
            label_parts.append(label.reshape(-1, 1).astype(np.float32))
            if r == 0 or net is None:
                act = label
            else:
                with torch.no_grad():
                    z = torch.from_numpy(_normalise(obs, mean, var))
                    act = np.clip(net(z).numpy().reshape(episodes, -1), -1.0, 1.0)
            engine.step(act)
        engine.close()
        x = np.concatenate(obs_parts)
        y = np.concatenate(label_parts)
        if r == 0:  # the expert's own states: a later round's clone may diverge
            mean, var = x.mean(axis=0).astype(np.float64), x.var(axis=0).astype(np.float64)
        net = Network(x.shape[1], hidden, activation, head_gain=POLICY_GAIN)
        _fit(net, _normalise(x, mean, var), y, cfg, rng)
    assert net is not None and mean is not None and var is not None
    wall = time.perf_counter() - t0
    saved = _saved(task, net, mean, var, expert, seed, len(x))
    if out is not None:
        save_policy(out, saved.spec, saved.weights)
    with torch.no_grad():
        mse = float(torch.mean((net(torch.from_numpy(_normalise(x, mean, var))) - torch.from_numpy(y)) ** 2))
    return {
        "task": task.id,
        "framework": "clone",
        "algo": f"clone-{expert}",
        "seed": seed,
        "agent_steps": len(x),
        "wall_s": wall,
        "rounds": rounds,
        "episodes_per_round": episodes,
        "train_mse": mse,
        "config": asdict(cfg),
        "curve": [],
    }


#: The normaliser's clip and epsilon (as the native learner's: :mod:`training.native.normalize`).
OBS_CLIP, OBS_EPS = 10.0, 1e-8


def _normalise(x: NDArray[Any], mean: Any, var: Any) -> NDArray[np.float32]:
    z = np.clip((x - mean) / np.sqrt(var + OBS_EPS), -OBS_CLIP, OBS_CLIP)
    return np.asarray(z, dtype=np.float32)


def _fit(
    net: Any, x: NDArray[np.float32], y: NDArray[np.float32], cfg: CloneConfig, rng: np.random.Generator
) -> None:
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    for _ in range(cfg.epochs):
        order = torch.from_numpy(rng.permutation(len(x)))
        for start in range(0, len(x), cfg.minibatch):
            idx = order[start : start + cfg.minibatch]
            loss = torch.mean((net(xt[idx]) - yt[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()


def _saved(
    task: Task,
    net: Any,
    mean: NDArray[np.float64],
    var: NDArray[np.float64],
    expert: str,
    seed: int,
    samples: int,
) -> SavedPolicy:
    env = BatchedConsensusEnv(batch_size=1, where="clone", **task.make_env_kwargs("learner"))
    network = NetworkSpec(
        pre=tuple(int(layer.out_features) for layer in net.pre),
        cell=None,
        cell_size=0,
        post=(),
        activation="tanh" if isinstance(net.act, torch.nn.Tanh) else "relu",
        squash="clip",
    )
    observation = env_observation_spec(env)
    spec = PolicySpec(
        network=network,
        observation=observation,
        task=task.id,
        definition_hash=task.definition_hash(),
        scenario=None,
        interface="learner",
        residual=None,
        normalizer={"clip": OBS_CLIP, "eps": OBS_EPS},
        origin={
            "framework": "clone",
            "algo": f"clone-{expert}",
            "seed": int(seed),
            "agent_steps": int(samples),
        },
        versions=library_versions("torch"),
    )
    return SavedPolicy(
        spec, {**net.arrays(), "obs_mean": mean.astype(np.float32), "obs_var": var.astype(np.float32)}
    )
