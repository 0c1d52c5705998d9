"""``consensus-export``: trained SB3, BenchMARL and RLlib policies into the safe format.

::

    consensus-export sb3 runs/ppo                 # -> runs/ppo/policy/ (policy.json + weights.npz)
    consensus-export benchmarl OUT/mappo_ring10-v1_mlp__... --out policies/ring10-mappo
    consensus-export rllib runs/rllib

Each exporter reads a framework's trained actor and returns ``(PolicySpec, weights)`` for
:func:`consensus_env.policies.save_policy`: the deterministic actor (the mean action, then the
framework's squash), the observation it reads (:class:`~consensus_env.policies.ObservationSpec`),
the task or scenario it was trained on, the normaliser and the library versions.

* :func:`from_sb3`: PPO / A2C ``MlpPolicy`` (``pre`` = the policy MLP, ``squash="clip"``), SAC
  (``squash="tanh"``), TD3 / DDPG (the actor MLP, ``tanh``), RecurrentPPO ``MlpLstmPolicy``
  (``pre=()``, ``cell="lstm"``, ``post`` = the policy MLP); ``vec_normalize``'s observation
  statistics become the normaliser (one frame's, repeated for each stacked frame).
* :func:`from_benchmarl`: MAPPO / IPPO actors of ``consensus_env.benchmarl`` with parameter
  sharing (BenchMARL's ``TanhNormal`` policy: ``squash="tanh"``; the ``--sb3-ppo`` Gaussian:
  ``"clip"``).
* :func:`from_rllib`: the shared RLModule of ``consensus-train --framework rllib`` (RLlib's default
  PPO torch module: ``encoder.actor_encoder.net.mlp.*`` then ``pi.net.mlp.*``, whose output is the
  mean and log-std of a diagonal Gaussian), from its state dict.

Trust: the INPUT is read with the frameworks' own loaders (SB3 ``model.zip``, BenchMARL
``config.pkl`` and checkpoints, RLlib checkpoints), which unpickle and can run code: export only
runs you trust. The OUTPUT is safe to share: ``consensus-eval --policy PREFIX:DIR`` reads it with
``json`` and ``np.load(allow_pickle=False)``.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.benchmark import Task, get_task
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import (
    NetworkSpec,
    ObservationSpec,
    PolicySpec,
    library_versions,
    save_policy,
)
from consensus_env.policies.exporting import activation_name, as_array, trained_on
from training import cli
from training.args import option, parse, read_json
from training.checkpoint import RLLIB_FINAL_DIR
from training.sb3_policy import ObsLayout, load_bundle

PROG = "consensus-export"
FRAMEWORKS = ("sb3", "benchmarl", "rllib")
#: Framework packages whose versions a saved policy records.
PACKAGES = {"sb3": ("torch", "stable-baselines3", "sb3-contrib", "gymnasium"),
            "benchmarl": ("torch", "benchmarl", "torchrl", "tensordict"),
            "rllib": ("torch", "ray")}
Weights = dict[str, np.ndarray]


# ---------------------------------------------------------------------------- shared pieces
def _hidden_layers(modules: Sequence[Any], where: str) -> tuple[list[Any], str | None]:
    """The ``Linear`` layers of ``(Linear, activation)*`` and their common activation."""
    import torch

    linears, acts = [], []
    mods = list(modules)
    if len(mods) % 2:
        raise InvalidParameterError(f"{where}: expected (Linear, activation) pairs, got {mods}")
    for lin, act in zip(mods[::2], mods[1::2], strict=True):
        if not isinstance(lin, torch.nn.Linear) or lin.bias is None:
            raise InvalidParameterError(f"{where}: expected a Linear layer with bias, got {lin}")
        linears.append(lin)
        acts.append(activation_name(act, where))
    if len(set(acts)) > 1:
        raise InvalidParameterError(f"{where}: mixed activations {acts} are not exportable")
    return linears, (acts[0] if acts else None)


def _put(weights: Weights, prefix: str, linears: Sequence[Any]) -> tuple[int, ...]:
    for k, lin in enumerate(linears):
        weights[f"{prefix}.{k}.weight"] = as_array(lin.weight)
        weights[f"{prefix}.{k}.bias"] = as_array(lin.bias)
    return tuple(int(lin.out_features) for lin in linears)


def _check_spaces(model: Any, observation: ObservationSpec, where: str) -> None:
    shape = tuple(getattr(model.observation_space, "shape", ()) or ())
    if shape != (observation.size,):
        raise InvalidParameterError(f"{where}: the model reads observations of shape {shape}, the "
                                    f"observation spec has size {observation.size}")
    space = model.action_space
    unit_box = np.all(space.low == -1) and np.all(space.high == 1)
    if tuple(space.shape) != (observation.actions,) or not unit_box:
        raise InvalidParameterError(f"{where}: the action space must be Box(-1, 1, "
                                    f"({observation.actions},)), got {space}")


# ---------------------------------------------------------------------------- SB3
def _sb3_normalizer(vec_normalize: Any, observation: ObservationSpec
                    ) -> tuple[dict[str, float] | None, Weights]:
    """``(normalizer, {"obs_mean", "obs_var"})`` of a ``VecNormalize`` or a bundle's :class:`Normalizer`."""
    if vec_normalize is None or not getattr(vec_normalize, "norm_obs", True):
        return None, {}
    rms = getattr(vec_normalize, "obs_rms", vec_normalize)
    mean = np.asarray(rms.mean, dtype=np.float64)
    var = np.asarray(rms.var, dtype=np.float64)
    unit = observation.size // observation.frame_stack
    if mean.shape == (unit,):
        mean, var = np.tile(mean, observation.frame_stack), np.tile(var, observation.frame_stack)
    elif mean.shape != (observation.size,) or observation.frame_stack > 1:
        raise InvalidParameterError(f"vec_normalize: statistics of shape {mean.shape}; expected one frame "
                                    f"({unit},) (VecNormalize inside VecFrameStack)")
    norm = {"clip": float(vec_normalize.clip_obs), "eps": float(vec_normalize.epsilon)}
    return norm, {"obs_mean": mean, "obs_var": var}


SB3_ALGOS = {"PPO": "ppo", "A2C": "a2c", "SAC": "sac", "TD3": "td3", "DDPG": "ddpg",
             "RecurrentPPO": "recurrent-ppo"}


def from_sb3(model: Any, *, observation: ObservationSpec, task: Task | None = None,
             scenario: Mapping[str, Any] | None = None, vec_normalize: Any = None,
             origin: Mapping[str, Any] | None = None) -> tuple[PolicySpec, Weights]:
    """The safe-format actor of an SB3 / sb3-contrib model (module docstring).

    Args:
        model: a PPO, A2C, SAC, TD3, DDPG or RecurrentPPO model with an MLP policy on a ``Box``
            observation of ``observation.size`` and actions in ``[-1, 1]``.
        observation: what the model reads (e.g. :func:`consensus_env.policies.env_observation_spec`
            of its training env, with the frame stack and neighbour slots of its pipeline).
        task, scenario: what it was trained on (a benchmark :class:`Task`, else plain scenario
            options, ``"dt"`` and ``"max_cycles"`` among them).
        vec_normalize: the ``VecNormalize`` of its training stack (observation statistics only).
        origin: extra ``origin`` fields (e.g. ``{"seed": 0}``).

    Raises:
        InvalidParameterError: a model this format cannot represent (the message says what).
    """
    import torch

    name = type(model).__name__
    algo = SB3_ALGOS.get(name)
    if algo is None:
        raise InvalidParameterError(f"model: {name} is not exportable; one of {list(SB3_ALGOS)}")
    where = f"{name} policy"
    _check_spaces(model, observation, where)
    policy = model.policy
    if getattr(policy, "use_sde", False) or getattr(getattr(policy, "actor", None), "use_sde", False):
        raise InvalidParameterError(f"{where}: gSDE exploration (use_sde=True) is not exportable")
    weights: Weights = {}
    actor = policy.actor if algo in ("sac", "td3", "ddpg") else policy
    if type(actor.features_extractor).__name__ != "FlattenExtractor":
        kind = type(actor.features_extractor).__name__
        raise InvalidParameterError(f"{where}: features extractor {kind} is not exportable (FlattenExtractor "
                                    f"only)")
    cell: str | None = None
    cell_size, post = 0, tuple[int, ...]()
    if algo in ("ppo", "a2c"):
        linears, act = _hidden_layers(policy.mlp_extractor.policy_net, f"{where}.mlp_extractor.policy_net")
        pre = _put(weights, "pre", linears)
        head, squash = policy.action_net, "clip"
    elif algo == "recurrent-ppo":
        lstm = policy.lstm_actor
        if lstm.num_layers != 1 or lstm.bidirectional or lstm.proj_size or lstm.batch_first or not lstm.bias:
            raise InvalidParameterError(f"{where}: only a one-layer unidirectional LSTM with bias is "
                                        f"exportable")
        for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            weights[f"cell.{n}"] = as_array(getattr(lstm, f"{n}_l0"))
        linears, act = _hidden_layers(policy.mlp_extractor.policy_net, f"{where}.mlp_extractor.policy_net")
        pre, cell, cell_size = tuple[int, ...](), "lstm", int(lstm.hidden_size)
        post = _put(weights, "post", linears)
        head, squash = policy.action_net, "clip"
    elif algo == "sac":
        linears, act = _hidden_layers(policy.actor.latent_pi, f"{where}.actor.latent_pi")
        pre = _put(weights, "pre", linears)
        head, squash = policy.actor.mu, "tanh"
    else:  # td3, ddpg: mu = (Linear, act)* Linear Tanh
        mods = list(policy.actor.mu)
        if len(mods) < 2 or not isinstance(mods[-1], torch.nn.Tanh):
            raise InvalidParameterError(f"{where}: the actor must end with Linear, Tanh")
        linears, act = _hidden_layers(mods[:-2], f"{where}.actor.mu")
        pre = _put(weights, "pre", linears)
        head, squash = mods[-2], "tanh"
    if not isinstance(head, torch.nn.Linear) or head.bias is None:
        raise InvalidParameterError(f"{where}: the action head must be a Linear layer with bias")
    weights["head.weight"], weights["head.bias"] = as_array(head.weight), as_array(head.bias)
    norm, stats = _sb3_normalizer(vec_normalize, observation)
    weights.update(stats)
    network = NetworkSpec(pre=pre, cell=cell, cell_size=cell_size, post=post, activation=act or "tanh",
                          squash=squash)
    seed = getattr(model, "seed", None)
    spec = PolicySpec(network=network, observation=observation, **trained_on(task, scenario),
                      normalizer=norm,
                      origin={"framework": "sb3", "algo": algo, "agent_steps": int(model.num_timesteps),
                              **({"seed": int(seed)} if isinstance(seed, int) else {}), **(origin or {})},
                      versions=library_versions(*PACKAGES["sb3"]))
    return spec, weights


def export_sb3(path: str | Path) -> tuple[PolicySpec, Weights]:
    """The safe-format policy of an SB3 run or bundle at ``path`` (``consensus-train``'s ``OUT``, its
    ``final/``, ``models/<name>``): loads ``model.zip`` (unpickles: trusted files only)."""
    bundle = load_bundle(path)
    meta = bundle.meta
    task = None
    if meta.get("task"):
        task = get_task(str(meta["task"]))
    scenario: dict[str, Any] | None = None if task is not None else {
        k: meta[k] for k in ("scenario", "set", "dt", "max_cycles") if k in meta}
    # a task's bundle (training.task_runs) is scale-free with the task's action gain
    observation = bundle.layout.observation(scale_free=task is not None,
                                            action_gain=0.0 if task is None else task.action_gain)
    spec, weights = from_sb3(bundle.model, observation=observation, task=task,
                             scenario=scenario, vec_normalize=bundle.normalizer,
                             origin={k: meta[k] for k in ("seed",) if k in meta})
    if task is not None and meta.get("definition_hash"):
        spec = dataclasses.replace(spec, definition_hash=str(meta["definition_hash"]))  # the one trained on
    return spec, weights


# ---------------------------------------------------------------------------- RLlib
_RLLIB_LAYER = re.compile(r"^(encoder\.actor_encoder|encoder\.encoder|pi)\.net\.mlp\.(\d+)\.(weight|bias)$")


def rllib_state(source: Any, module_id: str = "shared") -> dict[str, np.ndarray]:
    """An RLModule's parameters as numpy arrays, from a state dict (name -> tensor or array), an
    ``RLModule`` (``state_dict()`` or ``get_state()``), an ``Algorithm`` (its module ``module_id``) or
    a module checkpoint directory (``RLModule.from_checkpoint``: needs ray; unpickles)."""
    if isinstance(source, (str, Path)):
        try:
            from ray.rllib.core.rl_module.rl_module import RLModule
        except ImportError:
            raise InvalidParameterError("rllib: reading an RLlib checkpoint needs ray[rllib] "
                                        "installed") from None
        p = Path(source)
        for cand in (p / RLLIB_FINAL_DIR / "module", p / "module", p):
            if cand.is_dir():
                try:
                    source = RLModule.from_checkpoint(str(cand.resolve()))
                    break
                except Exception as exc:  # RLlib raises many kinds on a bad checkpoint
                    raise InvalidParameterError(f"rllib: cannot load the RLModule in {cand}: "
                                                f"{type(exc).__name__}: {exc}") from None
        else:
            raise InvalidParameterError(f"rllib: {source}: no such RLModule checkpoint")
    if hasattr(source, "get_module") and not isinstance(source, Mapping):
        source = source.get_module(module_id)
    if not isinstance(source, Mapping):
        if hasattr(source, "state_dict"):
            source = source.state_dict()
        elif hasattr(source, "get_state"):
            source = source.get_state()
    if not isinstance(source, Mapping):
        raise InvalidParameterError(f"rllib: cannot read parameters from {type(source).__name__}")
    return {str(k): as_array(v) for k, v in source.items() if hasattr(v, "shape")}


def from_rllib(checkpoint_or_algo: Any, *, observation: ObservationSpec, task: Task | None = None,
               scenario: Mapping[str, Any] | None = None, activation: str = "tanh", module_id: str = "shared",
               origin: Mapping[str, Any] | None = None) -> tuple[PolicySpec, Weights]:
    """The safe-format actor of RLlib's default PPO torch RLModule (module docstring): the actor
    encoder's layers (each followed by ``activation``, RLlib's ``fcnet_activation``), the ``pi``
    head's hidden layers, and the mean rows of its output (``squash="clip"``).

    Raises:
        InvalidParameterError: parameters that are not this architecture (the message says what).
    """
    state = rllib_state(checkpoint_or_algo, module_id)
    act = activation_name(activation, "rllib")
    parts: dict[str, dict[int, dict[str, np.ndarray]]] = {"encoder": {}, "pi": {}}
    for key, value in state.items():
        m = _RLLIB_LAYER.match(key)
        if m:
            part = "pi" if m.group(1) == "pi" else "encoder"
            parts[part].setdefault(int(m.group(2)), {})[m.group(3)] = value
    if not parts["pi"]:
        raise InvalidParameterError(f"rllib: no pi.net.mlp.* parameters (the default PPO RLModule); got "
                                    f"{sorted(state)[:8]}")
    layers = [parts[part][i] for part in ("encoder", "pi") for i in sorted(parts[part])]
    if any(set(layer) != {"weight", "bias"} or layer["weight"].ndim != 2 for layer in layers):
        raise InvalidParameterError("rllib: every layer needs a 2-D weight and a bias (no LayerNorm)")
    weights: Weights = {}
    for k, layer in enumerate(layers[:-1]):
        weights[f"pre.{k}.weight"], weights[f"pre.{k}.bias"] = layer["weight"], layer["bias"]
    out = layers[-1]
    a = observation.actions
    if out["weight"].shape[0] not in (a, 2 * a):
        raise InvalidParameterError(f"rllib: the pi head outputs {out['weight'].shape[0]} values for {a} "
                                    f"actions")
    weights["head.weight"], weights["head.bias"] = out["weight"][:a], out["bias"][:a]
    if layers[0]["weight"].shape[1] != observation.size:
        raise InvalidParameterError(f"rllib: the module reads {layers[0]['weight'].shape[1]} values, the "
                                    f"observation spec has size {observation.size}")
    network = NetworkSpec(pre=tuple(int(layer["bias"].shape[0]) for layer in layers[:-1]), activation=act,
                          squash="clip")
    spec = PolicySpec(network=network, observation=observation, **trained_on(task, scenario),
                      origin={"framework": "rllib", "algo": "ppo", **(origin or {})},
                      versions=library_versions(*PACKAGES["rllib"]))
    return spec, weights


def export_rllib(path: str | Path) -> tuple[PolicySpec, Weights]:
    """The safe-format policy of a ``consensus-train --framework rllib`` run ``OUT`` (or its
    ``OUT/final_rllib``): the module and the layout of its ``policy.json`` (loads the RLlib
    checkpoint: needs ray, unpickles, trusted files only)."""
    p = Path(path)
    folder = p / RLLIB_FINAL_DIR if (p / RLLIB_FINAL_DIR).is_dir() else p
    meta = read_json(folder / "policy.json", "rllib")
    if not isinstance(meta, dict) or "layout" not in meta:
        raise InvalidParameterError(f"rllib: {folder / 'policy.json'} is not the layout of an exported "
                                    f"RLModule")
    scenario = {k: meta[k] for k in ("scenario", "set", "dt", "max_cycles") if k in meta}
    return from_rllib(folder / "module", observation=ObsLayout.from_dict(meta["layout"]).observation(),
                      scenario=scenario, origin={k: meta[k] for k in ("agent_steps",) if k in meta})


# ---------------------------------------------------------------------------- CLI
@dataclass
class ExportArgs:
    """``consensus-export {sb3,benchmarl,rllib} PATH [--out DIR]``."""

    framework: str = option("the framework of the run", positional=True, choices=FRAMEWORKS)
    path: str = option("the run: an SB3 run or bundle (OUT, OUT/final, models/NAME), a BenchMARL experiment "
                       "folder or checkpoint, an RLlib run (OUT)", positional=True)
    out: str = option("the saved policy's directory (default PATH/policy)", "")


DESCRIPTION = ("Export a trained policy into the safe format (policy.json + weights.npz). The INPUT is "
               "trusted: it is read with the framework's loader, which unpickles and can run code; export "
               "only runs you trust. The OUTPUT is safe: consensus-eval --policy sb3:DIR (or benchmarl:, "
               "rllib:, policy:) reads it without unpickling.")
def export_benchmarl(path: str | Path) -> tuple[PolicySpec, Weights]:
    """:func:`consensus_env.benchmarl.export.from_benchmarl` of an experiment folder or checkpoint."""
    from consensus_env.benchmarl.export import from_benchmarl

    return from_benchmarl(path)


EXPORTERS: dict[str, Callable[[str | Path], tuple[PolicySpec, Weights]]] = {
    "sb3": export_sb3, "benchmarl": export_benchmarl, "rllib": export_rllib}


def export(framework: str, path: str | Path, out: str | Path | None = None) -> Path:
    """Export the run at ``path`` of ``framework`` into ``out`` (default ``path/policy``)."""
    if framework not in EXPORTERS:
        raise InvalidParameterError(f"framework: must be one of {list(FRAMEWORKS)}, got {framework!r}")
    if not Path(path).exists():
        raise InvalidParameterError(f"{framework}: {path}: no such file or directory")
    spec, weights = EXPORTERS[framework](path)
    target = Path(out) if out else (Path(path) if Path(path).is_dir() else Path(path).parent) / "policy"
    return save_policy(target, spec, weights)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (exit status and one-line errors: :mod:`training.cli`)."""
    args = parse(ExportArgs, argv, PROG, DESCRIPTION)

    def body() -> None:
        import torch

        torch.set_num_threads(1)
        target = export(args.framework, args.path, args.out or None)
        print(f"wrote {target} (evaluate it with consensus-eval --policy {args.framework}:{target})")

    return cli.run(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
