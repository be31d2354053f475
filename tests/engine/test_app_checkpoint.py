"""Checkpoints: atomic writes (an interrupted write leaves the old file), validation, RNG states."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from fuseseg.config import Config, config_to_dict, load_config
from fuseseg.engine.checkpoint import (
    CheckpointError,
    capture_rng,
    check_compatible,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)


def _payload(value: float = 1.0, variant: str = "sqseg") -> dict:
    return {"variant": variant, "model": {"w": torch.full((3,), value)}, "config": config_to_dict(Config())}


def test_round_trip(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "c.pt", _payload(2.0))
    data = load_checkpoint(path)
    assert torch.equal(data["model"]["w"], torch.full((3,), 2.0)) and data["variant"] == "sqseg"
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temporary file left behind


def test_interrupted_write_keeps_the_previous_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = save_checkpoint(tmp_path / "last.pt", _payload(1.0))
    before = path.read_bytes()
    real_save = torch.save

    def save_then_interrupt(obj: object, f: object, *args: object, **kwargs: object) -> None:
        real_save(obj, f, *args, **kwargs)  # type: ignore[arg-type]
        raise KeyboardInterrupt  # Ctrl-C after the bytes, before the rename

    monkeypatch.setattr(torch, "save", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, _payload(5.0))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]
    monkeypatch.undo()
    assert torch.equal(load_checkpoint(path)["model"]["w"], torch.ones(3))


def test_truncated_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "c.pt", _payload())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(path)


def test_foreign_and_missing_files(tmp_path: Path) -> None:
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a fuseseg checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "absent.pt")


def test_checkpoint_of_another_variant_is_refused(tmp_path: Path) -> None:
    ckpt = _payload(variant="sqseg")
    with pytest.raises(CheckpointError, match="holds a 'sqseg' model but the configuration asks for 'fuseseg'"):
        check_compatible(ckpt, Config(), tmp_path / "c.pt")
    ckpt = {**_payload(variant="fuseseg"), "config": config_to_dict(Config())}
    other = load_config(overrides=["model.num_control_points=24"])
    with pytest.raises(CheckpointError, match="num_control_points=48"):
        check_compatible(ckpt, other, tmp_path / "c.pt")


def test_rng_states_restore() -> None:
    state = capture_rng()
    a = (torch.rand(3), np.random.rand(), random.random())
    restore_rng(state)
    b = (torch.rand(3), np.random.rand(), random.random())
    assert torch.equal(a[0], b[0]) and a[1:] == b[1:]
