"""The one file writer (:mod:`training.files`): atomic for files, written through for streams,
never replacing what is not a regular file, checked before a run; Ctrl-C leaves nothing half-written.

Streams are made here (a FIFO, a pipe behind a ``/proc/self/fd`` link, a Unix socket): never a
real device node.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from training import files
from training.files import OutputPathError, check_writable, save_with, write_json, write_text

ROOT = Path(__file__).resolve().parents[1]


def names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_regular_file_is_replaced_atomically_with_the_usual_mode(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "out.json"
    write_json(target, {"b": 1, "a": [1, 2]})
    assert json.loads(target.read_text()) == {"a": [1, 2], "b": 1}
    write_text(target, "second")
    assert target.read_text() == "second"
    assert names(target.parent) == ["out.json"]  # no temporary left
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask


def test_a_symlink_to_a_file_stays_a_link_and_its_target_is_written(tmp_path: Path) -> None:
    real = tmp_path / "real.json"
    real.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_text(link, "new")
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert real.read_text() == "new"
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "created.json")
    write_text(dangling, "made")
    assert dangling.is_symlink() and (tmp_path / "created.json").read_text() == "made"
    assert names(tmp_path) == ["created.json", "dangling.json", "link.json", "real.json"]


def test_a_named_pipe_is_refused_up_front_in_one_line(tmp_path: Path) -> None:
    """A FIFO blocks its writer until a reader opens it: as an output it is refused before any work
    (never opened, so a reader of it is not disturbed), naming the path."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for call in (lambda: check_writable(fifo, "--json"), lambda: write_text(fifo, "x", what="--json")):
        with pytest.raises(OutputPathError) as info:
            call()
        (line,) = str(info.value).splitlines()
        assert line.startswith("--json: ") and str(fifo) in line and "FIFO" in line
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and names(tmp_path) == ["pipe"]


@pytest.mark.parametrize("flag", ["--json", "--csv"])
def test_consensus_eval_to_a_named_pipe_without_reader_exits_2_at_once(flag: str, tmp_path: Path) -> None:
    """The case that hung: --json/--csv to a FIFO nobody reads. Refused before the evaluation, exit 2,
    one line (a subprocess with a timeout: a hang fails the test instead of blocking it)."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    proc = subprocess.run([sys.executable, "-m", "training.evaluation.evaluate", "--scenario", "paper-a",
                           "--policy", "zero", "--horizon", "0.1", "--no-progress", flag, str(fifo)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2 and proc.stdout == ""
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"consensus-eval: error: {flag}: ") and "FIFO" in line


def test_a_link_to_an_open_file_descriptor_writes_to_that_descriptor(tmp_path: Path) -> None:
    """What ``--json /dev/stdout`` is: a symlink to ``/proc/self/fd/1``, whatever fd 1 is."""
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("no /proc/self/fd")
    r, w = os.pipe()
    try:
        link = tmp_path / "stdout"
        link.symlink_to(f"/proc/self/fd/{w}")
        assert files.output_kind(link)[0] == "through"
        write_text(link, "to the descriptor")
        os.close(w)
        w = -1
        assert os.read(r, 100) == b"to the descriptor"
        assert link.is_symlink()
    finally:
        os.close(r)
        if w >= 0:
            os.close(w)
    assert files.output_kind("/dev/stdout")[0] == "through"


def test_a_directory_or_a_socket_is_refused_with_one_line(tmp_path: Path) -> None:
    with pytest.raises(OutputPathError, match="is a directory") as info:
        write_text(tmp_path, "x", what="--json")
    assert str(info.value).startswith("--json: ") and "\n" not in str(info.value)
    with pytest.raises(OutputPathError, match="is a directory"):
        check_writable(tmp_path, "--json")
    sock_path = tmp_path / "s.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.bind(str(sock_path))
        with pytest.raises(OutputPathError, match="is a socket"):
            write_text(sock_path, "x")
    assert stat.S_ISSOCK(os.lstat(sock_path).st_mode)
    with pytest.raises(OutputPathError, match="is not a folder"):
        check_writable(sock_path, "--plot", directory=True)


def test_ctrl_c_during_a_write_finishes_it_then_interrupts(tmp_path: Path) -> None:
    target = tmp_path / "fig.png"

    def save(path: Path) -> None:
        os.kill(os.getpid(), signal.SIGINT)  # held back until the file is in place
        path.write_bytes(b"complete")

    old = signal.signal(signal.SIGINT, signal.default_int_handler)  # as from a terminal, even under nohup
    try:
        with pytest.raises(KeyboardInterrupt):
            save_with(target, save)
    finally:
        signal.signal(signal.SIGINT, old)
    assert target.read_bytes() == b"complete" and names(tmp_path) == ["fig.png"]


def test_a_failed_save_leaves_no_temporary_file(tmp_path: Path) -> None:
    def save(path: Path) -> None:
        path.write_bytes(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        save_with(tmp_path / "fig.png", save)
    assert names(tmp_path) == []


# ---------------------------------------------------------------------------- through the CLIs
def test_consensus_eval_json_to_dev_stdout_writes_into_the_pipe() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "training.evaluation.evaluate", "--scenario", "paper-a", "--policy", "zero",
         "--horizon", "0.1", "--no-progress", "--json", "/dev/stdout"],
        capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    table, _, doc = proc.stdout.partition("{")  # the table first (flushed), then the JSON
    assert "paper-a" in table
    assert json.loads("{" + doc)["results"][0]["policy"] == "zero"


def test_consensus_eval_json_directory_fails_before_evaluating(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    from training.evaluation import evaluate

    monkeypatch.setattr(evaluate, "evaluate", lambda *a, **k: pytest.fail("evaluation started"))
    assert evaluate.main(["--no-progress", "--json", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("consensus-eval: error: --json:") and "directory" in err[0]


def test_interrupted_plot_exits_130_and_leaves_no_hidden_files(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from training.evaluation import evaluate

    real = Figure.savefig
    calls = {"n": 0}

    def savefig(self: Any, fname: Any, *a: Any, **k: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 2:  # Ctrl-C while the second figure is written
            Path(fname).write_bytes(b"")
            raise KeyboardInterrupt
        real(self, fname, *a, **k)

    monkeypatch.setattr(Figure, "savefig", savefig)
    figs = tmp_path / "figs"
    rc = evaluate.main(["--scenario", "paper-d", "--policy", "zero", "adaptive", "--horizon", "0.2",
                        "--no-progress", "--plot", str(figs)])
    assert rc == 130
    assert capsys.readouterr().err.strip() == "consensus-eval: interrupted"
    assert names(figs) == ["figure1_zero.png"]  # complete figures only; no hidden temporary file
