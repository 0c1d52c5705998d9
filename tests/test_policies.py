"""The safe policy format (consensus_env.policies): round trips, the numpy forward pass against torch,
the binding rules, re-padding and frame stacking against hand-built observations, and refusals of
damaged or unsafe files (nothing is unpickled).

References: torch's own modules (``nn.Linear``, ``nn.GRUCell``, ``nn.LSTM``) in float64 with the same
weights, and observations re-laid by hand from the env's raw state, never the code under test.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from consensus_env.benchmark import get_task
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.policies import (
    NetworkSpec,
    ObservationSpec,
    PolicySpec,
    SavedPolicy,
    load_policy,
    relayout,
    save_policy,
)
from consensus_env.policies.network import weight_shapes
from consensus_env.scenarios import make_scenario
from consensus_env.simulate import simulate_batch

ROOT = Path(__file__).resolve().parents[1]


def random_weights(net: NetworkSpec, obs: ObservationSpec, seed: int = 0, *, normalizer: bool = False,
                   dtype: Any = np.float32) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shapes = weight_shapes(net, obs.size, obs.actions, normalizer=normalizer)
    w = {k: (0.7 * rng.standard_normal(s)).astype(dtype) for k, s in shapes.items()}
    if normalizer:
        w["obs_var"] = rng.uniform(0.2, 3.0, obs.size).astype(dtype)
    return w


def obs_spec(max_degree: int = 2, *, prev_action: bool = False, time_feature: bool = False,
             scale_free: bool = False, action_gain: float = 0.0, frame_stack: int = 1, joint: int = 0,
             extras: tuple[str, ...] = ()) -> ObservationSpec:
    frame = 3 + 3 * max_degree + int(prev_action) + int(time_feature) + len(extras)
    return ObservationSpec(size=frame * frame_stack * max(joint, 1), max_degree=max_degree,
                           prev_action=prev_action, time_feature=time_feature, scale_free=scale_free,
                           action_gain=action_gain, frame_stack=frame_stack, extras=extras,
                           joint_agents=joint)


def make_policy(net: NetworkSpec | None = None, obs: ObservationSpec | None = None, *, seed: int = 0,
                normalizer: bool = False, **spec_kw: Any) -> SavedPolicy:
    net = net or NetworkSpec(pre=(16, 8))
    obs = obs or obs_spec()
    norm = {"clip": 5.0, "eps": 1e-8} if normalizer else None
    spec = PolicySpec(network=net, observation=obs, normalizer=norm, **spec_kw)
    return SavedPolicy(spec, random_weights(net, obs, seed, normalizer=normalizer))


# ---------------------------------------------------------------------------- the torch reference
def torch_reference(policy: SavedPolicy, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """The policy's actions over a sequence of input batches, computed by torch modules (float64)
    holding the same weights; the recurrent state carried by torch from zeros."""
    import torch

    net, w = policy.spec.network, {k: torch.tensor(np.asarray(v, dtype=np.float64))
                                   for k, v in policy.weights.items()}
    act: Any = torch.nn.Tanh() if net.activation == "tanh" else torch.nn.ReLU()

    def linear(prefix: str) -> torch.nn.Linear:
        weight = w[f"{prefix}.weight"]
        lin = torch.nn.Linear(weight.shape[1], weight.shape[0]).double()
        with torch.no_grad():
            lin.weight.copy_(weight)
            lin.bias.copy_(w[f"{prefix}.bias"])
        return lin

    pre = torch.nn.Sequential(*[m for k in range(len(net.pre)) for m in (linear(f"pre.{k}"), act)])
    post = torch.nn.Sequential(*[m for k in range(len(net.post)) for m in (linear(f"post.{k}"), act)])
    head = linear("head")
    cell: Any = None
    if net.cell is not None:
        width = net.pre[-1] if net.pre else policy.spec.observation.size
        cell = (torch.nn.GRUCell(width, net.cell_size) if net.cell == "gru"
                else torch.nn.LSTM(width, net.cell_size, num_layers=1)).double()
        suffix = "" if net.cell == "gru" else "_l0"  # (nn.LSTM names its one layer's arrays *_l0)
        names = {n: n + suffix for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")}
        with torch.no_grad():
            for ours, theirs in names.items():
                getattr(cell, theirs).copy_(w[f"cell.{ours}"])
    norm = policy.spec.normalizer
    out, state = [], None
    with torch.no_grad():
        for x in inputs:
            z = torch.tensor(x, dtype=torch.float64)
            if norm is not None:
                z = torch.clamp((z - w["obs_mean"]) / torch.sqrt(w["obs_var"] + norm["eps"]), -norm["clip"],
                                norm["clip"])
            h = pre(z)
            if net.cell == "gru":
                state = cell(h, state)
                h = post(state)
            elif net.cell == "lstm":
                seq, state = cell(h[None], state)
                h = post(seq[0])
            m = head(h)
            out.append((torch.clamp(m, -1, 1) if net.squash == "clip" else torch.tanh(m)).numpy())
    return out


NETWORKS = {
    "mlp-tanh": NetworkSpec(pre=(16, 8), activation="tanh"),
    "mlp-relu-tanh-squash": NetworkSpec(pre=(12, 12, 6), activation="relu", squash="tanh"),
    "gru": NetworkSpec(pre=(10,), cell="gru", cell_size=7),
    "lstm": NetworkSpec(pre=(), cell="lstm", cell_size=6, post=(9, 5)),
}


@pytest.mark.parametrize("name", list(NETWORKS))
@pytest.mark.parametrize("normalizer", [False, True])
def test_forward_equals_torch(name: str, normalizer: bool) -> None:
    pytest.importorskip("torch")
    policy = make_policy(NETWORKS[name], normalizer=normalizer, seed=3)
    rng = np.random.default_rng(1)
    inputs = [3.0 * rng.standard_normal((5, policy.spec.observation.size)) for _ in range(6)]
    expected = torch_reference(policy, inputs)
    state = None
    for x, ref in zip(inputs, expected, strict=True):
        got, state = policy.forward(x, state)
        assert got.shape == (5, 1)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
    assert np.std(np.concatenate(expected)) > 1e-2  # not saturated into a constant


def test_sigmoid_and_tanh_stay_finite_for_huge_inputs() -> None:
    policy = make_policy(NETWORKS["lstm"], seed=2)
    big = np.full((2, policy.spec.observation.size), 1e300)
    a, (h, c) = policy.forward(big)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(h)) and np.all(np.isfinite(c))


# ---------------------------------------------------------------------------- save and load
def test_round_trip(tmp_path: Path) -> None:
    net = NetworkSpec(pre=(8,), cell="gru", cell_size=4)
    obs = obs_spec(3, prev_action=True, time_feature=True, scale_free=True, action_gain=10.0, frame_stack=2)
    weights = random_weights(net, obs, normalizer=True)
    weights["head.bias"] = weights["head.bias"].astype(np.float64)  # mixed dtypes are kept
    spec = PolicySpec(network=net, observation=obs, task="Ring10-v1", definition_hash="0123456789abcdef",
                      normalizer={"clip": 10.0, "eps": 1e-8}, origin={"framework": "native", "seed": 3},
                      versions={"numpy": np.__version__})
    out = save_policy(tmp_path / "p", spec, weights)
    assert sorted(p.name for p in out.iterdir()) == ["policy.json", "weights.npz"]
    loaded = load_policy(out)
    assert loaded.spec == spec
    assert set(loaded.weights) == set(weights)
    for k, v in weights.items():
        assert loaded.weights[k].dtype == v.dtype
        np.testing.assert_array_equal(loaded.weights[k], v)
    text = (out / "policy.json").read_text(encoding="utf-8")
    assert json.loads(text)["format"] == "consensus_env-policy/1"
    assert text == json.dumps(json.loads(text), indent=2, sort_keys=True) + "\n"  # sorted keys
    # replacing a saved policy in place is allowed; a directory that is something else is not
    save_policy(out, spec, weights)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "model.zip").write_bytes(b"x")
    with pytest.raises(InvalidParameterError, match="not a saved policy"):
        save_policy(tmp_path / "run", spec, weights)
    assert (tmp_path / "run" / "model.zip").read_bytes() == b"x"


def test_loading_imports_no_framework(tmp_path: Path) -> None:
    path = save_policy(tmp_path / "p", make_policy().spec, make_policy().weights)
    code = ("import sys; from consensus_env.policies import load_policy; p = load_policy(sys.argv[1]); "
            "bad = [m for m in ('torch', 'stable_baselines3', 'benchmarl', 'ray') if m in sys.modules]; "
            "print(bad)")
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]"


def _saved(tmp_path: Path) -> Path:
    policy = make_policy(normalizer=True)
    return save_policy(tmp_path / "p", policy.spec, policy.weights)


def _one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_object_array_in_npz_is_refused(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    with np.load(path / "weights.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["head.bias"] = np.array([object()], dtype=object)
    with open(path / "weights.npz", "wb") as f:
        np.savez(f, **arrays)  # (np.savez pickles the object array into the .npy member)
    with pytest.raises(InvalidParameterError) as exc:
        load_policy(path)
    assert "weights.npz" in _one_line(exc) and "refused" in str(exc.value)


class _Marker:
    """Unpickling it would create a file (the test checks it never exists)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (Path(self.path),))


def test_pickle_member_in_npz_is_refused_and_not_run(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    marker = tmp_path / "ran"
    with zipfile.ZipFile(path / "weights.npz", "a") as z:
        z.writestr("payload.pkl", pickle.dumps(_Marker(str(marker))))
    with pytest.raises(InvalidParameterError) as exc:
        load_policy(path)
    assert "payload.pkl" in _one_line(exc)
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["truncated", "garbage", "not-utf8", "list", "old-format", "unknown-field",
                                    "bad-field"])
def test_invalid_json_is_refused_naming_the_file(tmp_path: Path, damage: str) -> None:
    path = _saved(tmp_path)
    f = path / "policy.json"
    text = f.read_text(encoding="utf-8")
    data = json.loads(text)
    if damage == "truncated":
        f.write_text(text[: len(text) // 2], encoding="utf-8")
    elif damage == "garbage":
        f.write_text("{not json", encoding="utf-8")
    elif damage == "not-utf8":
        f.write_bytes(b"\xff\xfe{}")
    elif damage == "list":
        f.write_text("[1, 2]", encoding="utf-8")
    elif damage == "old-format":
        f.write_text(json.dumps({"format": 1, "algo": "ppo"}), encoding="utf-8")
    elif damage == "unknown-field":
        data["observation"]["colour"] = "red"
        f.write_text(json.dumps(data), encoding="utf-8")
    else:
        data["network"]["activation"] = "gelu"
        f.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(InvalidParameterError) as exc:
        load_policy(path)
    assert str(f) in _one_line(exc)
    if damage == "bad-field":
        assert "network.activation" in str(exc.value) and "tanh" in str(exc.value)
    if damage == "unknown-field":
        assert "colour" in str(exc.value)


@pytest.mark.parametrize("damage", ["missing", "extra", "shape", "int", "nan", "not-zip", "no-file",
                                    "negative-var"])
def test_bad_weights_are_refused(tmp_path: Path, damage: str) -> None:
    path = _saved(tmp_path)
    with np.load(path / "weights.npz") as z:
        arrays = {k: z[k] for k in z.files}
    if damage == "missing":
        del arrays["pre.1.weight"]
    elif damage == "extra":
        arrays["spare"] = np.zeros(3, dtype=np.float32)
    elif damage == "shape":
        arrays["head.weight"] = np.zeros((2, 8), dtype=np.float32)
    elif damage == "int":
        arrays["head.bias"] = np.zeros(1, dtype=np.int64)
    elif damage == "nan":
        arrays["pre.0.bias"][0] = np.nan
    elif damage == "negative-var":
        arrays["obs_var"][0] = -1.0
    if damage == "not-zip":
        (path / "weights.npz").write_bytes(b"PK not really a zip")
    elif damage == "no-file":
        (path / "weights.npz").unlink()
    else:
        with open(path / "weights.npz", "wb") as f:
            np.savez(f, **arrays)
    word = {"missing": "pre.1.weight", "extra": "spare", "shape": "head.weight", "int": "head.bias",
            "nan": "pre.0.bias", "not-zip": "npz", "no-file": "weights.npz",
            "negative-var": "obs_var"}[damage]
    with pytest.raises(InvalidParameterError) as exc:
        load_policy(path)
    assert word in _one_line(exc)


@pytest.mark.parametrize(("kwargs", "word"), [
    ({"size": 10}, "observation.size"),
    ({"scale_free": True, "action_gain": 0.0}, "action_gain"),
    ({"max_degree": 0}, "max_degree"),
    ({"frame_stack": 0}, "frame_stack"),
    ({"prev_action": 1}, "prev_action"),
    ({"extras": "base_action"}, "extras"),
])
def test_invalid_observation_spec(kwargs: dict[str, Any], word: str) -> None:
    base = dataclasses.asdict(obs_spec())
    with pytest.raises(InvalidParameterError, match=word):
        ObservationSpec(**{**base, **kwargs})


def test_invalid_network_and_policy_spec() -> None:
    with pytest.raises(InvalidParameterError, match=r"network\.cell"):
        NetworkSpec(cell="rnn", cell_size=3)
    with pytest.raises(InvalidParameterError, match=r"network\.cell_size"):
        NetworkSpec(cell="gru")
    with pytest.raises(InvalidParameterError, match=r"network\.post"):
        NetworkSpec(post=(4,))
    with pytest.raises(InvalidParameterError, match="residual"):
        PolicySpec(network=NetworkSpec(), observation=obs_spec(), interface="residual")
    with pytest.raises(InvalidParameterError, match="normalizer"):
        PolicySpec(network=NetworkSpec(), observation=obs_spec(), normalizer={"clip": 1.0})


# ---------------------------------------------------------------------------- binding
def _task_policy(task_id: str = "Ring10-v1", **obs_kw: Any) -> tuple[Any, SavedPolicy]:
    task = get_task(task_id)
    env = BatchedConsensusEnv(**task.make_env_kwargs("learner"))
    b = env.observation_builder
    kw = {"prev_action": b.prev_action, "time_feature": b.time_feature, "scale_free": True,
          "action_gain": task.action_gain, **obs_kw}
    policy = make_policy(obs=obs_spec(kw.pop("max_degree", b.max_degree), **kw), task=task.id,
                         definition_hash=task.definition_hash())
    return task, policy


@pytest.mark.parametrize(("change", "words"), [
    ({"scale_free": False}, ["scale_free=True", "scale_free=False"]),
    ({"action_gain": 5.0}, ["action_gain=10.0", "action_gain=5.0"]),
    ({"prev_action": False}, ["prev_action=True", "prev_action=False"]),
    ({"time_feature": False}, ["time_feature=True", "time_feature=False"]),
])
def test_binding_refuses_another_observation_or_action_spec(change: dict[str, Any], words: list[str]) -> None:
    task, policy = _task_policy()
    kw = {**task.make_env_kwargs("learner"), **change}
    with pytest.raises(InvalidParameterError) as exc:
        policy.bind(BatchedConsensusEnv(**kw), task=task)
    text = _one_line(exc)
    for w in words:
        assert w in text


def test_binding_refuses_a_larger_graph_and_another_task() -> None:
    task, policy = _task_policy()  # ring: 2 neighbour slots
    star = {**task.make_env_kwargs("learner"),
            "scenario": make_scenario("constant", graph="star", n_agents=5)}
    with pytest.raises(InvalidParameterError) as exc:
        policy.bind(BatchedConsensusEnv(**star))
    assert "max_degree=2" in _one_line(exc) and "degree 4" in str(exc.value)
    other = get_task("Ring10Sat-v1")
    with pytest.raises(InvalidParameterError) as exc:
        policy.bind(BatchedConsensusEnv(**other.make_env_kwargs("learner")), task=other)
    assert "Ring10-v1" in _one_line(exc) and "Ring10Sat-v1" in str(exc.value)
    redefined = dataclasses.replace(task, budget=task.budget + 1)  # same id, another definition
    assert redefined.id == task.id and redefined.definition_hash() != task.definition_hash()
    with pytest.raises(InvalidParameterError) as exc:
        policy.bind(BatchedConsensusEnv(**task.make_env_kwargs("learner")), task=redefined)
    text = _one_line(exc)
    assert task.definition_hash() in text and redefined.definition_hash() in text


def test_binding_refuses_the_controller_interface_and_interface_features() -> None:
    task, policy = _task_policy()
    with pytest.raises(InvalidParameterError, match="--task Ring10-v1"):
        policy.bind(BatchedConsensusEnv(**task.make_env_kwargs("controller")))
    _, extra = _task_policy(extras=("base_action",))
    with pytest.raises(InvalidParameterError, match="base_action"):
        extra.bind(BatchedConsensusEnv(**task.make_env_kwargs("learner")))
    residual_spec = dataclasses.replace(policy.spec, interface="residual",
                                        residual={"base": "adaptive-tuned", "bound": 0.5})
    residual = SavedPolicy(residual_spec, policy.weights)
    with pytest.raises(InvalidParameterError, match="interface='residual'"):
        residual.bind(BatchedConsensusEnv(**task.make_env_kwargs("learner")))


def _padded_by_hand(x: np.ndarray, r: np.ndarray, graph: Any, slots: int) -> np.ndarray:
    """Plain local observations ``(n, 3 + 3 slots)`` of one state, built from the graph's neighbour
    lists (increasing neighbour index), zero slots beyond each agent's degree."""
    n = x.shape[0]
    out = np.zeros((n, 3 + 3 * slots))
    for i in range(n):
        nbrs = sorted(int(j) for j in graph.neighbor_table[i] if j >= 0)
        out[i, :3] = x[i], r[i], x[i] - r[i]
        for k, j in enumerate(nbrs):
            out[i, 3 + k], out[i, 3 + slots + k], out[i, 3 + 2 * slots + k] = x[j], r[j], 1.0
    return out


def test_repad_equals_observations_built_by_hand() -> None:
    sc = make_scenario("paper-a")  # a 3-agent line: D = 2
    lo = LocalObservation(sc.graph, dtype=np.float64)
    x, r = np.array([[0.2, 0.4, 1.2]]), np.array([[0.3, 0.5, 0.7]])
    got = relayout(lo.build(x, r)[0], lo, 4)
    np.testing.assert_array_equal(got, _padded_by_hand(x[0], r[0], sc.graph, 4))
    with pytest.raises(InvalidParameterError, match="maximum degree 2"):
        relayout(lo.build(x, r)[0], lo, 1)


def test_bound_policy_repads_and_stacks_frames_like_a_hand_pipeline() -> None:
    """A policy of D = 4 slots and 3 stacked frames, normalised, on the 3-agent line (D = 2) with the
    previous action: its actions equal the network on frames re-laid and stacked by hand (zeros
    after normalisation before the first frame), across an episode restart."""
    sc = make_scenario("paper-a", alpha=None, beta=None, x0=None)
    obs = obs_spec(4, prev_action=True, frame_stack=3)
    policy = make_policy(NetworkSpec(pre=(16,)), obs, normalizer=True, seed=5)
    env = BatchedConsensusEnv(sc, batch_size=2, dt=0.05, max_cycles=50, prev_action=True,
                              obs_dtype=np.float64)
    bound = policy.bind(env)
    env.seed_rows(range(2), [4, 5])
    env.reset_rows(np.arange(2))
    w = policy.weights
    std = np.sqrt(w["obs_var"].astype(np.float64) + 1e-8)
    mean = w["obs_mean"].astype(np.float64)
    frame_size = obs.frame_size
    history: list[list[Any]] = [[] for _ in range(6)]  # normalised frames per row (2 copies x 3)
    actions_seen = []
    for step in range(7):
        start = np.full(6, step == 0)
        if step == 4:
            start[3:] = True  # copy 1 restarts its episode
        o = env.observe()
        got, _ = bound.predict(o.reshape(6, -1), episode_start=start)
        expected = np.zeros((6, 1))
        for row in range(6):
            b, i = divmod(row, 3)
            if start[row]:
                history[row] = []
            base = _padded_by_hand(env.core.x[b], env.core.r[b], sc.graph, 4)[i]
            frame = np.concatenate([base, [env.prev_action[b, i]]])
            history[row].append(frame)
            slots = ([None] * 3 + history[row])[-3:]  # oldest first; None before the episode's first frame
            cols = [slice(j * frame_size, (j + 1) * frame_size) for j in range(3)]
            z = np.concatenate([np.zeros(frame_size) if f is None else np.clip((f - mean[c]) / std[c], -5, 5)
                                for c, f in zip(cols, slots, strict=True)])
            h = np.tanh(z @ w["pre.0.weight"].astype(np.float64).T + w["pre.0.bias"])
            expected[row] = np.clip(h @ w["head.weight"].astype(np.float64).T + w["head.bias"], -1, 1)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
        actions_seen.append(got)
        env.step(got.reshape(2, 3))
    assert np.std(np.concatenate(actions_seen)) > 1e-2


def test_bound_recurrent_state_restarts_per_row() -> None:
    """Rows restarted by episode_start act as a fresh policy; the others keep their state."""
    task, _ = _task_policy()
    b = BatchedConsensusEnv(**task.make_env_kwargs("learner")).observation_builder
    policy = make_policy(NetworkSpec(pre=(8,), cell="gru", cell_size=5),
                         obs_spec(b.max_degree, prev_action=True, time_feature=True, scale_free=True,
                                  action_gain=10.0), seed=1)
    env = BatchedConsensusEnv(**task.make_env_kwargs("learner"))
    bound = policy.bind(env)
    rng = np.random.default_rng(0)
    seq = [rng.standard_normal((4, b.size)) for _ in range(5)]
    for k, o in enumerate(seq):
        bound.predict(o, episode_start=np.full(4, k == 0))
    fresh = rng.standard_normal((4, b.size))
    got, _ = bound.predict(fresh, episode_start=np.array([True, False, False, True]))
    alone, _ = policy.forward(fresh)  # a zero state
    np.testing.assert_allclose(got[[0, 3]], alone[[0, 3]], atol=0)
    assert not np.allclose(got[[1, 2]], alone[[1, 2]])


def test_bound_policy_through_simulate_batch() -> None:
    """simulate_batch builds its engine with the features of the bound controller's builder; the
    trajectory's inputs are u_max times the policy's actions on the recorded states."""
    sc = make_scenario("paper-a", alpha=None, beta=None, x0=None)
    policy = make_policy(obs=obs_spec(2, prev_action=True), seed=7)
    from baselines import make_context

    ctx = make_context(sc, dt=0.05, max_cycles=10,
                       observation_builder=LocalObservation(sc.graph, prev_action=True, dtype=np.float64))
    bound = policy.bind(ctx)
    traj = simulate_batch(sc, bound, horizon=0.5, dt=0.05, seeds=[1, 2])
    prev = np.zeros((2, 3))
    for k in range(traj.u.shape[0]):
        rows = []
        for b in range(2):
            base = _padded_by_hand(traj.x[k, b], traj.r[k, b], sc.graph, 2)
            rows.append(np.concatenate([base, prev[b][:, None]], axis=1))
        a, _ = policy.forward(np.concatenate(rows))
        np.testing.assert_allclose(traj.u[k], sc.u_max * a.reshape(2, 3), rtol=1e-12, atol=1e-12)
        prev = a.reshape(2, 3)


def test_predict_refuses_bad_input() -> None:
    task, policy = _task_policy()
    bound = policy.bind(BatchedConsensusEnv(**task.make_env_kwargs("learner")), task=task)
    size = bound.observation_builder.size
    with pytest.raises(InvalidParameterError, match="observation"):
        bound.predict(np.zeros((10, size + 3)))
    with pytest.raises(InvalidParameterError, match="NaN"):
        bound.predict(np.full((10, size), np.nan))
    with pytest.raises(InvalidParameterError, match="episode_start"):
        bound.predict(np.zeros((10, size)), episode_start=np.ones(3, dtype=bool))
    with pytest.raises(InvalidParameterError, match="deterministic"):
        bound.predict(np.zeros((10, size)), deterministic=False)
    with pytest.raises(InvalidParameterError, match="env"):
        policy.bind(object())


def test_centralised_policy_acts_on_whole_copies() -> None:
    sc = make_scenario("paper-a")
    obs = obs_spec(2, joint=3, frame_stack=2)
    policy = make_policy(NetworkSpec(pre=(8,)), obs, seed=4)
    env = BatchedConsensusEnv(sc, batch_size=2, obs_dtype=np.float64)
    bound = policy.bind(env)
    env.seed_rows(range(2), [0, 1])
    env.reset_rows(np.arange(2))
    o = env.observe()
    got, _ = bound.predict(o.reshape(6, -1), episode_start=np.ones(6, dtype=bool))
    z = np.concatenate([np.zeros((2, 27)), o.reshape(2, 27)], axis=1)
    expected, _ = policy.forward(z)
    np.testing.assert_allclose(got.reshape(2, 3), expected, atol=0)
    with pytest.raises(InvalidParameterError, match="whole copies"):
        bound.predict(o.reshape(6, -1)[:4])
    with pytest.raises(InvalidParameterError, match="3 agents"):
        policy.bind(BatchedConsensusEnv("constant", obs_dtype=np.float64))
