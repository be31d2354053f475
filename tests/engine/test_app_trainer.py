"""The training loop: bit-exact resume, logs, the time limit, the data order, bad data paths, the warp options."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch
from torch.utils.data import DistributedSampler

from fuseseg.config import load_config
from fuseseg.engine.checkpoint import load_checkpoint
from fuseseg.engine.trainer import EPOCH_FIELDS, Trainer, _BatchSampler


def test_resume_is_bit_exact(tiny_config: Path, tmp_path: Path) -> None:
    """N steps straight == N/2 + resume + N/2, every weight equal (fuseseg: dropout, flips, jitter all on).

    With 4 training frames in batches of 2 an epoch has 2 steps, so stopping after 3 resumes in mid-epoch.
    """

    def cfg(steps: int, run: str) -> object:
        return load_config(
            tiny_config, [f"train.steps={steps}", f"train.out_dir={tmp_path / run}", "train.checkpoint_every=3"]
        )

    Trainer(cfg(6, "a")).fit()
    first = Trainer(cfg(3, "b")).fit()
    assert first.step == 3
    rest = cfg(6, "b")
    trainer = Trainer(rest, resume=True)
    assert (trainer.step, trainer.epoch, trainer.batch_in_epoch) == (3, 1, 1)
    trainer.fit()

    a = load_checkpoint(tmp_path / "a" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["step"] == b["step"] == 6
    assert a["model"].keys() == b["model"].keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    init = Trainer(load_config(tiny_config, [f"train.out_dir={tmp_path / 'c'}"])).model.state_dict()
    assert any(not torch.equal(init[k], a["model"][k]) for k in init)  # training did change the weights
    # The momentum buffers and the schedule continue too.
    assert a["scheduler"] == b["scheduler"]
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert torch.equal(sa["exp_avg"] if "exp_avg" in sa else sa["momentum_buffer"],
                           sb["exp_avg"] if "exp_avg" in sb else sb["momentum_buffer"])  # fmt: skip

    # The logs of the resumed run are those of the straight run (no duplicated or missing records).
    def steps(run: str) -> list[int]:
        return [json.loads(line)["step"] for line in (tmp_path / run / "steps.jsonl").read_text().splitlines()]

    assert steps("a") == steps("b") == [1, 2, 3, 4, 5, 6]


def test_epoch_logs_and_checkpoint_contents(tiny_config: Path) -> None:
    cfg = load_config(tiny_config, ["model.variant=sqseg"])
    result = Trainer(cfg).fit()
    out = Path(cfg.train.out_dir)
    assert result.status == "finished" and result.step == 4
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2] and list(rows[0]) == list(EPOCH_FIELDS)
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["step"] == 4 and 0.0 <= records[-1]["val_mean_iou"] <= 1.0
    assert records[0]["samples_per_s"] > 0 and records[0]["train_loss"] > 0
    ckpt = load_checkpoint(out / "last.pt")
    assert {"model", "optimizer", "scheduler", "scaler", "step", "epoch", "config", "rng"} <= set(ckpt)
    assert ckpt["config"]["model"]["variant"] == "sqseg" and ckpt["epoch"] == 2
    assert (out / "best.pt").is_file() and (out / "config.yaml").is_file()
    assert load_config(out / "config.yaml") == cfg


def test_paper_schedule_halves_the_rate(tiny_config: Path) -> None:
    cfg = load_config(tiny_config, ["model.variant=sqseg", "optim.lr_step=2", "train.steps=4", "train.log_every=1"])
    Trainer(cfg).fit()
    lrs = [json.loads(line)["lr"] for line in (Path(cfg.train.out_dir) / "steps.jsonl").read_text().splitlines()]
    assert lrs == pytest.approx([0.01, 0.005, 0.005, 0.0025])  # logged after the step's scheduler update


def test_time_limit_stops_with_a_checkpoint(tiny_config: Path) -> None:
    cfg = load_config(tiny_config, ["model.variant=sqseg", "train.steps=100", "train.max_time_s=1e-9"])
    result = Trainer(cfg).fit()
    assert result.status == "time limit" and result.step == 1
    assert load_checkpoint(Path(cfg.train.out_dir) / "last.pt")["step"] == 1


def test_batches_resume_where_they_stopped() -> None:
    data = list(range(10))
    sampler = DistributedSampler(data, num_replicas=1, rank=0, shuffle=True, seed=3, drop_last=True)  # type: ignore[arg-type]
    sampler.set_epoch(2)
    full = list(_BatchSampler(sampler, 3))
    assert len(full) == 3 and all(len(b) == 3 for b in full)  # the incomplete last batch is dropped
    assert list(_BatchSampler(sampler, 3, start=1)) == full[1:]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["data.source=kitti-object"], "data.root is not set"),
        (["data.source=kitti-raw", "data.root=/nonexistent/kitti"], "data.root not found: /nonexistent/kitti"),
        (["data.synthetic_train_samples=1"], "fewer than train.batch_size"),
    ],
)
def test_bad_data_settings(tiny_config: Path, overrides: list[str], message: str) -> None:
    with pytest.raises((FileNotFoundError, ValueError), match=message):
        Trainer(load_config(tiny_config, overrides))


def test_mixed_precision_settings(tiny_config: Path) -> None:
    """bf16 autocast runs on the CPU; fp16 is refused there (it needs CUDA) with a clear message."""
    from fuseseg.engine.modeling import amp_dtype

    cpu = torch.device("cpu")
    assert amp_dtype("auto", cpu) is None and amp_dtype("bf16", cpu) == torch.bfloat16
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        amp_dtype("fp16", cpu)
    cfg = load_config(tiny_config, ["train.amp=bf16", "train.steps=1", "model.variant=sqseg"])
    assert Trainer(cfg).fit().step == 1


@pytest.mark.parametrize(
    "option", ["model.warp_sampler=edge_aware", "model.warp_occlusion=drop", "model.warp_mode=hybrid"]
)
def test_a_train_step_with_each_warp_option(tiny_config: Path, option: str) -> None:
    """Training and the final evaluation run with each warp option (occlusion dropping needs the frames'
    calibration: the trainer and the evaluation pass it, else the fit would stop)."""
    cfg = load_config(tiny_config, [option, "train.steps=2"])
    trainer = Trainer(cfg)
    init = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    key, value = option.removeprefix("model.").split("=")
    assert getattr(trainer.model.warp, key.removeprefix("warp_")) == value
    result = trainer.fit()
    assert result.status == "finished" and result.step == 2
    records = [json.loads(line) for line in (Path(cfg.train.out_dir) / "steps.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["loss"]) for r in records) and len(records) == 2
    assert 0.0 <= result.val["val_mean_iou"] <= 1.0
    changed = trainer.model.state_dict()
    assert any(not torch.equal(init[k], changed[k]) for k in init if k.startswith("rgb_branch."))
    assert load_checkpoint(Path(cfg.train.out_dir) / "last.pt")["config"]["model"][key] == value


def test_checkpoints_remember_the_warp_options(tiny_config: Path) -> None:
    from fuseseg.engine.checkpoint import CheckpointError, check_compatible

    model = {"variant": "fuseseg", "num_control_points": 48, "spline_order": 1, "crf": False, "crf_iterations": 3}
    old = {"variant": "fuseseg", "config": {"model": model}}  # written before the warp options existed
    check_compatible(old, load_config(tiny_config), Path("old.pt"))  # it was trained with the paper's warp
    with pytest.raises(
        CheckpointError, match=r"trained with model.warp_mode='spline', the configuration says 'hybrid'"
    ):
        check_compatible(old, load_config(tiny_config, ["model.warp_mode=hybrid"]), Path("old.pt"))
    new = {"variant": "fuseseg", "config": {"model": {**model, "warp_occlusion": "drop"}}}
    with pytest.raises(CheckpointError, match=r"model.warp_occlusion='drop', the configuration says 'keep'"):
        check_compatible(new, load_config(tiny_config), Path("new.pt"))
    # an evaluation may swap the parameter-free warp, and is told; the CRF has weights, so it may not
    cfg = load_config(tiny_config, ["model.warp_mode=hybrid", "model.num_control_points=4"])
    notes = check_compatible(old, cfg, Path("old.pt"), warp_may_differ=True)
    assert notes == [
        "checkpoint old.pt was trained with model.num_control_points=48; using 4",
        "checkpoint old.pt was trained with model.warp_mode='spline'; using 'hybrid'",
    ]
    assert check_compatible(old, load_config(tiny_config), Path("old.pt"), warp_may_differ=True) == []
    with pytest.raises(CheckpointError, match="model.crf_iterations=3"):
        check_compatible(old, load_config(tiny_config, ["model.crf_iterations=2"]), Path("old.pt"), True)
