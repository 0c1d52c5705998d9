"""``SB3Policy``: a trained stable-baselines3 model as a controller, like any baseline.

A *policy bundle* is a directory written by ``consensus-train`` (``OUT/final/``, or the shipped
``models/<name>/``)::

    model.zip        the SB3 model (weights; optimiser state is kept for fine-tuning)
    normalizer.npz   VecNormalize observation statistics: mean, var (single frame), clip, eps
    policy.json      the observation layout the model was trained on (see :class:`ObsLayout`),
                     the algorithm, and where it came from

:class:`SB3Policy` reproduces the training-time observation pipeline from the env's local
observations, so the same model runs on any env whose maximum degree is at most the model's:

1. re-pad the neighbour slots to the model's maximum degree ``D`` (zero, mask 0 — exactly what
   the training env shows for an agent with fewer neighbours);
2. append the previous action and the time feature if the model used them — taken from the
   env's observation when it carries them, else reconstructed (the policy's own last action,
   clipped to ``[-1, 1]``; ``steps / max_cycles``);
3. normalise with the saved statistics, ``clip((o - mean) / sqrt(var + eps), -clip, clip)``;
4. stack the last ``k`` frames (zeros before the first), oldest first, as ``VecFrameStack``;
5. ``model.predict`` (with the LSTM state for recurrent PPO), actions clipped to ``[-1, 1]``.

Rows are agents: ``predict(obs (rows, obs_dim))`` returns ``(rows, 1)``; ``act`` works on the
PettingZoo env's dicts. A centralised model (``--centralized``) sees all ``n`` agents at once and
is only usable with the ``n`` it was trained on.
"""

from __future__ import annotations

import json
import os
import warnings
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation

BUNDLE_FORMAT = 1
MODEL_FILE = "model.zip"
NORMALIZER_FILE = "normalizer.npz"
POLICY_FILE = "policy.json"
ALGOS = ("ppo", "sac", "td3", "recurrent-ppo")


def algo_class(algo: str) -> Any:
    """The SB3 / sb3-contrib class of an ``--algo`` name."""
    if algo == "ppo":
        from stable_baselines3 import PPO
        return PPO
    if algo == "sac":
        from stable_baselines3 import SAC
        return SAC
    if algo == "td3":
        from stable_baselines3 import TD3
        return TD3
    if algo == "recurrent-ppo":
        from sb3_contrib import RecurrentPPO
        return RecurrentPPO
    raise InvalidParameterError(f"algo: must be one of {list(ALGOS)}, got {algo!r}")


@dataclass(frozen=True)
class ObsLayout:
    """The per-agent observation a model was trained on.

    Attributes:
        max_degree: neighbour slots ``D`` of one frame.
        prev_action: the frame ends with the previous action (before the time feature).
        time_feature: the frame ends with ``t / T``.
        frame_stack: number of stacked frames ``k`` (1 = none).
        centralized: the model acts for all ``n_agents`` at once (observation ``n * frame``).
        n_agents: agents of the training graph (binding only when centralised).
    """

    max_degree: int
    prev_action: bool = False
    time_feature: bool = False
    frame_stack: int = 1
    centralized: bool = False
    n_agents: int = 0

    @property
    def frame_size(self) -> int:
        """One agent's single-frame size ``3 + 3D (+1) (+1)``."""
        return 3 + 3 * self.max_degree + int(self.prev_action) + int(self.time_feature)

    @property
    def obs_size(self) -> int:
        """The model's input size."""
        per_agent = self.frame_size * self.frame_stack
        return per_agent * self.n_agents if self.centralized else per_agent

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ObsLayout:
        try:
            return ObsLayout(max_degree=int(d["max_degree"]), prev_action=bool(d.get("prev_action", False)),
                             time_feature=bool(d.get("time_feature", False)),
                             frame_stack=int(d.get("frame_stack", 1)),
                             centralized=bool(d.get("centralized", False)),
                             n_agents=int(d.get("n_agents", 0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidParameterError(f"policy.json: bad observation layout {d!r}: {exc}") from None


def repad(obs: NDArray[Any], source: LocalObservation, max_degree: int) -> NDArray[Any]:
    """Re-lay the base part (``x, r, e, x_nbr, r_nbr, mask``) of ``obs (..., source.size)`` to
    ``max_degree`` neighbour slots; returns ``(..., 3 + 3 * max_degree)`` float32.

    Raises:
        InvalidParameterError: the source graph has more neighbours than ``max_degree``.
    """
    d_src = source.max_degree
    if d_src > max_degree:
        raise InvalidParameterError(
            f"policy: the env's graph has maximum degree {d_src}, but the model was trained with "
            f"{max_degree} neighbour slots; evaluate it on graphs of maximum degree <= {max_degree} "
            f"(or train with --max-degree {d_src})"
        )
    out = np.zeros((*obs.shape[:-1], 3 + 3 * max_degree), dtype=np.float32)
    out[..., 0:3] = obs[..., 0:3]
    for k, name in enumerate(("x_nbr", "r_nbr", "mask")):
        out[..., 3 + k * max_degree:3 + k * max_degree + d_src] = obs[..., source.slices[name]]
    return out


@dataclass
class Normalizer:
    """VecNormalize's observation transform, without the VecEnv. ``mean, var (width,)``: one
    frame (``n`` agents' frames side by side for a centralised model)."""

    mean: NDArray[np.float64]
    var: NDArray[np.float64]
    clip_obs: float = 10.0
    epsilon: float = 1e-8

    def __call__(self, obs: NDArray[Any]) -> NDArray[np.float32]:
        z = np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs)
        return z.astype(np.float32)

    @staticmethod
    def from_vec_normalize(vn: Any) -> Normalizer | None:
        """From a ``VecNormalize`` (``None`` when it does not normalise observations)."""
        if vn is None or not vn.norm_obs:
            return None
        return Normalizer(mean=np.array(vn.obs_rms.mean, dtype=np.float64),
                          var=np.array(vn.obs_rms.var, dtype=np.float64),
                          clip_obs=float(vn.clip_obs), epsilon=float(vn.epsilon))

    def save(self, path: Path) -> None:
        with open(path, "wb") as f:
            np.savez(f, mean=self.mean, var=self.var, clip_obs=self.clip_obs, epsilon=self.epsilon)

    @staticmethod
    def load(path: Path) -> Normalizer:
        try:
            with np.load(path, allow_pickle=False) as z:
                return Normalizer(mean=np.asarray(z["mean"], dtype=np.float64),
                                  var=np.asarray(z["var"], dtype=np.float64),
                                  clip_obs=float(z["clip_obs"]), epsilon=float(z["epsilon"]))
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise InvalidParameterError(f"policy: cannot read normaliser {path}: {exc}") from None


def save_bundle(path: str | os.PathLike[str], *, model: Any, algo: str, layout: ObsLayout,
                normalizer: Normalizer | None, info: dict[str, Any] | None = None) -> Path:
    """Write a policy bundle into directory ``path`` (created; files replaced)."""
    from training.checkpoint import atomic_dir, write_json

    final = Path(path)

    def writer(tmp: Path) -> None:
        model.save(tmp / MODEL_FILE)
        if normalizer is not None:
            normalizer.save(tmp / NORMALIZER_FILE)
        write_json(tmp / POLICY_FILE, {"format": BUNDLE_FORMAT, "algo": algo, "layout": asdict(layout),
                                       "normalized": normalizer is not None, **(info or {})})

    return atomic_dir(final, writer)


def resolve_bundle(path: str | os.PathLike[str]) -> Path:
    """The bundle directory of ``path``: a bundle, a run directory ``OUT`` (its ``final/``), or
    a bundle's ``model.zip``."""
    p = Path(path)
    if p.is_file() and p.name.endswith(".zip"):
        p = p.parent
    if not p.exists():
        raise InvalidParameterError(f"policy: sb3:{path}: no such file or directory")
    if (p / POLICY_FILE).is_file():
        return p
    if (p / "final" / POLICY_FILE).is_file():
        return p / "final"
    raise InvalidParameterError(
        f"policy: sb3:{path} is not a policy bundle (no {POLICY_FILE}); pass a consensus-train "
        f"output directory, its final/ directory, or a models/<name> directory"
    )


class SB3Policy:
    """A trained SB3 model acting as a (decentralised, parameter-shared) controller.

    Args:
        path: a policy bundle (see :func:`resolve_bundle`).
        env: an env-like exposing ``observation_builder`` (the layout of the local observations
            it will be given), ``max_cycles`` and ``scenario`` (for ``n``).
        deterministic: default of :meth:`predict` / :meth:`act` (the mean action).
        device: torch device of the model.

    Raises:
        InvalidParameterError: a missing, corrupted or incompatible model (the message says why).
    """

    def __init__(self, path: str | os.PathLike[str], env: Any, *, deterministic: bool = True,
                 device: str = "cpu") -> None:
        bundle = resolve_bundle(path)
        try:
            with open(bundle / POLICY_FILE, encoding="utf-8") as f:
                meta = json.load(f)
            algo = str(meta["algo"])
            layout = ObsLayout.from_dict(meta["layout"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InvalidParameterError(f"policy: sb3:{path}: unreadable {POLICY_FILE}: {exc}") from None
        normalizer = Normalizer.load(bundle / NORMALIZER_FILE) if meta.get("normalized", False) else None
        model = load_model(bundle / MODEL_FILE, algo, device=device)
        self.path: Path | None = bundle
        self._setup(model, algo, layout, normalizer, env, deterministic, meta)

    @classmethod
    def from_model(cls, model: Any, algo: str, layout: ObsLayout, normalizer: Normalizer | None,
                   env: Any, *, deterministic: bool = True) -> SB3Policy:
        """Wrap an in-memory model (the evaluation callback during training)."""
        self = cls.__new__(cls)
        self._setup(model, algo, layout, normalizer, env, deterministic, {})
        self.path = None
        return self

    def _setup(self, model: Any, algo: str, layout: ObsLayout, normalizer: Normalizer | None, env: Any,
               deterministic: bool, meta: dict[str, Any]) -> None:
        self.model = model
        self.algo = algo
        self.layout = layout
        self.normalizer = normalizer
        self.deterministic = bool(deterministic)
        self.meta = meta
        try:
            self.env_builder: LocalObservation = env.observation_builder
            self.max_cycles = int(env.max_cycles)
            self.n_agents = int(env.scenario.n_agents)
        except AttributeError as exc:
            raise InvalidParameterError(
                f"env: must expose observation_builder, max_cycles and scenario, got {type(env).__name__}"
            ) from exc
        self.scenario = env.scenario
        self.dt = float(getattr(env, "dt", float("nan")))
        self.u_max = float(getattr(env, "u_max", getattr(env.scenario, "u_max", 1.0)))
        # The layout this policy asks for (simulate_batch honours it): the env's graph with
        # the model's optional features, so they come from the env rather than reconstructed.
        self.observation_builder = LocalObservation(self.env_builder.graph, prev_action=layout.prev_action,
                                                    time_feature=layout.time_feature, dtype=np.float64)
        self.source = self.observation_builder
        train_dt = meta.get("dt")
        if train_dt is not None and np.isfinite(self.dt) and abs(float(train_dt) - self.dt) > 1e-12:
            warnings.warn(f"SB3Policy: the model was trained at dt={train_dt} s but acts at dt={self.dt} s",
                          UserWarning, stacklevel=3)
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        shape = getattr(model.observation_space, "shape", None)
        if shape != (layout.obs_size,):
            raise InvalidParameterError(
                f"policy: incompatible model: its observation space has shape {shape}, but the layout in "
                f"{POLICY_FILE} {layout} implies ({layout.obs_size},)"
            )
        width = layout.frame_size * (layout.n_agents if layout.centralized else 1)
        if normalizer is not None and normalizer.mean.shape != (width,):
            raise InvalidParameterError(
                f"policy: incompatible normaliser: shape {normalizer.mean.shape}, expected ({width},) for "
                f"layout {layout}"
            )
        if layout.centralized and layout.n_agents != self.n_agents:
            raise InvalidParameterError(
                f"policy: a centralised model for n_agents={layout.n_agents} cannot act on an env with "
                f"n_agents={self.n_agents}"
            )
        if layout.max_degree < self.env_builder.max_degree:
            repad(np.zeros((1, self.env_builder.size), dtype=np.float32), self.env_builder, layout.max_degree)
        self._rows = 0
        self.reset()

    # ------------------------------------------------------------------ memory
    def reset(self) -> None:
        """Forget everything (episode start for every row)."""
        self._alloc(self._rows)

    def _alloc(self, rows: int) -> None:
        lay = self.layout
        units = rows // self.n_agents if lay.centralized else rows
        width = lay.frame_size * (self.n_agents if lay.centralized else 1)
        self._rows = rows
        self._prev = np.zeros(rows, dtype=np.float32)
        self._steps = np.zeros(rows, dtype=np.int64)
        self._stack = np.zeros((units, lay.frame_stack, width), dtype=np.float32)
        self._fresh = np.ones(units, dtype=bool)
        self._state: Any = None

    def raw_frames(self, obs: NDArray[Any]) -> NDArray[np.float32]:
        """The model's single frame per row, before normalisation: ``(rows, frame_size)``."""
        lay, src = self.layout, self.source
        parts = [repad(obs, src, lay.max_degree)]
        if lay.prev_action:
            prev = obs[:, src.slices["prev_u"]] if "prev_u" in src.slices else self._prev[:, None]
            parts.append(np.asarray(prev, dtype=np.float32))
        if lay.time_feature:
            tf = obs[:, src.slices["time"]] if "time" in src.slices else (
                self._steps / max(self.max_cycles, 1))[:, None]
            parts.append(np.asarray(tf, dtype=np.float32))
        return np.concatenate(parts, axis=1).astype(np.float32)

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool | None = None) -> tuple[NDArray[np.float32], Any]:
        """Actions ``(rows, 1)`` in ``[-1, 1]`` for local observations ``(rows, obs_dim)``.

        ``obs_dim`` is this policy's :attr:`observation_builder` size or the env's; row
        ``b * n + i`` is agent ``i`` of copy ``b`` (a centralised model needs whole copies).
        ``episode_start (rows,)`` marks rows whose episode just began (their memory is
        cleared). The recurrent state is kept inside (a ``state`` passed in replaces it) and
        returned.
        """
        obs = np.asarray(observation, dtype=np.float32)
        if obs.ndim == 1:
            obs = obs[None]
        if obs.ndim == 2 and obs.shape[1] == self.observation_builder.size:
            self.source = self.observation_builder
        elif obs.ndim == 2 and obs.shape[1] == self.env_builder.size:
            self.source = self.env_builder
        else:
            raise InvalidParameterError(
                f"observation: expected shape (rows, {self.observation_builder.size}) (this policy's "
                f"observation_builder) or (rows, {self.env_builder.size}) (the env's layout), got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise InvalidParameterError("observation: contains NaN or inf")
        rows = obs.shape[0]
        lay = self.layout
        if lay.centralized and rows % self.n_agents:
            raise InvalidParameterError(f"observation: a centralised model needs whole copies of all "
                                        f"{self.n_agents} agents, got {rows} rows")
        if rows != self._rows:
            self._alloc(rows)
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.shape != (rows,):
                raise InvalidParameterError(f"episode_start: must have one flag per row ({rows},), "
                                            f"got {starts.shape}")
            if starts.any():
                self._prev[starts] = 0.0
                self._steps[starts] = 0
                unit_starts = starts.reshape(-1, self.n_agents).any(axis=1) if lay.centralized else starts
                self._stack[unit_starts] = 0.0
                self._fresh |= unit_starts
        if state is not None:
            self._state = state
        frame = self.raw_frames(obs)
        if lay.centralized:
            frame = frame.reshape(rows // self.n_agents, -1)
        if self.normalizer is not None:
            frame = self.normalizer(frame)
        self._stack = np.roll(self._stack, -1, axis=1)
        self._stack[:, -1] = frame
        model_obs = self._stack.reshape(self._stack.shape[0], -1)
        det = self.deterministic if deterministic is None else bool(deterministic)
        if self.algo == "recurrent-ppo":
            act, self._state = self.model.predict(model_obs, state=self._state,
                                                  episode_start=self._fresh.copy(), deterministic=det)
        else:
            act, _ = self.model.predict(model_obs, deterministic=det)
        act = np.clip(np.asarray(act, dtype=np.float32).reshape(rows, 1), -1.0, 1.0)
        self._prev = act[:, 0].copy()
        self._steps += 1
        self._fresh[:] = False
        return act, self._state

    def act(self, observations: dict[str, NDArray[Any]]) -> dict[str, NDArray[np.float32]]:
        """PettingZoo dicts: ``{agent: obs (obs_dim,)}`` -> ``{agent: action (1,)}``; absent
        agents get a zero row internally."""
        full = np.zeros((self.n_agents, self.env_builder.size), dtype=np.float32)
        for agent, o in observations.items():
            full[self._index(agent)] = o
        act, _ = self.predict(full)
        return {agent: act[self._index(agent)].copy() for agent in observations}

    def _index(self, agent: str) -> int:
        try:
            return self.possible_agents.index(agent)
        except ValueError:
            raise InvalidParameterError(f"observations: unknown agent {agent!r}; agents are "
                                        f"agent_0..agent_{self.n_agents - 1}") from None


def load_model(path: Path, algo: str, *, device: str = "cpu") -> Any:
    """Load an SB3 model zip for inference, turning every failure into InvalidParameterError."""
    cls = algo_class(algo)
    if not path.is_file():
        raise InvalidParameterError(f"policy: model file {path} does not exist")
    if not zipfile.is_zipfile(path):
        raise InvalidParameterError(f"policy: {path} is not an SB3 model (not a zip archive; corrupted?)")
    custom = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}
    try:
        return cls.load(path, device=device, custom_objects=custom)
    except Exception as exc:  # SB3 raises many kinds (KeyError, RuntimeError, zip/pickle errors)
        raise InvalidParameterError(
            f"policy: cannot load {path} as an {algo} model ({type(exc).__name__}: {exc}); the file is "
            f"corrupted or was written by an incompatible algorithm/version"
        ) from None


def load_sb3_policy(spec: str, env: Any, **kwargs: Any) -> SB3Policy:
    """The ``consensus-eval --policy sb3:PATH`` hook: ``spec`` is ``"sb3:PATH"`` or ``PATH``."""
    path = spec[4:] if spec.startswith("sb3:") else spec
    if not path:
        raise InvalidParameterError("policy: sb3: needs a path, e.g. sb3:models/ring10-ppo")
    return SB3Policy(path, env, **kwargs)
