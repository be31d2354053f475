"""Guarded runs: a finished run is not replaced by accident, two trainings do not share a folder, a killed run
resumes (stale lock, cut log line), and a resume with other settings is refused or applied and recorded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faultkit import remount_read_only, tree

from fuseseg.cli import main
from fuseseg.engine.checkpoint import load_checkpoint


def _train(config: Path, *args: str) -> list[str]:
    return ["train", "--config", str(config), "--set", "model.variant=sqseg", *args]


def _steps(run: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (run / "steps.jsonl").read_text().splitlines()]


def test_a_finished_run_is_not_replaced_without_overwrite(
    tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert main(_train(tiny_config, "--set", "train.steps=2")) == 0
    before = tree(run)
    capsys.readouterr()
    assert main(_train(tiny_config, "--set", "train.steps=2")) == 2
    err = capsys.readouterr().err
    assert f"{run} holds a run (last.pt, best.pt, config.yaml, steps.jsonl" in err
    assert "--resume" in err and "--overwrite" in err and err.count("\n") == 1
    assert tree(run) == before  # bit for bit: nothing replaced, nothing appended
    assert main(_train(tiny_config, "--set", "train.steps=2", "--overwrite")) == 0
    assert "--overwrite: deleted last.pt, best.pt" in capsys.readouterr().err
    assert _steps(run) == [1, 2] and load_checkpoint(run / "last.pt")["step"] == 2
    assert main(_train(tiny_config, "--resume", "--overwrite")) == 2  # contradictory


def test_second_training_is_locked_out_and_a_killed_run_resumes(
    tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    cmd = [sys.executable, "-m", "fuseseg", *_train(tiny_config, "--set", "train.steps=100000",
                                                   "--set", "train.checkpoint_every=1")]  # fmt: skip
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 120
        while not (run / "last.pt").is_file() and time.monotonic() < deadline and first.poll() is None:
            time.sleep(0.1)
        assert (run / "last.pt").is_file(), "no checkpoint appeared"
        # A second process on the same folder is refused, naming the owner.
        assert main(_train(tiny_config, "--resume")) == 2
        err = capsys.readouterr().err
        assert f"{run} is being written by process {first.pid}" in err
        os.kill(first.pid, signal.SIGKILL)
        first.wait(timeout=30)
    finally:
        if first.poll() is None:
            first.kill()
    assert (run / ".lock").is_file()  # left by the killed run: stale
    done = load_checkpoint(run / "last.pt")["step"]
    with (run / "steps.jsonl").open("a") as f:
        f.write('{"step": 99, "lo')  # a line cut short by the kill
    assert main(_train(tiny_config, "--resume", "--set", f"train.steps={done + 2}")) == 0
    err = capsys.readouterr().err
    assert f"took over the lock of process {first.pid} (no longer running)" in err
    assert f"{run / 'steps.jsonl'}: dropped line" in err
    assert load_checkpoint(run / "last.pt")["step"] == done + 2
    assert _steps(run) == list(range(1, done + 3))  # no duplicated, missing or torn records
    assert not (run / ".lock").exists()  # released at the end


@pytest.fixture
def stopped_run(tiny_config: Path, tmp_path: Path) -> Path:
    """A run stopped at step 3 of 6: 4 frames in batches of 2, so in the middle of its second epoch."""
    assert main(_train(tiny_config, "--set", "train.steps=3", "--set", "train.checkpoint_every=3")) == 0
    return tmp_path / "run"


def test_resume_with_changed_keys_is_refused_naming_each(
    tiny_config: Path, stopped_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = tree(stopped_run)
    capsys.readouterr()
    for change, shown in [
        ("optim.lr=0.02", "optim.lr (0.01 -> 0.02)"),
        ("seed=1", "seed (0 -> 1)"),
        ("train.batch_size=4", "train.batch_size (2 -> 4)"),
        ("optim.name=adamw", "optim.name ('sgd' -> 'adamw')"),
        ("data.flip_p=0.25", "data.flip_p (0.5 -> 0.25)"),
        ("train.amp=bf16", "train.amp ('auto' -> 'bf16')"),
    ]:
        assert main(_train(tiny_config, "--resume", "--set", "train.steps=6", "--set", change)) == 2, change
        err = capsys.readouterr().err
        assert f"cannot resume from {stopped_run / 'last.pt'}" in err and shown in err and "--allow-changed" in err
        assert tree(stopped_run) == before, change


def test_allow_changed_applies_and_records_every_change(  # type: ignore[no-untyped-def]
    tiny_config: Path, stopped_run: Path, run_cli
) -> None:
    """A larger batch leaves the resumed epoch no batch: the run goes on with the next epoch (it used to spin)."""
    sets = ["train.steps=5", "train.batch_size=4", "optim.lr=0.02"]
    proc = run_cli(*_train(tiny_config, "--resume", "--allow-changed", *[a for s in sets for a in ("--set", s)]),
                   timeout=120)  # fmt: skip
    assert "train.batch_size 2 -> 4" in proc.stderr and "optim.lr 0.01 -> 0.02" in proc.stderr
    assert "epoch 2 ends here" in proc.stderr
    ckpt = load_checkpoint(stopped_run / "last.pt")
    assert (ckpt["step"], ckpt["epoch"]) == (5, 4)  # steps 4 and 5 are epochs 3 and 4 of one batch each
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.02)
    assert ckpt["config"]["train"]["batch_size"] == 4
    records = [json.loads(line) for line in (stopped_run / "changes.jsonl").read_text().splitlines()]
    assert len(records) == 1 and records[0]["step"] == 3
    assert records[0]["changed"] == {"optim.lr": [0.01, 0.02], "train.batch_size": [2, 4]}
    assert ckpt["changes"] == records


def test_another_optimiser_starts_fresh_instead_of_crashing(
    tiny_config: Path, stopped_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    args = _train(tiny_config, "--resume", "--allow-changed", "--set", "train.steps=4", "--set", "optim.name=adamw")
    assert main(args) == 0
    assert "starts fresh: the run used sgd" in capsys.readouterr().err
    ckpt = load_checkpoint(stopped_run / "last.pt")
    assert ckpt["step"] == 4 and "betas" in ckpt["optimizer"]["param_groups"][0]
    assert all("exp_avg" in s for s in ckpt["optimizer"]["state"].values())


def test_a_damaged_log_line_is_named(tiny_config: Path, stopped_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = stopped_run / "steps.jsonl"
    lines = log.read_text().splitlines()
    log.write_text("\n".join([lines[0], "{not json", *lines[1:]]) + "\n")
    capsys.readouterr()
    assert main(_train(tiny_config, "--resume", "--set", "train.steps=4")) == 2
    assert f"{log}: line 2 is damaged" in capsys.readouterr().err


def test_a_leftover_temporary_checkpoint_is_removed_on_resume(
    tiny_config: Path, stopped_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Also one named without its writer's pid (by an older version): the run's lock says nobody else writes."""
    old = stopped_run / ".last.pt.k2j4_x9q.tmp"
    old.write_bytes(b"\0" * 1000)
    capsys.readouterr()
    assert main(_train(tiny_config, "--resume", "--set", "train.steps=4")) == 0
    assert f"removed {old} (left by an interrupted write)" in capsys.readouterr().err
    assert not [p.name for p in stopped_run.iterdir() if p.name.endswith(".tmp")]


def test_resume_edge_cases_say_what_they_do(
    tiny_config: Path, stopped_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from fuseseg.engine.checkpoint import save_checkpoint

    capsys.readouterr()
    assert main(_train(tiny_config, "--resume", "--set", "train.steps=3")) == 0  # already there
    assert "the run is at step 3 and train.steps is 3: nothing to train" in capsys.readouterr().err
    # A checkpoint of two processes resumed by one: the process count is a changed key like any other.
    ckpt = load_checkpoint(stopped_run / "last.pt")
    two = save_checkpoint(tmp_path / "two.pt", {**ckpt, "world_size": 2})
    assert main(_train(tiny_config, f"--resume={two}", "--set", "train.steps=4")) == 2
    assert "processes (torchrun) (2 -> 1)" in capsys.readouterr().err
    # An export-like file without the optimiser cannot be resumed.
    bare = save_checkpoint(tmp_path / "bare.pt", {k: ckpt[k] for k in ("variant", "model", "config")})
    assert main(_train(tiny_config, f"--resume={bare}", "--set", "train.steps=4")) == 2
    assert "cannot resume training: it lacks 'optimizer'" in capsys.readouterr().err
    empty = tmp_path / "empty"
    assert main(_train(tiny_config, "--resume", "--set", f"train.out_dir={empty}")) == 2
    assert f"--resume: no checkpoint {empty / 'last.pt'}" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(stopped_run)]) == 2
    assert f"{stopped_run} is a folder; give a checkpoint file" in capsys.readouterr().err


def test_resume_without_config_uses_the_runs_own(
    tiny_config: Path, stopped_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    assert main(["train", "--out-dir", str(stopped_run), "--resume", "--set", "train.steps=4"]) == 0
    assert "from step 3" in capsys.readouterr().out
    assert load_checkpoint(stopped_run / "last.pt")["step"] == 4
    assert main(["train", "--out-dir", str(stopped_run), "--resume", "--set", "optim.lr=0.5"]) == 2
    assert "optim.lr (0.01 -> 0.5)" in capsys.readouterr().err  # a --set still counts as a change


def test_a_read_only_run_folder_is_one_line(tiny_config: Path, tmpfs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    remount_read_only(tmpfs)
    capsys.readouterr()
    assert main(_train(tiny_config, "--set", f"train.out_dir={tmpfs / 'run'}")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"cannot lock {tmpfs / 'run' / '.lock'}: the file system is read-only" in err
