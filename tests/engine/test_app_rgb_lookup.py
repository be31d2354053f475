"""RGB lookup: points take the class of the mask at their projection; only in-image pixels are counted."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fuseseg.engine.rgb_lookup import lookup_labels, read_mask, rgb_lookup


def _sample() -> dict:
    # A 2 x 4 range image; pixels (0, 0), (0, 1) and (1, 3) project into a 4 x 8 image at known positions.
    labels = torch.tensor([[1, 1, 0, 2], [0, 0, 3, 2]])
    return {
        "name": "f",
        "labels": labels,
        "mask": torch.ones(2, 4, dtype=torch.bool),
        "image": torch.zeros(3, 4, 8),
        "corr_range_xy": torch.tensor([[0.5, 0.5], [1.5, 0.5], [3.5, 1.5]]),
        "corr_image_xy": torch.tensor([[1.2, 0.7], [5.9, 3.1], [7.5, 2.5]]),
    }


def test_lookup_by_hand(tmp_path: Path) -> None:
    mask = np.zeros((4, 8), dtype=np.uint8)
    mask[0, 1] = 1  # pixel (0, 0) -> image (col 1, row 0): car, right
    mask[3, 5] = 2  # pixel (0, 1) -> image (col 5, row 3): pedestrian, but it is a car
    mask[2, 7] = 2  # pixel (1, 3) -> image (col 7, row 2): pedestrian, right
    pred, inside = lookup_labels(_sample(), mask)
    assert inside.sum() == 3 and inside[0, 0] and inside[0, 1] and inside[1, 3]
    assert pred[0, 0] == 1 and pred[0, 1] == 2 and pred[1, 3] == 2

    cv2.imwrite(str(tmp_path / "f.png"), mask)
    cm = rgb_lookup([_sample()], tmp_path)  # type: ignore[arg-type]
    # Only the 3 in-image pixels count: car TP 1, FN 1 -> 0.5; pedestrian TP 1, FP 1 -> 0.5.
    assert int(cm.matrix.sum()) == 3
    assert cm.iou()[1] == pytest.approx(0.5) and cm.iou()[2] == pytest.approx(0.5)


def test_mask_of_another_size_is_looked_up_proportionally() -> None:
    big = np.zeros((8, 16), dtype=np.uint8)
    big[1, 2] = 1  # image position (1.2, 0.7) in a 4 x 8 image -> (2.4, 1.4) in the 8 x 16 mask
    pred, _ = lookup_labels(_sample(), big)
    assert pred[0, 0] == 1


def test_mask_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="mask not found"):
        read_mask(tmp_path / "absent.png")
    colour = np.zeros((2, 2, 3), dtype=np.uint8)
    colour[0, 0] = (1, 2, 3)
    cv2.imwrite(str(tmp_path / "c.png"), colour)
    with pytest.raises(ValueError, match="colour mask"):
        read_mask(tmp_path / "c.png")
    cv2.imwrite(str(tmp_path / "g.png"), np.array([[0, 3], [255, 1]], dtype=np.uint8))
    assert read_mask(tmp_path / "g.png").tolist() == [[0, 3], [0, 1]]  # 255 ("no label") counts as class 0
