"""IoU against hand-computed confusion matrices, accumulation over a data set, the in-image mask, the table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from fuseseg.engine.metrics import ConfusionMatrix, format_table, in_image_mask, write_results


def test_confusion_and_iou_by_hand() -> None:
    # target: 0 0 1 1 1 2 2 3 ; pred: 0 1 1 1 0 2 3 3
    target = torch.tensor([0, 0, 1, 1, 1, 2, 2, 3])
    pred = torch.tensor([0, 1, 1, 1, 0, 2, 3, 3])
    cm = ConfusionMatrix(4)
    cm.update(pred, target)
    expected = torch.tensor([[1, 1, 0, 0], [1, 2, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]])
    assert torch.equal(cm.matrix, expected)
    # car: TP 2, FP 1 (a background pixel), FN 1 -> 2 / 4; ped: TP 1, FN 1 -> 1/2; cyc: TP 1, FP 1 -> 1/2.
    iou = cm.iou()
    assert iou.tolist() == pytest.approx([1 / 3, 0.5, 0.5, 0.5])
    assert cm.mean_iou() == pytest.approx(0.5)  # the paper's avg: car, ped, cyc only
    assert cm.precision()[1] == pytest.approx(2 / 3) and cm.recall()[1] == pytest.approx(2 / 3)


def test_accumulated_over_the_data_set_not_averaged_per_frame() -> None:
    """SqueezeSeg's definition: sum TP/FP/FN over all frames, then divide once."""
    cm = ConfusionMatrix(4)
    # frame 1: 10 car pixels all right; frame 2: 1 car pixel predicted as background and 1 FP car.
    cm.update(torch.ones(10, dtype=torch.long), torch.ones(10, dtype=torch.long))
    cm.update(torch.tensor([0, 1]), torch.tensor([1, 0]))
    assert cm.iou()[1] == pytest.approx(10 / 12)  # per-frame mean would be (1 + 0) / 2
    assert cm.summary()["pixels"] == 12


def test_invalid_pixels_are_not_counted() -> None:
    cm = ConfusionMatrix(4)
    target = torch.tensor([[1, -1], [2, 3]])
    pred = torch.tensor([[1, 2], [0, 3]])
    valid = torch.tensor([[True, True], [False, True]])
    cm.update(pred, target, valid)  # (-1 ignored, (1, 0) masked)
    assert int(cm.matrix.sum()) == 2 and cm.matrix[1, 1] == 1 and cm.matrix[3, 3] == 1


def test_absent_class_is_nan_and_counts_zero_in_the_mean() -> None:
    cm = ConfusionMatrix(4)
    cm.update(torch.tensor([1, 1]), torch.tensor([1, 1]))
    assert math.isnan(float(cm.iou()[2]))
    assert cm.mean_iou() == pytest.approx(1 / 3)
    assert cm.summary()["iou"]["pedestrian"] is None


def test_bad_predictions_raise() -> None:
    cm = ConfusionMatrix(4)
    with pytest.raises(ValueError, match="lie in"):
        cm.update(torch.tensor([5]), torch.tensor([1]))
    with pytest.raises(ValueError, match="differ in shape"):
        cm.update(torch.tensor([1, 2]), torch.tensor([1]))


def test_in_image_mask_marks_the_correspondence_pixels() -> None:
    xy = torch.tensor([[[0.5, 0.5], [3.5, 1.5], [9.0, 9.0]]])  # (col + 0.5, row + 0.5); last one is padding
    valid = torch.tensor([[True, True, False]])
    mask = in_image_mask(xy, valid, (2, 4))
    expected = torch.tensor([[[True, False, False, False], [False, False, False, True]]])
    assert torch.equal(mask, expected)


def test_table_and_files(tmp_path: Path) -> None:
    cm = ConfusionMatrix(4)
    cm.update(torch.tensor([0, 1, 1, 2, 3]), torch.tensor([0, 1, 0, 2, 3]))
    s = cm.summary()
    row = {"method": "FuseSeg", "iou": s["iou"], "mean_iou": s["mean_iou"], "ms": 20.0}
    table = write_results(tmp_path, "t", [row], "title")
    assert "| method | car | ped | cyc | avg | ms |" in table
    assert "| FuseSeg | 50.0 | 100.0 | 100.0 | 83.3 | 20 |" in table
    assert (tmp_path / "t.md").read_text() == table
    stored = json.loads((tmp_path / "t.json").read_text())
    assert stored["rows"][0]["iou"]["car"] == pytest.approx(0.5)
    assert "ms" not in format_table([row], runtime=False)


def test_result_files_are_atomic_and_leftovers_of_dead_writers_go(tmp_path: Path) -> None:
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()  # its pid is now free: a writer that died
    leftover = tmp_path / f".eval.json.{proc.pid}.0123abcd.tmp"
    leftover.write_text('{"half": ')
    rows = [{"method": "m", "iou": {"car": 0.5, "pedestrian": None, "cyclist": 0.25}, "mean_iou": 0.25}]
    write_results(tmp_path, "eval", rows, "t")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json", "eval.md"]
    assert json.loads((tmp_path / "eval.json").read_text())["rows"][0]["method"] == "m"
