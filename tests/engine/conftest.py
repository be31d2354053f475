"""Fixtures of the application tests: a tiny synthetic data configuration, generated once per session.

Everything is sized for CI on 2 CPU cores: 4 training and 2 validation scenes of a 64 x 32 range image (the
front 90 degrees at 1/16 of FuseSeg's resolution), camera images at 1/8 scale, no CRF. The scenes are generated
once into a session cache folder that every run reuses (``data.cache_dir``), so a training run in a test costs
only its few optimiser steps.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fuseseg.config import load_config
from fuseseg.engine.data import build_dataset

TINY = {
    "data": {
        "synthetic_train_samples": 4,
        "synthetic_val_samples": 2,
        "synthetic_options": {"azimuth_steps": 256},
        "range_width": 32,
        "image_scale": 0.125,
    },
    "model": {"variant": "fuseseg", "crf": False},
    "train": {
        "steps": 4,
        "batch_size": 2,
        "log_every": 1,
        "checkpoint_every": 2,
        "threads": 1,
        "progress": False,
    },
    "eval": {"batch_size": 2},
}


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Cache folder holding the tiny synthetic train and val sets."""
    cache = tmp_path_factory.mktemp("synthetic_cache")
    cfg = load_config(overrides=[f"data.cache_dir={cache}"], base=TINY)
    build_dataset(cfg.data, "train", train=False)
    build_dataset(cfg.data, "val", train=False)
    return cache


@pytest.fixture
def tiny_config(tmp_path: Path, tiny_cache: Path) -> Path:
    """A YAML file of the tiny configuration writing its run to ``tmp_path / "run"``."""
    values = {**TINY, "data": {**TINY["data"], "cache_dir": str(tiny_cache)}}
    values["train"] = {**TINY["train"], "out_dir": str(tmp_path / "run")}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(values))
    return path


def _run_cli(*args: str, timeout: float = 120, check: bool = True, **kwargs: object) -> subprocess.CompletedProcess:
    """Run ``python -m fuseseg ARGS`` as a user would, with one torch thread (CI shares its cores)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(
        [sys.executable, "-m", "fuseseg", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        **kwargs,  # type: ignore[arg-type]
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"fuseseg {' '.join(args)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def run_cli() -> object:
    """``run_cli(*args, timeout=..., check=True)``: the command line in a subprocess (see ``_run_cli``)."""
    return _run_cli
