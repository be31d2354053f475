"""Overfitting one real KITTI frame (labels from its boxes) drives the car IoU above 0.9 in a bounded number of steps.

Frame 000001 holds one car (about 58 m ahead, 16 m to the left, azimuth about +16 degrees) and a cyclist; 000000
holds only a pedestrian, so the car test uses 000001. To keep CI fast the range image covers azimuth 0..22.5
degrees at 128 columns: the paper's angular resolution (512 columns over 90 degrees) on the sector holding the
car (which then covers 9 range pixels, as at 512 columns over the full 90 degrees). SqueezeSeg without the CRF,
no dropout, no augmentation, AdamW: a pure memorisation check of the whole loop (data, loss, optimiser, metric).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from fuseseg.config import load_config
from fuseseg.engine.trainer import Trainer
from fuseseg_geo import samples

MAX_STEPS = 60  # it reached IoU 1.0 after 30 steps when written


@pytest.mark.slow
def test_overfit_one_kitti_frame_car_iou(tmp_path: Path) -> None:
    frames = tmp_path / "frames.txt"
    frames.write_text("000001\n")
    cfg = load_config(
        base={
            "data": {
                "source": "kitti-object",
                "root": str(samples.kitti_object_root()),
                "train_split": str(frames),
                "val_split": str(frames),
                "range_width": 128,
                "fov_deg": [0.0, 22.5],
                "augment": False,
                "cache": True,
            },
            "model": {"variant": "sqseg", "crf": False, "dropout": 0.0},
            "optim": {"name": "adamw", "lr": 0.002, "weight_decay": 0.0},
            "train": {
                "steps": MAX_STEPS,
                "batch_size": 1,
                "eval_every_epochs": 20,
                "checkpoint_every": 1000,
                "threads": 1,
                "progress": False,
                "out_dir": str(tmp_path / "run"),
            },
            "eval": {"batch_size": 1},
        }
    )
    trainer = Trainer(cfg)
    car_pixels = int((trainer.val_set[0]["labels"] == 1).sum())
    assert car_pixels >= 5  # the car is in the sector
    result = trainer.fit()
    assert result.step == MAX_STEPS
    assert result.val is not None and result.val["val_iou_car"] > 0.9, result.history
