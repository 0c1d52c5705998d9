"""``consensus-benchmark`` at its edges: damaged results files, arguments checked before any work, runs
claimed by one process at a time, the invocation record written when a run starts, the report's default
page, one help per subcommand."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from training import benchmark

ROOT = Path(__file__).resolve().parents[1]
TASK = "Paper3-v1"
SHIPPED = ROOT / "results" / "runs" / TASK


def one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert err.startswith("consensus-benchmark: error: "), err
    return err


@pytest.fixture
def results(tmp_path: Path) -> Path:
    """A results folder holding the shipped Paper3-v1 baselines and two of its learned runs."""
    if not (SHIPPED / "baselines.json").is_file():
        pytest.fail("the shipped Paper3-v1 results are missing")
    out = tmp_path / "results"
    task = out / "runs" / TASK
    task.mkdir(parents=True)
    shutil.copy(SHIPPED / "baselines.json", task / "baselines.json")
    for seed in (0, 1):
        src = SHIPPED / "sample-efficiency-v1" / "native-ppo" / f"seed{seed}"
        shutil.copytree(src, task / "sample-efficiency-v1" / "native-ppo" / f"seed{seed}")
    return out


def report(results: Path) -> int:
    return benchmark.main(["report", "--results", str(results), "--reps", "50"])


# ---------------------------------------------------------------------------- damaged files (item 10)
@pytest.mark.parametrize("damage", ["truncated", "not utf-8", "a list", "no algo", "deeply nested"])
def test_report_skips_a_damaged_run_naming_it(damage: str, results: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    bad = results / "runs" / TASK / "sample-efficiency-v1" / "native-ppo" / "seed1" / "scores.json"
    text = bad.read_text(encoding="utf-8")
    payload = {
        "truncated": text[: len(text) // 2].encode(),
        "not utf-8": b"\xff\xfe" + text.encode(),
        "a list": b"[1, 2]",
        "no algo": json.dumps({k: v for k, v in json.loads(text).items() if k != "algo"}).encode(),
        "deeply nested": b"[" * 100_000 + b"]" * 100_000,
    }[damage]
    bad.write_bytes(payload)
    with pytest.warns(UserWarning, match=f"skipped {bad}"):
        assert report(results) == 0
    res = json.loads((results / "v1.json").read_text())
    assert res["aggregate"]["sample-efficiency-v1"]["native-ppo"]["runs"] == 1  # the intact run still counts
    assert [s.split(" (")[0] for s in res["skipped"]] == [str(bad)]  # and the JSON says which was skipped


@pytest.mark.parametrize("damage", [b'{"schema": ', b"\xff\xfe{}", b"[]"])
def test_report_and_run_refuse_damaged_baselines_in_one_line(damage: bytes, results: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    path = results / "runs" / TASK / "baselines.json"
    path.write_bytes(damage)
    assert report(results) == 2
    assert str(path) in one_line(capsys)


def test_run_scores_unreadable_baselines_again(results: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = results / "runs" / TASK / "baselines.json"
    path.write_bytes(b'{"schema": ')  # cut short by a killed run
    monkeypatch.setattr(benchmark, "run_episodes", lambda *a, **k: pytest.fail("recomputed"))
    with pytest.raises(pytest.fail.Exception, match="recomputed"):
        benchmark.score_baselines(benchmark.get_task(TASK), results, None, 32)


def test_report_reads_past_a_truncated_invocation_record(results: Path) -> None:
    log = results / "runs" / "invocations.jsonl"
    log.write_text('{"id": "a", "start": 1.0, "end": 5.0}\n{"id": "b", "start": 2.0, "e', encoding="utf-8")
    assert report(results) == 0
    assert json.loads((results / "v1.json").read_text())["compute"]["run_elapsed_s"] == 4.0


# ---------------------------------------------------------------------------- checked first (item 11)
@pytest.mark.parametrize("seeds", ["0-10000000000", "1_000", "1,,2", "\u0663", "3-1", "", "-1", "0-"])
def test_bad_seeds_are_refused_before_any_work(seeds: str, results: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(benchmark, "score_baselines", lambda *a, **k: pytest.fail("work started"))
    assert benchmark.main(["run", "--tasks", TASK, "--seeds", seeds, "--results", str(results)]) == 2
    assert "--seeds" in one_line(capsys)


def test_results_on_a_file_is_refused_before_any_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(benchmark, "score_baselines", lambda *a, **k: pytest.fail("work started"))
    target = tmp_path / "a-file"
    target.write_text("x")
    assert benchmark.main(["run", "--tasks", TASK, "--seeds", "0", "--results", str(target)]) == 2
    assert "--results" in one_line(capsys)


# ---------------------------------------------------------------------------- one process per run (item 12)
def test_a_run_is_claimed_by_one_live_process(tmp_path: Path) -> None:
    folder = tmp_path / "seed0"
    assert benchmark.claim(folder)
    assert not benchmark.claim(folder)  # held by a live process (this one)
    benchmark.release(folder)
    assert benchmark.claim(folder)


def test_a_claim_left_by_a_dead_process_is_taken_over(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    folder = tmp_path / "seed0"
    folder.mkdir()
    (folder / "claim").write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid, "time": 0}))
    assert benchmark.claim(folder)
    assert json.loads((folder / "claim").read_text())["pid"] == os.getpid()
    (folder / "claim").write_text("{")  # a claim cut short
    benchmark.release(folder)
    (folder / "claim").write_text("{")
    assert benchmark.claim(folder)


def test_a_claim_from_another_host_is_left_alone(tmp_path: Path) -> None:
    folder = tmp_path / "seed0"
    folder.mkdir()
    (folder / "claim").write_text(json.dumps({"host": "another-host", "pid": 1, "time": 0}))
    assert not benchmark.claim(folder)


def test_the_invocation_record_is_written_when_runs_start(results: Path, monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    log = results / "runs" / "invocations.jsonl"

    def killed(*args: object) -> object:
        records = [json.loads(line) for line in log.read_text().splitlines()]
        assert records[-1]["end"] is None and records[-1]["tasks"] == [TASK]  # on disk before any run
        raise KeyboardInterrupt

    monkeypatch.setattr(benchmark, "_execute", killed)
    rc = benchmark.main(["run", "--tasks", TASK, "--tracks", "sample-efficiency", "--seeds", "2",
                         "--results", str(results), "--no-progress"])
    assert rc == 130
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["end"] is None for r in records] == [True, False] and records[0]["id"] == records[1]["id"]


def test_a_second_run_skips_what_is_done(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert benchmark.main(["run", "--tasks", TASK, "--tracks", "sample-efficiency", "--seeds", "0-1",
                           "--results", str(results), "--no-progress"]) == 0
    assert "0 runs to do, 2 already done or shared" in capsys.readouterr().out


# ---------------------------------------------------------------------------- outputs and help (16, 17)
def test_report_writes_beside_results_unless_docs_is_given(results: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "docs").mkdir()
    assert report(results) == 0
    out = capsys.readouterr().out
    assert (results / "results.md").is_file() and not (tmp_path / "docs" / "results.md").exists()
    assert f"wrote {results / 'results.md'}" in out and f"wrote {results / 'v1.json'}" in out


@pytest.mark.parametrize(("command", "own", "foreign"), [
    ("run", "--seeds", "--reps"), ("report", "--reps", "--seeds"),
])
def test_each_subcommand_has_its_own_help(command: str, own: str, foreign: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        benchmark.main([command, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert own in out and foreign not in out
