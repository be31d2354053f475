"""Data-parallel training under torchrun: 2 CPU processes (gloo) for a few steps end with identical weights."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fuseseg.engine.checkpoint import load_checkpoint


@pytest.mark.slow
def test_two_processes_end_with_identical_weights(tiny_config: Path, tmp_path: Path) -> None:
    worker = Path(__file__).with_name("ddp_worker.py")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           str(worker), str(tiny_config), str(tmp_path)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2] and [r["step"] for r in ranks] == [4, 4]
    a, b = ranks[0]["model"], ranks[1]["model"]
    for key in a:
        if key.endswith(("running_mean", "running_var", "num_batches_tracked")):
            continue  # BatchNorm statistics are per process (each sees its own half of the batch), as in DDP
        assert torch.equal(a[key], b[key]), key
    # Rank 0 wrote the run's checkpoint, holding both ranks' RNG states for a resume.
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2 and ckpt["step"] == 4
    assert torch.equal(ckpt["model"]["range_branch.conv14.weight"], a["range_branch.conv14.weight"])
