"""PPO on the batched engine, one policy shared by every agent: collection and update.

:class:`PPOLearner` holds the actor and critic (:mod:`training.native.networks`), one Adam
optimiser over both (eps ``1e-5``), the running observation statistics (used with ``norm_obs``)
and ValueNorm (:mod:`training.native.normalize`), and one ``torch.Generator`` (seeded) that draws the action
noise and the minibatch permutations, so a run is a function of its seed (on one machine and
thread count).

:meth:`PPOLearner.collect` steps an env of :mod:`training.native.envs` for ``rollout_steps``
steps: every agent row's observation (re-laid to ``max_degree`` neighbour slots by
:func:`consensus_env.policies.frame_index`, as a saved policy reads it; with ``norm_obs``
normalised with the statistics updated by that step's observations first, as SB3's VecNormalize)
goes through the actor; the action ``mean + std * noise`` (unclipped: the env clips it) is stored with its
log-probability; the critic reads the same observation plus, with ``central_critic``, the
engine's global features (:func:`~training.native.envs.global_features`). An episode that
diverged ends its return there; one the time limit ended is bootstrapped (``bootstrap``, as SB3
does at a ``TimeLimit.truncated``): its last reward gains ``gamma V(s_final)``, the critic on the
final observation, so the last actions are valued by what would follow them, as every step of the
horizon-averaged metric is (without it the native learner, with SB3 PPO's settings on
``Ring10-v1``, scored validation ``S`` -0.15 after 200k agent-steps where SB3 PPO scored 0.60).

:meth:`PPOLearner.update`: GAE (:func:`training.native.gae.gae`) on the critic's values
(denormalised), ValueNorm updated with the returns, then ``epochs`` passes over the rollout in
random minibatches: PPO's clipped surrogate (advantages normalised per minibatch), the value
loss against the normalised returns (weight ``vf_coef``), the entropy bonus (``ent_coef``), the
gradient norm of all parameters clipped to ``max_grad_norm``.

Recurrent (``recurrent="gru"``): the actor and the critic each carry a GRU state per agent row,
zeroed at an episode start; the rollout keeps the states at every ``seq_len``-th step, and the
update replays chunks of ``seq_len`` steps from those states (truncated BPTT, as CleanRL's
``ppo_atari_lstm`` and MAPPO's recurrent policy), minibatches of ``minibatch / seq_len`` chunks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from consensus_env.policies import frame_index, take_frame
from training.native.config import PPOConfig
from training.native.envs import GLOBAL_FEATURES, global_features
from training.native.gae import gae
from training.native.networks import POLICY_GAIN, VALUE_GAIN, Actor, Network
from training.native.normalize import ObsNormalizer, ValueNorm

ADAM_EPS = 1e-5
ADV_EPS = 1e-8


@dataclass
class Rollout:
    """One rollout, ``T`` steps x ``R`` agent rows. ``obs (T, R, S)`` the actor's (normalised)
    inputs, ``critic_obs (T, R, S + G)`` the critic's (``None``: the actor's), ``actions``,
    ``logp`` ``(T, R)``; ``values``, ``rewards`` ``(T, R)`` float64; ``dones (T, R)`` (the episode
    ended with that step), ``starts (T, R)`` (an episode starts at that step); recurrent:
    ``h_actor``, ``h_critic`` ``(T / seq_len, R, H)`` the states at each chunk's start."""

    obs: torch.Tensor
    critic_obs: torch.Tensor | None
    actions: torch.Tensor
    logp: torch.Tensor
    values: NDArray[np.float64]
    rewards: NDArray[np.float64]
    dones: NDArray[np.bool_]
    starts: NDArray[np.bool_]
    last_values: NDArray[np.float64]
    h_actor: torch.Tensor | None = None
    h_critic: torch.Tensor | None = None


class PPOLearner:
    """The networks, optimiser, statistics and generator of one run (module docstring).

    Args:
        config: the hyperparameters (validated).
        env: the env it trains on (``rows``, ``n``, ``batch_size``, ``size``, ``observation_builder``,
            ``engine``, ``reset``, ``step``).
        seed: seeds the initial weights and the generator.
    """

    def __init__(self, config: PPOConfig, env: Any, seed: int) -> None:
        self.config = c = config
        self.env = env
        builder = env.observation_builder
        self.max_degree = max(c.max_degree, builder.max_degree)
        self.extras: tuple[str, ...] = tuple(env.extras)
        features = [*(["prev_u"] if builder.prev_action else []), *(["time"] if builder.time_feature else []),
                    *self.extras]
        index = frame_index(env.obs_slices, builder.max_degree, self.max_degree, features)
        #: the env's columns of the network's frame (None: the env's observation as it is)
        self._frame = None if np.array_equal(index, np.arange(env.size)) else index
        self.obs_size = len(index)
        torch.manual_seed(seed)
        cell = c.gru_size if c.recurrent == "gru" else 0
        self.recurrent = cell > 0
        actor = Network(self.obs_size, c.hidden, c.activation, cell_size=cell, head_gain=POLICY_GAIN)
        self.actor = Actor(actor, c.log_std_init)
        self.critic_size = self.obs_size + (GLOBAL_FEATURES if c.central_critic else 0)
        self.critic = Network(self.critic_size, c.hidden, c.activation, cell_size=cell, head_gain=VALUE_GAIN)
        self.params = [*self.actor.parameters(), *self.critic.parameters()]
        self.optimizer = torch.optim.Adam(self.params, lr=c.lr, eps=ADAM_EPS, foreach=True)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.obs_norm = ObsNormalizer(self.obs_size, clip=c.obs_clip, enabled=c.norm_obs)
        self.value_norm = ValueNorm(enabled=c.norm_value)
        rows = env.rows
        self._obs = env.reset()
        self._starts = np.ones(rows, dtype=bool)
        self._h_actor = torch.zeros(rows, cell)
        self._h_critic = torch.zeros(rows, cell)

    # ------------------------------------------------------------------ collection
    def _inputs(self, update: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's and the critic's inputs for the current observations (the statistics
        updated with them first, unless ``update`` is False)."""
        o = self._obs if self._frame is None else take_frame(self._obs, self._frame)
        if update:
            self.obs_norm.update(o)
        x = self.actor_input(o, relaid=True)
        if not self.config.central_critic:
            return x, x
        g = np.repeat(global_features(self.env.engine), self.env.n, axis=0)
        return x, torch.cat([x, torch.from_numpy(g)], dim=1)

    def actor_input(self, obs: NDArray[Any], *, relaid: bool = False) -> torch.Tensor:
        """The actor's input for env observations ``obs (R, S)`` (already in the network's frame
        with ``relaid``): re-laid, normalised with the current statistics, float32."""
        o = obs if relaid or self._frame is None else take_frame(obs, self._frame)
        return torch.from_numpy(self.obs_norm(o))

    def _forward(self, x: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean (R,), normalised value (R,))``, the recurrent states advanced (after zeroing
        the rows whose episode starts)."""
        if not self.recurrent:
            return self.actor.net(x).squeeze(-1), self.critic(c).squeeze(-1)
        keep = torch.from_numpy(~self._starts).to(x.dtype)[:, None]
        mean, self._h_actor = self.actor.net.step(x, self._h_actor * keep)
        value, self._h_critic = self.critic.step(c, self._h_critic * keep)
        return mean.squeeze(-1), value.squeeze(-1)

    @torch.no_grad()
    def collect(self) -> Rollout:
        """``rollout_steps`` steps of every agent row (module docstring)."""
        c, env = self.config, self.env
        t_len, rows, n = c.rollout_steps, env.rows, env.n
        obs = torch.empty(t_len, rows, self.obs_size)
        cobs = torch.empty(t_len, rows, self.critic_size) if c.central_critic else None
        actions, logp = torch.empty(t_len, rows), torch.empty(t_len, rows)
        values, rewards = np.empty((t_len, rows)), np.empty((t_len, rows))
        dones, starts = np.empty((t_len, rows), dtype=bool), np.empty((t_len, rows), dtype=bool)
        chunks = t_len // c.seq_len if self.recurrent else 0
        h_a = torch.empty(chunks, rows, self.actor.net.cell_size) if self.recurrent else None
        h_c = torch.empty(chunks, rows, self.critic.cell_size) if self.recurrent else None
        std = torch.exp(self.actor.log_std)
        for t in range(t_len):
            x, ci = self._inputs()
            if h_a is not None and h_c is not None and t % c.seq_len == 0:
                h_a[t // c.seq_len], h_c[t // c.seq_len] = self._h_actor, self._h_critic
            mean, value = self._forward(x, ci)
            a = mean + std * torch.randn(rows, generator=self.generator)
            obs[t] = x
            if cobs is not None:
                cobs[t] = ci
            actions[t], logp[t] = a, self.actor.log_prob(a, mean)
            values[t] = value.numpy()
            starts[t] = self._starts
            self._obs, rew, terminated, truncated, done = env.step(a.numpy())
            rewards[t] = rew
            if c.bootstrap and env.final is not None:
                self._bootstrap(rewards[t], env.final, truncated & ~terminated)
            dones[t] = self._starts = np.repeat(done, n)
        x, ci = self._inputs(update=False)  # (the next rollout's first step counts these observations)
        held = self._h_actor, self._h_critic
        _, last = self._forward(x, ci)
        self._h_actor, self._h_critic = held  # (and advances the states from there)
        return Rollout(obs, cobs, actions, logp, self.value_norm.denormalize(values), rewards, dones, starts,
                       self.value_norm.denormalize(last.numpy().astype(np.float64)), h_a, h_c)

    def _bootstrap(self, rewards: NDArray[np.float64], final: tuple[NDArray[np.intp], NDArray[Any]],
                   truncated: NDArray[np.bool_]) -> None:
        """Add ``gamma V(s_final)`` to the rewards (in place) of the rows whose episode the time
        limit ended (not the diverged ones): the critic on their final observations, whose global
        features are the final step's log-error term (minus its reward) and ``t / T = 1``."""
        rows, obs = final
        keep = truncated[rows]
        if not keep.any():
            return
        n = self.env.n
        agent_rows = (rows[keep][:, None] * n + np.arange(n)[None, :]).reshape(-1)
        o = obs.reshape(len(rows), n, -1)[keep].reshape(len(agent_rows), -1)
        x = self.actor_input(o)
        if self.config.central_critic:
            g = np.stack([-rewards[agent_rows], np.ones(len(agent_rows))], axis=1).astype(np.float32)
            x = torch.cat([x, torch.from_numpy(g)], dim=1)
        if self.recurrent:  # (the rows' states after their last step)
            v = self.critic.step(x, self._h_critic[agent_rows])[0]
        else:
            v = self.critic(x)
        rewards[agent_rows] += self.config.gamma * self.value_norm.denormalize(
            v.squeeze(-1).numpy().astype(np.float64))

    # ------------------------------------------------------------------ update
    def update(self, rollout: Rollout, lr: float) -> dict[str, float]:
        """GAE and ``epochs`` passes of minibatch PPO on ``rollout`` at learning rate ``lr``;
        returns the means over the minibatches of the losses, the approximate KL and the clip
        fraction, the explained variance of the values, the policy's std and ``lr``."""
        c = self.config
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        adv, ret = gae(rollout.rewards, rollout.values, rollout.dones, rollout.last_values, c.gamma,
                       c.gae_lambda)
        self.value_norm.update(ret)
        targets = torch.from_numpy(np.asarray(self.value_norm.normalize(ret), dtype=np.float32))
        adv_t = torch.from_numpy(adv.astype(np.float32))
        cobs = rollout.obs if rollout.critic_obs is None else rollout.critic_obs
        if self.recurrent:
            stats = self._update_recurrent(rollout, cobs, adv_t, targets)
        else:
            stats = self._update_flat(rollout, cobs, adv_t, targets)
        var = float(np.var(ret))
        explained = 1.0 - float(np.var(ret - rollout.values)) / var if var > 0 else float("nan")
        stats["explained_variance"] = explained
        stats["std"] = float(torch.exp(self.actor.log_std).item())
        stats["lr"] = float(lr)
        return stats

    def _minibatch_step(self, mean: torch.Tensor, value: torch.Tensor, actions: torch.Tensor,
                        logp_old: torch.Tensor, adv: torch.Tensor, targets: torch.Tensor,
                        totals: dict[str, float]) -> None:
        c = self.config
        logp = self.actor.log_prob(actions, mean)
        log_ratio = logp - logp_old
        ratio = torch.exp(log_ratio)
        if c.norm_adv and adv.numel() > 1:
            adv = (adv - adv.mean()) / (adv.std() + ADV_EPS)
        pg = -torch.min(ratio * adv, torch.clamp(ratio, 1.0 - c.clip, 1.0 + c.clip) * adv).mean()
        v_loss = (value - targets).pow(2).mean()
        entropy = self.actor.entropy()
        loss = pg + c.vf_coef * v_loss - c.ent_coef * entropy
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.params, c.max_grad_norm)
        self.optimizer.step()
        with torch.no_grad():
            totals["policy_loss"] += float(pg)
            totals["value_loss"] += float(v_loss)
            totals["approx_kl"] += float(((ratio - 1.0) - log_ratio).mean())
            totals["clip_fraction"] += float(((ratio - 1.0).abs() > c.clip).float().mean())
            totals["minibatches"] += 1

    @staticmethod
    def _totals() -> dict[str, float]:
        return dict.fromkeys(("policy_loss", "value_loss", "approx_kl", "clip_fraction", "minibatches"), 0.0)

    @staticmethod
    def _means(totals: dict[str, float]) -> dict[str, float]:
        k = max(totals.pop("minibatches"), 1)
        return {key: v / k for key, v in totals.items()}

    def _update_flat(self, r: Rollout, cobs: torch.Tensor, adv: torch.Tensor, targets: torch.Tensor
                     ) -> dict[str, float]:
        c = self.config
        total = r.obs.shape[0] * r.obs.shape[1]
        obs, cobs = r.obs.reshape(total, -1), cobs.reshape(total, -1)
        actions, logp, adv, targets = r.actions.reshape(total), r.logp.reshape(total), adv.reshape(total), \
            targets.reshape(total)
        totals = self._totals()
        for _ in range(c.epochs):
            perm = torch.randperm(total, generator=self.generator)
            for start in range(0, total, c.minibatch):
                idx = perm[start:start + c.minibatch]
                mean = self.actor.net(obs[idx]).squeeze(-1)
                value = self.critic(cobs[idx]).squeeze(-1)
                self._minibatch_step(mean, value, actions[idx], logp[idx], adv[idx], targets[idx], totals)
        return self._means(totals)

    def _update_recurrent(self, r: Rollout, cobs: torch.Tensor, adv: torch.Tensor, targets: torch.Tensor
                          ) -> dict[str, float]:
        c = self.config
        t_len, rows = r.actions.shape
        length = c.seq_len
        chunks = (t_len // length) * rows

        def by_chunk(a: torch.Tensor) -> torch.Tensor:  # (T, R, ...) -> (C R, L, ...), chunk c R + r

            x = a.reshape(t_len // length, length, rows, *a.shape[2:]).transpose(1, 2)
            return x.reshape(chunks, length, *a.shape[2:])

        obs, cob = by_chunk(r.obs), by_chunk(cobs)
        actions, logp, adv_c, tgt = by_chunk(r.actions), by_chunk(r.logp), by_chunk(adv), by_chunk(targets)
        starts = by_chunk(torch.from_numpy(r.starts))
        assert r.h_actor is not None and r.h_critic is not None
        h_a, h_c = r.h_actor.reshape(chunks, -1), r.h_critic.reshape(chunks, -1)
        per_batch = max(c.minibatch // length, 1)
        totals = self._totals()
        for _ in range(c.epochs):
            perm = torch.randperm(chunks, generator=self.generator)
            for start in range(0, chunks, per_batch):
                idx = perm[start:start + per_batch]
                mean = self.actor.net.sequence(obs[idx], h_a[idx], starts[idx]).squeeze(-1)
                value = self.critic.sequence(cob[idx], h_c[idx], starts[idx]).squeeze(-1)
                self._minibatch_step(mean.reshape(-1), value.reshape(-1), actions[idx].reshape(-1),
                                     logp[idx].reshape(-1), adv_c[idx].reshape(-1), tgt[idx].reshape(-1),
                                     totals)
        return self._means(totals)
