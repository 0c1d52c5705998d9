"""Every action dtype steps the same on every view and backend.

numpy: every real dtype numpy offers (``int8`` .. ``uint64``, ``float16``, ``float32``,
``float64``, ``longdouble``) takes the step its values take as float64, bit for bit, in the
PettingZoo parallel and AEC envs, the Gymnasium env, the vector env and the SB3 adapter, with the
compiled (numba) backend and with plain numpy; every other dtype numpy offers (bools, complex
numbers, strings, bytes, objects, datetimes, timedeltas, void) is refused with
:class:`~consensus_env.errors.InvalidActionError` ("must be real numbers") before the env
advances.

torch, in :class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv`: every real dtype torch can
build a tensor of (``float16``, ``bfloat16``, the ``float8`` formats, ``int8`` .. ``uint64``) steps
like the same values in float64; ``bool`` and complex tensors are refused with the same error. The
TorchRL env's other inputs (a missing action key, a meta-device tensor, an unavailable device, a
non-bool ``_reset`` mask) are one-line typed errors naming the parameter.

The fuzzed form of the same promise (random configurations and action sequences):
``tests/test_fuzz_envs.py::test_every_action_dtype_steps_like_float64``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from conftest import (
    NUMPY_DTYPES,
    OTHER_NUMPY,
    REAL_NUMPY,
    in_dtype,
    refused_array,
    torch_dtypes,
    torch_in_dtype,
)
from conftest import sb3_adapter as SharedPolicyVecEnv

import consensus_env as ce
from consensus_env.backends import numba as numba_backend
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv
from consensus_env.errors import InvalidActionError, InvalidParameterError

N, B = 4, 2  # agents; rows of the batched views
KW: dict[str, Any] = {"scenario": "constant", "n_agents": N, "max_cycles": 6}


def test_the_dtype_lists_cover_numpy() -> None:
    kinds = {d.kind for d in NUMPY_DTYPES}
    assert {"i", "u", "f", "b", "c", "U", "S", "O", "M", "m", "V"} <= kinds
    assert {np.dtype(np.float16), np.dtype(np.longdouble), np.dtype(np.uint64), np.dtype(np.int8)} <= set(
        REAL_NUMPY)


def values(dtype: np.dtype[Any], shape: tuple[int, ...], k: int) -> np.ndarray:
    """Actions of ``dtype`` for step ``k``: inside and outside the box, fractions and whole numbers
    (their absolute values for an unsigned dtype)."""
    rng = np.random.default_rng(k)
    return in_dtype(rng.choice([-3.0, -1.0, -0.75, -0.3, 0.0, 0.2, 0.5, 1.0, 2.0], size=shape), dtype)


# ---------------------------------------------------------------------------- the numpy views
def _parallel() -> Any:
    return ce.parallel_env(**KW)


def _aec() -> Any:
    return ce.env(**KW)


VIEWS: dict[str, tuple[Callable[[], Any], tuple[int, ...]]] = {
    "parallel": (_parallel, (N, 1)),
    "parallel 0-d": (_parallel, (N,)),
    "aec": (_aec, (N, 1)),
    "gym": (lambda: ConsensusGymEnv(**KW), (N,)),
    "vector": (lambda: ConsensusVectorEnv(B, **KW), (B, N)),
    "sb3": (lambda: SharedPolicyVecEnv(B, **KW), (B * N, 1)),
    "sb3 flat": (lambda: SharedPolicyVecEnv(B, **KW), (B * N,)),
}


def reset(view: str, env: Any) -> Any:
    if view.startswith("sb3"):
        env.seed(3)
        return env.reset()
    if view == "aec":
        env.reset(seed=3)
        return env.observe("agent_0")
    return env.reset(seed=3)


def step(view: str, env: Any, a: np.ndarray) -> Any:
    """One step of ``view`` under ``a`` (in the view's action layout); what it returned."""
    if view.startswith("parallel"):
        return env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
    if view == "aec":
        out = []
        for i in range(N):
            env.step(a[i])
            out.append(env.last())
        return out
    return env.step(a)


def t_of(view: str, env: Any) -> np.ndarray:
    return np.array((env.unwrapped if view == "aec" else env).core.t)


def same(x: Any, y: Any) -> None:
    """``x == y`` bit for bit, recursively."""
    if isinstance(x, dict):
        assert list(x) == list(y)
        for k in x:
            same(x[k], y[k])
    elif isinstance(x, (list, tuple)):
        assert len(x) == len(y)
        for u, v in zip(x, y, strict=True):
            same(u, v)
    elif isinstance(x, (str, bool, type(None))):
        assert x == y
    else:
        u, v = np.asarray(x), np.asarray(y)
        assert u.dtype == v.dtype and np.array_equal(u, v), (u, v)


@pytest.fixture(params=["numba", "numpy"])
def backend(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    if request.param == "numpy":
        monkeypatch.setattr(numba_backend, "AVAILABLE", False)
    elif not numba_backend.AVAILABLE:
        pytest.skip("numba is not installed")
    return str(request.param)


@pytest.mark.parametrize("view", list(VIEWS))
@pytest.mark.parametrize("dtype", REAL_NUMPY, ids=str)
def test_every_real_numpy_dtype_steps_like_its_float64_values(view: str, dtype: np.dtype[Any],
                                                              backend: str) -> None:
    build, shape = VIEWS[view]
    env, ref = build(), build()
    same(reset(view, env), reset(view, ref))
    for k in range(8):  # past the end of an episode: the autoresets of the batched views too
        a = values(dtype, shape, k)
        if view in ("parallel", "parallel 0-d", "aec", "gym") and k and k % KW["max_cycles"] == 0:
            same(reset(view, env), reset(view, ref))
        same(step(view, env, a), step(view, ref, a.astype(np.float64)))


@pytest.mark.parametrize("view", list(VIEWS))
@pytest.mark.parametrize("dtype", OTHER_NUMPY, ids=str)
def test_every_other_numpy_dtype_is_refused_before_the_env_advances(view: str, dtype: np.dtype[Any],
                                                                     backend: str) -> None:
    if view == "parallel 0-d" and dtype.kind == "O":
        pytest.skip("an object array's entries are Python objects: each is judged by its own type")
    build, shape = VIEWS[view]
    env = build()
    reset(view, env)
    before = t_of(view, env)
    with pytest.raises(InvalidActionError) as info:
        step(view, env, refused_array(dtype, shape))
    msg = str(info.value)
    assert "must be real numbers" in msg and "\n" not in msg, msg
    np.testing.assert_array_equal(t_of(view, env), before)


# ---------------------------------------------------------------------------- TorchRL
TORCH_REAL, TORCH_REFUSED = torch_dtypes()


def torch_env(**kw: Any) -> Any:
    pytest.importorskip("torchrl")
    from consensus_env.wrappers.torchrl import ConsensusTorchEnv

    env = ConsensusTorchEnv(num_envs=B, **{**KW, **kw})
    env.set_seed(3)
    return env


def torch_step(env: Any, td: Any, action: Any) -> Any:
    td = td.clone()
    td.set(("agents", "action"), action)
    return env.step(td)


def test_the_torch_dtype_lists_cover_torch() -> None:
    torch = pytest.importorskip("torch")
    assert {torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int8, torch.uint8,
            torch.int64} <= set(TORCH_REAL)
    assert {torch.bool, torch.complex64, torch.complex128} <= set(TORCH_REFUSED)


@pytest.mark.parametrize("dtype", TORCH_REAL, ids=str)
def test_every_real_torch_dtype_steps_like_its_float64_values(dtype: Any, backend: str) -> None:
    torch = pytest.importorskip("torch")
    env, ref = torch_env(), torch_env()
    td, td_ref = env.reset(), ref.reset()
    for k in range(8):
        a = torch_in_dtype(values(np.dtype(np.float64), (B, N, 1), k), dtype)
        out, want = torch_step(env, td, a), torch_step(ref, td_ref, a.to(torch.float64))
        for key in want.keys(include_nested=True, leaves_only=True):
            if key == ("agents", "action"):  # the inputs: the same values, in their own dtypes
                assert torch.equal(out.get(key).to(torch.float64), want.get(key))
            else:
                assert torch.equal(out.get(key), want.get(key)), key
        td, td_ref = env.step_mdp(out), ref.step_mdp(want)
        if bool(want["done"].any()):
            td, td_ref = env.reset(td), ref.reset(td_ref)


@pytest.mark.parametrize("dtype", TORCH_REFUSED, ids=str)
def test_bool_and_complex_torch_actions_are_refused(dtype: Any) -> None:
    torch = pytest.importorskip("torch")
    env = torch_env()
    td = env.reset()
    with pytest.raises(InvalidActionError) as info:
        torch_step(env, td, torch.zeros((B, N, 1), dtype=dtype))
    msg = str(info.value)
    assert msg.startswith("('agents', 'action'): ") and "must be real numbers" in msg and "\n" not in msg
    assert env.engine.core.t.tolist() == [0.0] * B


def test_torchrl_input_errors_are_one_line_and_typed() -> None:
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from tensordict import TensorDict

    env = torch_env()
    td = env.reset()
    cases: list[tuple[Callable[[], Any], type[BaseException], tuple[str, ...]]] = [
        (lambda: env.step(TensorDict({}, batch_size=[B])), InvalidActionError,
         ("('agents', 'action'):", "missing")),
        (lambda: torch_step(env, td, torch.zeros((B, N, 1), device="meta")), InvalidActionError,
         ("('agents', 'action'):", "meta")),
        (lambda: env.reset(TensorDict({"_reset": torch.ones(B, 1)}, batch_size=[B])), InvalidParameterError,
         ("_reset:", "bool", "float32")),
        (lambda: env.reset(TensorDict({"agents": TensorDict({"_reset": torch.ones(B, N, 1)},
                                                            batch_size=[B, N])}, batch_size=[B])),
         InvalidParameterError, ("('agents', '_reset'):", "bool")),
        (lambda: torch_env(device="meta"), InvalidParameterError, ("device:", "'cpu'")),
    ]
    if not torch.cuda.is_available():
        cases.append((lambda: torch_env(device="cuda"), InvalidParameterError, ("device:", "cuda", "'cpu'")))
    for fn, exc, words in cases:
        with pytest.raises(exc) as info:
            fn()
        msg = str(info.value)
        assert "\n" not in msg, msg
        for w in words:
            assert w in msg, (w, msg)
    assert env.engine.core.t.tolist() == [0.0] * B  # nothing stepped
    mask = TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[B])
    env.reset(mask)  # the control case: a bool mask resets the masked rows
