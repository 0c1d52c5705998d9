"""SB3 run bundles (trusted) and the ``sb3:PATH`` policies of the evaluation (safe).

A *bundle* is the directory ``consensus-train`` writes beside its checkpoints (``OUT/final/``, the
shipped ``models/<name>/final/``) for fine-tuning and export::

    model.zip        the SB3 model (weights and optimiser state; SB3's format, which UNPICKLES
                     when loaded: trusted files only)
    normalizer.npz   VecNormalize observation statistics: mean, var (single frame), clip, eps
    policy.json      the observation layout the model was trained on (:class:`ObsLayout`), the
                     algorithm, and where it came from (``"format": 1``)

The evaluation never reads a bundle: ``consensus-eval --policy sb3:PATH`` loads the safe saved policy
(:mod:`consensus_env.policies`) in ``PATH`` or ``PATH/policy/``, which ``consensus-train`` writes at
the end of a run and ``consensus-export sb3 PATH`` (:mod:`training.export`) writes from a bundle.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.atomic import atomic_dir
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import BoundPolicy, ObservationSpec, load_saved
from training.files import write_json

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

    def observation(self, *, scale_free: bool = False, action_gain: float = 0.0) -> ObservationSpec:
        """The :class:`~consensus_env.policies.ObservationSpec` of this layout."""
        return ObservationSpec(size=self.obs_size, max_degree=self.max_degree, prev_action=self.prev_action,
                               time_feature=self.time_feature, scale_free=scale_free, action_gain=action_gain,
                               frame_stack=self.frame_stack,
                               joint_agents=self.n_agents if self.centralized else 0)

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


@dataclass
class Normalizer:
    """VecNormalize's observation statistics, without the VecEnv. ``mean, var (width,)``: one
    frame (``n`` agents' frames side by side for a centralised model)."""

    mean: NDArray[np.float64]
    var: NDArray[np.float64]
    clip_obs: float = 10.0
    epsilon: float = 1e-8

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
    """Write a bundle into directory ``path`` (created; files replaced)."""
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




@dataclass
class Bundle:
    """A loaded bundle: the SB3 ``model``, the ``policy.json`` ``meta`` and its ``normalizer``."""

    path: Path
    model: Any
    meta: dict[str, Any]
    layout: ObsLayout
    normalizer: Normalizer | None = field(default=None)


def load_bundle(path: str | os.PathLike[str], *, device: str = "cpu") -> Bundle:
    """The bundle at ``path`` (:func:`resolve_bundle`), its model loaded (unpickles: trusted files only).

    Raises:
        InvalidParameterError: a missing, corrupted or inconsistent bundle (the message says why).
    """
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
    shape = getattr(model.observation_space, "shape", None)
    if shape != (layout.obs_size,):
        raise InvalidParameterError(
            f"policy: incompatible model: its observation space has shape {shape}, but the layout in "
            f"{POLICY_FILE} {layout} implies ({layout.obs_size},)")
    width = layout.frame_size * (layout.n_agents if layout.centralized else 1)
    if normalizer is not None and normalizer.mean.shape != (width,):
        raise InvalidParameterError(f"policy: incompatible normaliser: shape {normalizer.mean.shape}, "
                                    f"expected ({width},) for layout {layout}")
    return Bundle(path=bundle, model=model, meta=meta, layout=layout, normalizer=normalizer)


def load_sb3_policy(spec: str, env: Any, *, task: Any = None) -> BoundPolicy:
    """The ``sb3:PATH`` loader: the saved policy in ``PATH`` or ``PATH/policy/`` bound to ``env``
    (a run holding only its SB3 bundle is refused, naming ``consensus-export sb3 PATH``)."""
    path = spec if spec.startswith("sb3:") else f"sb3:{spec}"
    return load_saved(path).bind(env, task=task)
