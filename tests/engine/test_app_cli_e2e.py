"""The command line as a user runs it (subprocesses): train, evaluate, infer on a real KITTI frame, resume, Ctrl-C;
and the one-line errors of bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fuseseg.cli import main
from fuseseg.engine.checkpoint import load_checkpoint
from fuseseg_geo import samples

KITTI = samples.kitti_object_root() / "training"


def _frame_args(name: str = "000000") -> list[str]:
    return [
        "--velodyne", str(KITTI / "velodyne" / f"{name}.bin"),
        "--image", str(KITTI / "image_2" / f"{name}.png"),
        "--calib", str(KITTI / "calib" / f"{name}.txt"),
    ]  # fmt: skip


@pytest.mark.slow
def test_train_evaluate_infer_resume(  # type: ignore[no-untyped-def]
    tiny_config: Path, tmp_path: Path, run_cli, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    out = run_cli("train", "--config", str(tiny_config), "--set", "train.steps=2")
    assert "fuseseg train: fuseseg on synthetic (4 training frames, 2 steps per epoch)" in out.stdout
    assert load_checkpoint(run / "last.pt")["step"] == 2

    out = run_cli("evaluate", "--checkpoint", str(run / "last.pt"), "--out", str(tmp_path / "eval"))
    assert "| method | car | ped | cyc | avg |" in out.stdout and "| fuseseg |" in out.stdout
    result = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert result["rows"][0]["frames"] == 2 and set(result["rows"][0]["iou"]) >= {"car", "pedestrian", "cyclist"}
    # another warp at evaluation (it has no parameters): allowed, and said
    ckpt, sets = str(run / "last.pt"), ["--set", "model.num_control_points=4", "--set", "model.warp_mode=hybrid"]
    assert main(["evaluate", "--checkpoint", ckpt, *sets, "--out", str(tmp_path / "eval4")]) == 0
    err = capsys.readouterr().err
    assert "trained with model.num_control_points=48; using 4" in err
    assert "model.warp_mode='spline'; using 'hybrid'" in err

    out = run_cli("infer", *_frame_args(), "--out", str(tmp_path / "pred"), "--checkpoint", str(run / "last.pt"))
    labels = np.load(tmp_path / "pred" / "000000.label.npy")
    points = np.fromfile(KITTI / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    assert labels.dtype == np.int64 and labels.shape == (points.shape[0],)
    assert set(np.unique(labels)) <= {0, 1, 2, 3}
    assert (tmp_path / "pred" / "000000.range.png").stat().st_size > 0
    assert (tmp_path / "pred" / "000000.image.png").stat().st_size > 0

    out = run_cli("train", "--config", str(tiny_config), "--set", "train.steps=4", "--resume")
    assert "from step 2" in out.stdout
    assert load_checkpoint(run / "last.pt")["step"] == 4


@pytest.mark.slow
def test_ctrl_c_leaves_a_complete_checkpoint(tiny_config: Path, tmp_path: Path) -> None:
    last = tmp_path / "run" / "last.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    sets = ["train.steps=100000", "train.checkpoint_every=1", "model.variant=sqseg"]
    cmd = [sys.executable, "-m", "fuseseg", "train", "--config", str(tiny_config)]
    cmd += [arg for s in sets for arg in ("--set", s)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while not last.is_file() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert last.is_file(), "no checkpoint appeared"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted at step" in stderr and "--resume" in stderr
    ckpt = load_checkpoint(last)  # complete and loadable
    assert ckpt["step"] >= 1
    assert not list(last.parent.glob(".last.pt.*"))  # no partial temporary file left


def test_infer_untrained_variant_on_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--variant`` (no checkpoint) on the bundled KITTI folder; files default to next to the sweeps' stems."""
    assert main(["infer", "--input", str(KITTI.parent), "--out", str(tmp_path), "--variant", "sqseg",
                 "--no-pictures"]) == 0  # fmt: skip
    for name in ("000000", "000001"):
        labels = np.load(tmp_path / f"{name}.label.npy")
        n = (KITTI / "velodyne" / f"{name}.bin").stat().st_size // 16
        assert labels.shape == (n,) and labels.dtype == np.int64
    assert "000001:" in capsys.readouterr().out


def _error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err  # one clear line
    return err


def test_bad_input_gives_one_clear_line(tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _error(["train", "--config", str(tiny_config), "--set", "optim.lrr=0.1"], capsys)
    assert "unknown key 'optim.lrr'" in err and "Did you mean 'lr'" in err
    err = _error(["train", "--config", str(tiny_config), "--set", "train.batch_size=big"], capsys)
    assert "train.batch_size: expected int, got 'big'" in err
    err = _error(["train", "--config", str(tiny_config), "--set", "data.source=kitti-raw",
                  "--set", f"data.root={tmp_path / 'nowhere'}"], capsys)  # fmt: skip
    assert "data.root not found" in err and "nowhere" in err
    err = _error(["infer", *_frame_args(), "--checkpoint", str(tmp_path / "absent.pt")], capsys)
    assert "checkpoint not found" in err
    err = _error(["infer", "--velodyne", str(tmp_path / "x.bin"), "--image", "y.png", "--calib", "z.txt",
                  "--variant", "sqseg"], capsys)  # fmt: skip
    assert "not found" in err


def test_wrong_variant_and_truncated_checkpoint(
    tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["train", "--config", str(tiny_config), "--set", "train.steps=1", "--set", "model.variant=sqseg"]) == 0
    ckpt = tmp_path / "run" / "last.pt"
    capsys.readouterr()
    err = _error(["evaluate", "--checkpoint", str(ckpt), "--set", "model.variant=fuseseg"], capsys)
    assert "holds a 'sqseg' model but the configuration asks for 'fuseseg'" in err
    err = _error(["infer", *_frame_args(), "--checkpoint", str(ckpt), "--variant", "fuseseg"], capsys)
    assert "holds a 'sqseg' model" in err
    err = _error(["train", "--config", str(tiny_config), "--set", "model.variant=fuseseg", "--resume"], capsys)
    assert "holds a 'sqseg' model" in err
    data = ckpt.read_bytes()
    broken = tmp_path / "broken.pt"
    broken.write_bytes(data[: len(data) // 3])
    err = _error(["evaluate", "--checkpoint", str(broken)], capsys)
    assert "truncated or corrupt" in err
