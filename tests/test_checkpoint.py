"""Checkpoints are checksummed when written and verified when loaded; ``--resume`` skips a
damaged newest checkpoint (one warning line) for the newest intact one, and fails with one line
only when none is intact. Our own state is JSON / ``.npz``, never a pickle.

Each damage is made here on a copy of one real two-checkpoint run: a truncated ``model.zip``, a
flipped byte, garbage state files (with and without a matching checksum), a bad ``meta.json``.
"""

from __future__ import annotations

import hashlib
import json
import random
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from training import checkpoint as ck
from training.train import main

ROLLOUT = 16 * 2 * 3  # n_steps * num_envs * agents
FAST = ["--scenario", "paper-a", "--set", "alpha=None", "--set", "beta=None", "--set", "x0=None",
        "--dt", "0.05", "--max-cycles", "20", "--num-envs", "2", "--n-steps", "16", "--net-arch", "8",
        "--n-epochs", "1", "--no-progress-bar", "--no-tensorboard", "--eval-every", "-1", "--no-report",
        "--threads", "1"]
OLD, NEW = f"ckpt_{ROLLOUT:012d}", f"ckpt_{2 * ROLLOUT:012d}"


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "run"
    assert main([*FAST, "--out", str(out), "--timesteps", str(2 * ROLLOUT), "--checkpoint-every",
                 str(ROLLOUT), "--keep-checkpoints", "2"]) == 0
    assert [p.name for p in ck.list_checkpoints(out)] == [OLD, NEW]
    return out


def copy(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return dst


def test_checkpoint_files_are_json_npz_and_sb3_zips_with_checksums(run: Path) -> None:
    ckpt = ck.checkpoint_root(run) / NEW
    names = sorted(p.name for p in ckpt.iterdir())
    assert names == sorted([ck.MODEL_FILE, ck.VECNORM_FILE, ck.RNG_FILE, ck.ARGS_FILE, ck.META_FILE])
    assert not list(run.rglob("*.pkl"))  # no pickle of ours anywhere in the run
    meta = json.loads((ckpt / ck.META_FILE).read_text())
    assert meta["format"] == 2 and meta["timesteps"] == 2 * ROLLOUT
    for name, digest in meta["sha256"].items():  # independent sha256 of each file
        assert hashlib.sha256((ckpt / name).read_bytes()).hexdigest() == digest
    assert set(meta["sha256"]) == set(names) - {ck.META_FILE}
    rng = json.loads((ckpt / ck.RNG_FILE).read_text())
    assert set(rng) == {"python", "numpy", "torch"} and len(rng["numpy"]["keys"]) == 624
    with np.load(ckpt / ck.VECNORM_FILE, allow_pickle=False) as z:
        assert set(z.files) == set(ck.VECNORM_KEYS) and float(z["obs_count"]) > 0
    assert ck.verify(ckpt)["timesteps"] == 2 * ROLLOUT


def test_rng_state_roundtrips_through_json() -> None:
    import torch

    state = json.loads(json.dumps(ck.rng_state()))
    a = (random.random(), np.random.rand(), torch.rand(1).item())  # noqa: NPY002
    ck.set_rng_state(state)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == a  # noqa: NPY002
    with pytest.raises(ck.CheckpointError, match=r"rng\.json"):
        ck.set_rng_state({"python": {"state": [1, 2]}, "numpy": {}, "torch": []})


def test_vec_normalize_statistics_roundtrip_into_a_fresh_wrapper(run: Path, tmp_path: Path) -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    def fresh() -> VecNormalize:
        return VecNormalize(SharedPolicyVecEnv(num_envs=2, scenario="paper-a", dt=0.05, max_cycles=20))

    a = fresh()
    a.obs_rms.mean = np.arange(a.obs_rms.mean.size, dtype=np.float64)
    a.obs_rms.var, a.obs_rms.count = a.obs_rms.mean + 1.0, 17.0
    a.ret_rms.mean, a.ret_rms.var, a.ret_rms.count = np.float64(0.5), np.float64(2.0), 9.0
    ck.save_vec_normalize(a, tmp_path / "vn.npz")
    b = fresh()
    ck.load_vec_normalize(b, tmp_path / "vn.npz")
    np.testing.assert_array_equal(b.obs_rms.mean, a.obs_rms.mean)
    np.testing.assert_array_equal(b.obs_rms.var, a.obs_rms.var)
    got = (b.obs_rms.count, float(b.ret_rms.mean), float(b.ret_rms.var), b.ret_rms.count)
    assert got == (17.0, 0.5, 2.0, 9.0)
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(ck.CheckpointError, match="vecnormalize"):
        ck.load_vec_normalize(b, tmp_path / "bad.npz")


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x40
    path.write_bytes(bytes(data))


def _garbage_with_checksum(ckpt: Path) -> None:
    """Garbage state files whose checksums are updated to match: the content check catches them."""
    (ckpt / ck.RNG_FILE).write_text('{"python": 1}')
    (ckpt / ck.VECNORM_FILE).write_bytes(b"\x00" * 64)
    meta = json.loads((ckpt / ck.META_FILE).read_text())
    for name in (ck.RNG_FILE, ck.VECNORM_FILE):
        meta["sha256"][name] = hashlib.sha256((ckpt / name).read_bytes()).hexdigest()
    (ckpt / ck.META_FILE).write_text(json.dumps(meta))


DAMAGE: dict[str, Callable[[Path], None]] = {
    "truncated model.zip": lambda c: _truncate(c / ck.MODEL_FILE),
    "flipped byte in model.zip": lambda c: _flip(c / ck.MODEL_FILE),
    "garbage rng.json": lambda c: (c / ck.RNG_FILE).write_text("not json at all"),
    "garbage vecnormalize.npz": lambda c: (c / ck.VECNORM_FILE).write_bytes(b"PK\x03\x04garbage"),
    "garbage state, checksums updated": _garbage_with_checksum,
    "meta.json not JSON": lambda c: (c / ck.META_FILE).write_text("{"),
    "meta.json nested 100000 deep": lambda c: (c / ck.META_FILE).write_text("[" * 100_000 + "]" * 100_000),
    "meta.json without checksums": lambda c: (c / ck.META_FILE).write_text(
        json.dumps({"format": 2, "timesteps": 2 * ROLLOUT})),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_resume_skips_a_damaged_newest_checkpoint(damage: str, run: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = copy(run, tmp_path)
    DAMAGE[damage](ck.checkpoint_root(out) / NEW)
    assert main(["--resume", str(out), "--timesteps", str(2 * ROLLOUT)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    warnings = [line for line in err if "warning" in line]
    assert len(warnings) == 1 and NEW in warnings[0] and warnings[0].startswith("consensus-train: warning:")
    summary = json.loads((out / "train.json").read_text())
    assert summary["resumed_from"] == OLD and summary["timesteps"] == 2 * ROLLOUT
    assert ck.verify(ck.checkpoint_root(out) / NEW)["timesteps"] == 2 * ROLLOUT  # rewritten, intact


def test_resume_fails_with_one_line_when_no_checkpoint_is_intact(run: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = copy(run, tmp_path)
    for name in (OLD, NEW):
        _flip(ck.checkpoint_root(out) / name / ck.MODEL_FILE)
    assert main(["--resume", str(out), "--timesteps", str(3 * ROLLOUT)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and sum("warning" in line for line in err) == 2
    assert err[-1].startswith("consensus-train: error: --resume: no intact checkpoint")
    assert "Traceback" not in "".join(err)


def test_a_pickled_rng_file_is_never_loaded(run: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A checkpoint of the pickle era (format 1, rng.pkl): refused, not unpickled."""
    out = copy(run, tmp_path)
    ckpt = ck.checkpoint_root(out) / NEW
    marker = tmp_path / "executed"
    import pickle

    class Payload:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (Path(marker).touch, ())  # type: ignore[return-value]

    (ckpt / "rng.pkl").write_bytes(pickle.dumps(Payload()))
    meta = json.loads((ckpt / ck.META_FILE).read_text())
    meta["format"] = 1
    (ckpt / ck.META_FILE).write_text(json.dumps(meta))
    assert main(["--resume", str(out), "--timesteps", str(2 * ROLLOUT)]) == 0
    assert "format 1" in capsys.readouterr().err
    assert not marker.exists()
