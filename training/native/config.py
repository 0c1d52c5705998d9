"""The native learner's hyperparameters: one frozen dataclass, :class:`PPOConfig`.

Every field is a hyperparameter a tuner may search; :meth:`PPOConfig.validate` refuses a bad
value in one line naming the field and what it allows. The defaults are SB3's / MAPPO's, except:

* 16 engine rows x 64 steps per rollout, minibatches of 1024 agent-samples, 5 epochs at a
  learning rate of 1e-3: on Ring10-v1 the learner reaches a validation S of 0.8 in about half a
  million agent-steps with these, where 64 rows x 128 steps in minibatches of 4096 (10 epochs)
  are still at 0.7 after a million (fewer, larger updates per sample);
* an initial action noise of std ``exp(-1.5) = 0.22`` (SB3's ``1.0`` makes the action a
  bang-bang input of ``10 s_i`` that swamps what the reward measures);
* no observation normalisation: the tasks' scale-free features are already in each agent's
  units, and running statistics, dominated by the large errors early in an episode, squash the
  small late ones the log-error reward is about (measured on Ring10-v1: S 0.74 after 1.2M
  agent-steps with it, 0.81 after 0.55M without);
* ValueNorm and the centralised critic on (without the critic's global features: S 0.14 after
  1.2M agent-steps).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from consensus_env.errors import InvalidParameterError, reject_unknown

ACTIVATIONS: tuple[str, ...] = ("tanh", "relu")
RECURRENT: tuple[str, ...] = ("none", "gru")
#: Engine rows per training seed at most: row ``b`` of seed ``s`` starts at instance seed
#: ``train_start + 1000 s + b`` (:meth:`consensus_env.benchmark.Task.train_seed_base`), so the rows of two
#: seeds never share an episode stream.
MAX_ROWS = 1000


@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of :func:`training.native.train` (module docstring).

    Attributes:
        lr: Adam learning rate; lr_anneal: decay it linearly to 0 over the run.
        num_envs: engine rows (episodes stepped together); rollout_steps: steps per row per
            rollout (``num_envs * n * rollout_steps`` agent-samples per update).
        minibatch: agent-samples per minibatch (a multiple of ``seq_len`` when recurrent);
            epochs: passes over each rollout.
        gamma, gae_lambda: discount and GAE lambda; clip: PPO's ratio clip.
        ent_coef, vf_coef: entropy bonus and value-loss weights; max_grad_norm: gradient-norm clip.
        log_std_init: initial log-std of the state-independent Gaussian.
        hidden: hidden widths of the actor and critic MLPs (with ``gru``: the widths before the
            cell); activation: ``"tanh"`` or ``"relu"``.
        norm_obs: running mean / variance of the observations (saved as the policy's normaliser);
            obs_clip: the normalised observation's bound.
        norm_value: value targets normalised by the running statistics of the returns (MAPPO's
            ValueNorm); norm_adv: advantages normalised per minibatch.
        central_critic: the critic also reads n-independent global features (the current
            log-error term of the reward and ``t / T``), which the actor never sees.
        recurrent: ``"none"`` or ``"gru"``; gru_size: the cell's width; seq_len: the BPTT chunk.
        max_degree: neighbour slots the network reads (0: the env's own); larger re-pads the env's
            observations (zero slots, mask 0) for transfer to graphs of larger degree.
        residual: act on top of the tuned adaptive controller
            (:mod:`consensus_env.wrappers.residual`); residual_bound: the correction's bound.
        bootstrap: an episode the time limit ends is bootstrapped with the critic's value of its
            final state (:mod:`training.native.learner`).
    """

    lr: float = 1e-3
    lr_anneal: bool = False
    num_envs: int = 16
    rollout_steps: int = 64
    minibatch: int = 1024
    epochs: int = 5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    log_std_init: float = -1.5
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    norm_obs: bool = False
    obs_clip: float = 10.0
    norm_value: bool = True
    norm_adv: bool = True
    central_critic: bool = True
    recurrent: str = "none"
    gru_size: int = 64
    seq_len: int = 16
    max_degree: int = 0
    residual: bool = False
    residual_bound: float = 0.5
    bootstrap: bool = True

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PPOConfig:
        """A config from plain JSON values (``hidden`` a list); unknown keys are refused."""
        reject_unknown(values, [f.name for f in fields(cls)], "PPOConfig")
        kw = dict(values)
        if "hidden" in kw and isinstance(kw["hidden"], list):
            kw["hidden"] = tuple(kw["hidden"])
        return cls(**kw).validate()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON values (``hidden`` a list)."""
        out = asdict(self)
        out["hidden"] = list(self.hidden)
        return out

    def validate(self) -> PPOConfig:
        """``self``, or :class:`InvalidParameterError` naming the first bad field."""
        for name in ("lr_anneal", "norm_obs", "norm_value", "norm_adv", "central_critic", "residual",
                     "bootstrap"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidParameterError(f"{name}: must be True or False, got {getattr(self, name)!r}")
        for name, low in (("num_envs", 1), ("rollout_steps", 1), ("minibatch", 1), ("epochs", 1),
                          ("gru_size", 1), ("seq_len", 1), ("max_degree", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise InvalidParameterError(f"{name}: must be an int >= {low}, got {v!r}")
        if self.num_envs > MAX_ROWS:
            raise InvalidParameterError(f"num_envs: must be <= {MAX_ROWS} (the rows of one training seed), "
                                        f"got {self.num_envs}")
        for name, lo, hi, lo_open in (("lr", 0.0, 1.0, True), ("gamma", 0.0, 1.0, False),
                                      ("gae_lambda", 0.0, 1.0, False), ("clip", 0.0, 10.0, True),
                                      ("ent_coef", 0.0, 1e3, False), ("vf_coef", 0.0, 1e3, False),
                                      ("max_grad_norm", 0.0, 1e6, True), ("log_std_init", -20.0, 2.0, False),
                                      ("obs_clip", 0.0, 1e6, True), ("residual_bound", 0.0, 1e3, True)):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v <= hi \
                and (v > lo if lo_open else v >= lo)
            if not ok:
                rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
                raise InvalidParameterError(f"{name}: must be a number in {rng}, got {v!r}")
        if not isinstance(self.hidden, tuple) or not self.hidden or not all(
                isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in self.hidden):
            raise InvalidParameterError(f"hidden: must be a non-empty tuple of ints >= 1, "
                                        f"got {self.hidden!r}")
        if self.activation not in ACTIVATIONS:
            raise InvalidParameterError(f"activation: must be one of {list(ACTIVATIONS)}, "
                                        f"got {self.activation!r}")
        if self.recurrent not in RECURRENT:
            raise InvalidParameterError(f"recurrent: must be one of {list(RECURRENT)}, "
                                        f"got {self.recurrent!r}")
        if self.recurrent == "gru":
            if len(self.hidden) != 1:
                raise InvalidParameterError(f"hidden: the gru network has one layer before the cell, "
                                            f"got {self.hidden!r}")
            if self.rollout_steps % self.seq_len:
                raise InvalidParameterError(f"seq_len: must divide rollout_steps={self.rollout_steps}, "
                                            f"got {self.seq_len}")
            if self.minibatch % self.seq_len:
                raise InvalidParameterError(f"minibatch: must be a multiple of seq_len={self.seq_len} "
                                            f"(whole chunks), got {self.minibatch}")
        return self
