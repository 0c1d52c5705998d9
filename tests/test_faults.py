"""Faults in training and evaluation: SIGKILL, kills in the middle of a write, full disks.

* ``consensus-train`` killed with SIGKILL at random points, then ``--resume``: every visible
  checkpoint is complete and loadable, the loss (timesteps done at the kill minus those of the
  newest complete checkpoint) is at most one checkpoint interval, and the resumed run reaches
  exactly the requested total.
* Killed *during* a write (the writer is made to stall half-way, in a subprocess driver): of a
  checkpoint's model file, of its ``meta.json``, of the report: no truncated checkpoint or
  report is ever visible; the leftovers are swept by the next run.
* ``consensus-eval`` killed during its ``--json`` write: the file is the old complete one or
  absent.
* A full disk (``RLIMIT_FSIZE`` in a subprocess: a real kernel-level write failure) or an
  unwritable ``--out`` / ``--json``: a one-line error before any training or evaluation. A disk
  that fills up *during* training (``ENOSPC`` injected into the checkpoint writer): a one-line
  error, the complete checkpoints kept, resumable.

The measured resume losses are written as JSON to ``$FAULT_REPORT`` when it is set.
"""

from __future__ import annotations

import errno
import json
import os
import random
import resource
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("stable_baselines3")

from training import checkpoint as ck

ROOT = Path(__file__).resolve().parents[1]
N_AGENTS = 3
N_ENVS, N_STEPS = 4, 32
ROLLOUT = N_STEPS * N_ENVS * N_AGENTS  # 384 timesteps per PPO rollout
FAST = [
    "--scenario",
    "paper-a",
    "--set",
    "alpha=None",
    "--set",
    "beta=None",
    "--set",
    "x0=None",
    "--dt",
    "0.05",
    "--max-cycles",
    "40",
    "--num-envs",
    str(N_ENVS),
    "--n-steps",
    str(N_STEPS),
    "--net-arch",
    "8",
    "--n-epochs",
    "1",
    "--no-progress-bar",
    "--no-tensorboard",
    "--eval-every",
    "-1",
    "--threads",
    "1",
]
LOSSES: list[dict[str, Any]] = []

# The subprocess driver: consensus-train / consensus-eval with fault hooks chosen by environment
# variables. FAULT_PROGRESS prints "T <timesteps>" after every update (the work a checkpoint
# would keep); FAULT_STALL=model|meta|report|eval makes the FAULT_AT-th such write stop half-way
# (after printing "STALL <path>") and sleep until killed (report|eval: the write of the temporary
# file whose name contains FAULT_MATCH).
DRIVER = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path

    stall = os.environ.get("FAULT_STALL", "")
    at = int(os.environ.get("FAULT_AT", "1"))
    calls = {"n": 0}

    def hang(path):
        print(f"STALL {path}", flush=True)
        while True:
            time.sleep(1)

    def due():
        calls["n"] += 1
        return calls["n"] == at

    if stall == "model":
        from stable_baselines3.common.base_class import BaseAlgorithm
        orig_save = BaseAlgorithm.save
        def save(self, path, *a, **k):
            orig_save(self, path, *a, **k)
            if "checkpoints" in str(path) and due():
                data = Path(path).read_bytes()
                Path(path).write_bytes(data[: len(data) // 2])  # half written
                hang(path)
        BaseAlgorithm.save = save
    elif stall == "meta":
        from training import checkpoint
        orig_json = checkpoint.write_json
        def write_json(path, obj):
            if Path(path).name == "meta.json" and due():
                with open(Path(path).parent / ".meta.json.partial.tmp", "w") as f:
                    f.write('{"format": 1, "times')
                hang(path)
            orig_json(path, obj)
        checkpoint.write_json = write_json
    elif stall in ("report", "eval"):
        import training.files as files
        real_os = files.os
        match = os.environ["FAULT_MATCH"]  # part of the name of the temporary file to stall
        class SlowFile:
            def __init__(self, f, name):
                self.f, self.name = f, name
            def write(self, text):
                self.f.write(text[: len(text) // 2])
                self.f.flush()
                hang(self.name)
            def __getattr__(self, k):
                return getattr(self.f, k)
            def __enter__(self):
                return self
            def __exit__(self, *exc):
                return self.f.__exit__(*exc)
        class SlowOS:
            def __getattr__(self, k):
                return getattr(real_os, k)
            def fdopen(self, fd, *a, **k):
                f = real_os.fdopen(fd, *a, **k)
                name = real_os.readlink(f"/proc/self/fd/{fd}")
                return SlowFile(f, name) if match in real_os.path.basename(name) and due() else f
        files.os = SlowOS()

    if os.environ.get("FAULT_PROGRESS"):
        import training.train as tr
        from stable_baselines3.common.callbacks import BaseCallback, CallbackList
        orig_callbacks = tr._callbacks
        class Progress(BaseCallback):
            def _on_rollout_start(self):
                print(f"T {self.model.num_timesteps}", flush=True)
            def _on_step(self):
                return True
        # Progress first: "T x" means the update reaching x is done, before its checkpoint is written
        tr._callbacks = lambda args, state: CallbackList([Progress(), orig_callbacks(args, state)])

    if sys.argv[1] == "train":
        from training.train import main
    else:
        from training.evaluation.evaluate import main
    sys.exit(main(sys.argv[2:]))
""")


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("driver") / "fault_driver.py"
    path.write_text(DRIVER, encoding="utf-8")
    return path


@pytest.fixture(scope="module", autouse=True)
def report_losses() -> Any:
    yield
    target = os.environ.get("FAULT_REPORT")
    if target and LOSSES:
        Path(target).write_text(json.dumps(LOSSES, indent=2), encoding="utf-8")


def spawn(driver: Path, tool: str, argv: list[str], **env: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, str(driver), tool, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), **env},
    )


def wait_for_line(proc: subprocess.Popen[str], prefix: str, timeout: float = 120.0) -> list[str]:
    """Read the child's stdout until a line starting with ``prefix``; returns every line read."""
    assert proc.stdout is not None
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            err = proc.stderr.read() if proc.stderr else ""
            raise AssertionError(f"child exited (rc {proc.wait()}) before {prefix!r}: {err[-2000:]}")
        lines.append(line.rstrip("\n"))
        if line.startswith(prefix):
            return lines
    raise AssertionError(f"no {prefix!r} line within {timeout} s")


def kill(proc: subprocess.Popen[str]) -> list[str]:
    """SIGKILL the child; returns the stdout lines it printed that were not read yet."""
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    rest = proc.stdout.read().splitlines() if proc.stdout is not None else []
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()
    return rest


def whole_zip(path: Path) -> bool:
    """A complete SB3 model archive: SB3's members present, all passing their CRC check. (A
    truncated model.zip can still *look* like a zip: it ends inside the stored policy.pth, itself
    a zip archive with its own end record.)"""
    try:
        with zipfile.ZipFile(path) as z:
            return {"data", "policy.pth"} <= set(z.namelist()) and z.testzip() is None
    except (zipfile.BadZipFile, OSError, EOFError):
        return False


def assert_checkpoints_complete(out: Path) -> list[int]:
    """Every visible checkpoint is complete: meta matches its name, model.zip is a whole zip that
    SB3 loads with that many timesteps, the VecNormalize statistics load. Returns the timesteps."""
    from stable_baselines3 import PPO

    done = []
    for p in ck.list_checkpoints(out):
        meta = ck.read_meta(p)
        assert meta is not None
        assert whole_zip(p / ck.MODEL_FILE)
        assert PPO.load(p / ck.MODEL_FILE, device="cpu").num_timesteps == meta["timesteps"]
        assert (p / ck.VECNORM_FILE).stat().st_size > 0 and (p / ck.RNG_FILE).stat().st_size > 0
        done.append(int(meta["timesteps"]))
    # what is not complete is invisible: only ckpt_* directories with a matching meta.json count
    for p in ck.checkpoint_root(out).glob("ckpt_*"):
        assert (ck.read_meta(p) is None) == (int(p.name[5:]) not in done)
    return done


def finish(out: Path, target: int, *extra: str) -> dict[str, Any]:
    """Resume in-process to ``target`` timesteps; returns train.json."""
    from training.train import main

    assert main(["--resume", str(out), "--timesteps", str(target), *extra]) == 0
    summary = json.loads((out / "train.json").read_text())
    assert summary["timesteps"] == target  # counted correctly across every interruption
    assert not list(ck.checkpoint_root(out).glob(".tmp-*"))  # leftovers swept
    return dict(summary)


# ============================================================================ SIGKILL + resume
def test_sigkill_at_random_points_then_resume(driver: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    interval = 2 * ROLLOUT  # --checkpoint-every: a checkpoint every second rollout
    total = 400 * ROLLOUT  # more than the test ever runs: the kills decide where it stops
    rng = random.Random(int(os.environ.get("FAULT_SEED", "7")))
    argv = [
        *FAST,
        "--out",
        str(out),
        "--timesteps",
        str(total),
        "--checkpoint-every",
        str(interval),
        "--keep-checkpoints",
        "2",
        "--no-report",
    ]
    reached = 0
    for k in range(int(os.environ.get("FAULT_KILLS", "2"))):
        proc = spawn(driver, "train", argv if k == 0 else ["--resume", str(out)], FAULT_PROGRESS="1")
        start = max(assert_checkpoints_complete(out), default=0)
        lines = wait_for_line(proc, "T ")  # training has started (or resumed) ...
        assert int(lines[-1].split()[1]) == start  # ... at the newest complete checkpoint
        # a random point of the run: after a random number of updates, plus a random time
        goal = start + rng.randint(1, 5) * ROLLOUT
        while int(lines[-1].split()[1]) < goal:
            lines += wait_for_line(proc, "T ")
        time.sleep(rng.uniform(0.0, 0.5))
        lines += kill(proc)
        # the timesteps of the child's last completed update
        done_at_kill = max(int(v.split()[1]) for v in lines if v.startswith("T "))
        reached = max(reached, done_at_kill)
        kept = assert_checkpoints_complete(out)
        newest = max(kept, default=0)
        loss = done_at_kill - newest
        LOSSES.append(
            {
                "kill": k,
                "done_at_kill": done_at_kill,
                "newest_checkpoint": newest,
                "loss_timesteps": loss,
                "interval_timesteps": interval,
            }
        )
        assert 0 <= loss <= interval, LOSSES[-1]
    target = (reached // ROLLOUT + 2) * ROLLOUT
    kept = assert_checkpoints_complete(out)  # empty if every kill came before the first checkpoint
    summary = finish(out, target, "--report", "--report-seeds", "2")
    assert summary["resumed_from"] == (f"ckpt_{max(kept):012d}" if kept else None)
    report = json.loads((out / "report.json").read_text())  # complete, valid JSON
    assert report and (out / "report.md").read_text().strip()


# ============================================================================ killed mid-write
@pytest.mark.parametrize("where", ["model", "meta"])
def test_sigkill_during_a_checkpoint_write(driver: Path, tmp_path: Path, where: str) -> None:
    """The 2nd checkpoint's model.zip (or meta.json, its last file) stops half-written; SIGKILL.
    Only the 1st checkpoint is visible, complete; the half-written one is invisible."""
    out = tmp_path / "run"
    argv = [
        *FAST,
        "--out",
        str(out),
        "--timesteps",
        str(50 * ROLLOUT),
        "--checkpoint-every",
        str(ROLLOUT),
        "--no-report",
    ]
    proc = spawn(driver, "train", argv, FAULT_STALL=where, FAULT_AT="2")
    stalled = wait_for_line(proc, "STALL ")[-1].split(" ", 1)[1]
    kill(proc)
    assert ".tmp-" in stalled  # it was writing into the temporary directory ...
    partial = Path(stalled)
    assert partial.parent.is_dir() and partial.parent.name.startswith(".tmp-")
    if where == "model":
        assert not whole_zip(partial)  # ... and that file is truncated
    assert assert_checkpoints_complete(out) == [ROLLOUT]  # ... but nothing truncated is visible
    if where == "model":  # resume: from the complete one, the leftover swept
        summary = finish(out, 3 * ROLLOUT)
        assert summary["resumed_from"] == f"ckpt_{ROLLOUT:012d}"


def test_sigkill_during_the_report_write(driver: Path, tmp_path: Path) -> None:
    """report.json stops half-written; SIGKILL: no report.json or report.md exists (not a
    truncated one); ``python -m training.evaluation.report OUT`` then writes both, complete."""
    out = tmp_path / "run"
    argv = [*FAST, "--out", str(out), "--timesteps", str(ROLLOUT), "--report-seeds", "2"]
    proc = spawn(driver, "train", argv, FAULT_STALL="report", FAULT_MATCH=".report.json.")
    wait_for_line(proc, "STALL ")
    kill(proc)
    assert not (out / "report.json").exists() and not (out / "report.md").exists()
    assert [p.name for p in out.glob(".report.json.*.tmp")]  # the half-written temporary
    json.loads((out / "train.json").read_text())  # written (atomically) before the report
    from training.evaluation.report import __main__ as report

    assert report.main([str(out)]) == 0
    assert json.loads((out / "report.json").read_text()) and (out / "report.md").read_text().strip()


@pytest.mark.parametrize("existing", [False, True])
def test_sigkill_during_consensus_eval_output(driver: Path, tmp_path: Path, existing: bool) -> None:
    """The --json output is the old complete file or absent, never truncated."""
    target = tmp_path / "out" / "results.json"
    if existing:
        target.parent.mkdir()
        target.write_text('{"old": "complete"}', encoding="utf-8")
    proc = spawn(
        driver,
        "eval",
        [
            "--scenario",
            "paper-a",
            "--policy",
            "zero",
            "--horizon",
            "0.5",
            "--no-progress",
            "--json",
            str(target),
        ],
        FAULT_STALL="eval",
        FAULT_MATCH=".results.json.",
    )
    wait_for_line(proc, "STALL ")
    kill(proc)
    if existing:
        assert json.loads(target.read_text()) == {"old": "complete"}
    else:
        assert not target.exists()
    assert [p.name for p in target.parent.iterdir()] in (["results.json"], []) or all(
        p.name.startswith(".") for p in target.parent.iterdir() if p.name != "results.json"
    )


# ============================================================================ full disk, unwritable
def _fsize_limit(limit: int) -> Any:
    def apply() -> None:  # in the child, before exec: a kernel limit on file sizes (EFBIG)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def test_full_disk_fails_before_training(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "training.train", *FAST, "--out", str(out), "--timesteps", str(ROLLOUT)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        preexec_fn=_fsize_limit(64 * 1024),
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("consensus-train: error: --out: cannot write in") and "File too large" in line
    assert "Traceback" not in proc.stderr
    assert not (out / "checkpoints").exists() and not (out / "args.json").exists()  # nothing started
    assert not list(out.glob(".probe-*"))  # the probe was removed


def test_full_disk_fails_before_evaluation(tmp_path: Path) -> None:
    target = tmp_path / "res" / "out.json"
    code = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        "resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0)); from training.evaluation.evaluate import main; "
        f"sys.exit(main(['--policy', 'zero', '--horizon', '1', '--no-progress', '--json', {str(target)!r}]))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("consensus-eval: error: --json: cannot write in") and "File too large" in line
    assert proc.stdout == ""  # no table: nothing was evaluated
    assert not target.exists()


@pytest.mark.parametrize("bad", ["/proc/consensus-env-test/run", "FILE/run"])
def test_unwritable_out_fails_before_training(
    bad: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from training import train

    if bad.startswith("FILE"):
        (tmp_path / "FILE").write_text("a file, not a folder")
        bad = str(tmp_path / bad)
    monkeypatch.setattr(train, "make_vec_env", lambda *a: pytest.fail("training started"))
    assert train.main([*FAST, "--out", bad, "--timesteps", str(ROLLOUT)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("consensus-train: error: --out: cannot write in") and len(err.splitlines()) == 1


@pytest.mark.parametrize("flag", ["--json", "--csv", "--plot"])
def test_unwritable_eval_output_fails_before_evaluation(
    flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from training.evaluation import evaluate

    (tmp_path / "FILE").write_text("a file, not a folder")
    monkeypatch.setattr(evaluate, "evaluate", lambda *a, **k: pytest.fail("evaluation started"))
    assert evaluate.main(["--no-progress", flag, str(tmp_path / "FILE" / "x" / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"consensus-eval: error: {flag}: cannot write in") and len(err.splitlines()) == 1


def test_disk_full_during_eval_write_leaves_the_old_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """ENOSPC in the middle of writing --json (after the preflight): one-line error, exit 2, the
    previous file intact, no temporary left."""
    from training import files
    from training.evaluation import evaluate

    target = tmp_path / "r.json"
    target.write_text('{"old": 1}')
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, f: Any) -> None:
            self.f = f

        def write(self, text: str) -> int:
            self.f.write(text[:10])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self) -> Full:
            return self

        def __exit__(self, *exc: Any) -> None:
            self.f.close()

    monkeypatch.setattr(evaluate, "check_writable", lambda *a, **k: None)
    monkeypatch.setattr(files.os, "fdopen", lambda fd, *a, **k: Full(real_fdopen(fd, *a, **k)))
    assert (
        evaluate.main(["--policy", "zero", "--horizon", "0.5", "--no-progress", "--json", str(target)]) == 2
    )
    monkeypatch.undo()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0]
    assert json.loads(target.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_disk_full_during_training_is_clean_and_resumable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """ENOSPC while writing the 3rd checkpoint: exit 2 with one line, the two complete
    checkpoints kept, no temporary directory left, and --resume continues from the 2nd."""
    from stable_baselines3.common.base_class import BaseAlgorithm

    from training import train

    out = tmp_path / "run"
    real_save = BaseAlgorithm.save
    calls = {"n": 0}

    def save(self: Any, path: Any, *a: Any, **k: Any) -> None:
        if "checkpoints" in str(path):
            calls["n"] += 1
            if calls["n"] == 3:
                Path(path).write_bytes(b"PK\x03\x04 half")
                raise OSError(errno.ENOSPC, "No space left on device")
        real_save(self, path, *a, **k)

    monkeypatch.setattr(BaseAlgorithm, "save", save)
    argv = [
        *FAST,
        "--out",
        str(out),
        "--timesteps",
        str(10 * ROLLOUT),
        "--checkpoint-every",
        str(ROLLOUT),
        "--keep-checkpoints",
        "5",
        "--no-report",
    ]
    assert train.main(argv) == 2
    monkeypatch.undo()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and "--resume" in err[0]
    assert assert_checkpoints_complete(out) == [ROLLOUT, 2 * ROLLOUT]
    assert not list(ck.checkpoint_root(out).glob(".tmp-*"))  # the failed write cleaned up after itself
    assert not (out / "train.json").exists()
    summary = finish(out, 4 * ROLLOUT)
    assert summary["resumed_from"] == f"ckpt_{2 * ROLLOUT:012d}"
