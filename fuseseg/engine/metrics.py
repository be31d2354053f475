"""Segmentation metrics: a confusion matrix accumulated over a data set, IoU per class, the paper's table.

SqueezeSeg's definition (``docs/paper.md``): IoU of a class = TP / (TP + FP + FN), counted over *all* valid
pixels of the split, i.e. the confusion matrix is summed over every frame first and the IoU is computed once (not
averaged per frame). The paper's "avg" is the mean over car, pedestrian and cyclist (background excluded).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from fuseseg.contract import CLASS_NAMES as _CLASS_NAMES

__all__ = [
    "CLASS_NAMES",
    "EVAL_CLASSES",
    "ConfusionMatrix",
    "format_table",
    "in_image_mask",
    "write_results",
]

#: Class names by label (``fuseseg.contract``): 0 unknown, 1 car, 2 pedestrian, 3 cyclist.
CLASS_NAMES = _CLASS_NAMES
#: Classes of the paper's table and its average.
EVAL_CLASSES = (1, 2, 3)
_SHORT = {"car": "car", "pedestrian": "ped", "cyclist": "cyc"}


@dataclass
class ConfusionMatrix:
    """``matrix[t, p]`` counts the pixels of true class ``t`` predicted as ``p``, summed over everything updated.

    Args:
        num_classes: number of classes.

    Example:
        >>> cm = ConfusionMatrix(4)
        >>> cm.update(torch.tensor([1, 1, 0, 2]), torch.tensor([1, 0, 0, 2]))
        >>> [round(x, 3) for x in cm.iou().tolist()]
        [0.5, 0.5, 1.0, nan]
    """

    num_classes: int = 4
    matrix: Tensor | None = None

    def __post_init__(self) -> None:
        if self.matrix is None:
            self.matrix = torch.zeros(self.num_classes, self.num_classes, dtype=torch.int64)

    def update(self, pred: Tensor, target: Tensor, valid: Tensor | None = None) -> None:
        """Add predictions ``pred`` against ``target`` (same shape) where ``valid`` (and ``target`` in range)."""
        if pred.shape != target.shape:
            raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
        keep = (target >= 0) & (target < self.num_classes)
        if valid is not None:
            keep &= valid.to(torch.bool)
        t = target[keep].to(torch.int64).cpu()
        p = pred[keep].to(torch.int64).cpu()
        if bool(((p < 0) | (p >= self.num_classes)).any()):
            raise ValueError(f"predictions must lie in [0, {self.num_classes})")
        assert self.matrix is not None
        self.matrix += torch.bincount(t * self.num_classes + p, minlength=self.num_classes**2).view(
            self.num_classes, self.num_classes
        )

    def merge(self, other: ConfusionMatrix) -> None:
        """Add another matrix (e.g. another process's)."""
        assert self.matrix is not None and other.matrix is not None
        self.matrix += other.matrix

    def iou(self) -> Tensor:
        """``(C,)`` float64 TP / (TP + FP + FN) per class; NaN for a class that never occurs nor is predicted."""
        assert self.matrix is not None
        m = self.matrix.to(torch.float64)
        tp = m.diag()
        denom = m.sum(0) + m.sum(1) - tp
        return torch.where(denom > 0, tp / denom.clamp(min=1), torch.full_like(tp, math.nan))

    def precision(self) -> Tensor:
        """``(C,)`` TP / (TP + FP)."""
        assert self.matrix is not None
        m = self.matrix.to(torch.float64)
        col = m.sum(0)
        return torch.where(col > 0, m.diag() / col.clamp(min=1), torch.full_like(col, math.nan))

    def recall(self) -> Tensor:
        """``(C,)`` TP / (TP + FN)."""
        assert self.matrix is not None
        m = self.matrix.to(torch.float64)
        row = m.sum(1)
        return torch.where(row > 0, m.diag() / row.clamp(min=1), torch.full_like(row, math.nan))

    def mean_iou(self, classes: Sequence[int] = EVAL_CLASSES) -> float:
        """Mean IoU over ``classes`` (the paper's "avg": car, pedestrian, cyclist); NaN classes count as 0."""
        iou = self.iou()[list(classes)]
        return float(torch.nan_to_num(iou, nan=0.0).mean())

    def summary(self, names: Sequence[str] = CLASS_NAMES) -> dict[str, Any]:
        """IoU, precision and recall per class (fractions), the mean IoU and the raw matrix, JSON-ready."""
        assert self.matrix is not None

        def clean(values: Tensor) -> list[float | None]:
            return [None if math.isnan(v) else float(v) for v in values.tolist()]

        return {
            "iou": dict(zip(names, clean(self.iou()))),
            "precision": dict(zip(names, clean(self.precision()))),
            "recall": dict(zip(names, clean(self.recall()))),
            "mean_iou": self.mean_iou(),
            "pixels": int(self.matrix.sum()),
            "confusion": self.matrix.tolist(),
        }


def in_image_mask(corr_range_xy: Tensor, corr_mask: Tensor, size: tuple[int, int]) -> Tensor:
    """``(B, H, W)`` bool: range pixels whose point projects into the image (the correspondences' pixels).

    Args:
        corr_range_xy: ``(B, M, 2)`` range-frame positions (col + 0.5, row + 0.5).
        corr_mask: ``(B, M)`` bool (false for padding).
        size: ``(H, W)`` of the range image.
    """
    b = corr_range_xy.shape[0]
    h, w = size
    out = torch.zeros(b, h * w, dtype=torch.bool, device=corr_range_xy.device)
    col = corr_range_xy[..., 0].floor().long().clamp(0, w - 1)
    row = corr_range_xy[..., 1].floor().long().clamp(0, h - 1)
    flat = row * w + col
    for i in range(b):
        out[i, flat[i][corr_mask[i]]] = True
    return out.view(b, h, w)


def _pct(value: float | None) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{100.0 * value:.1f}"


def format_table(rows: Sequence[Mapping[str, Any]], title: str | None = None, runtime: bool = True) -> str:
    """The paper's table as Markdown: ``| method | car | ped | cyc | avg | ms |``, IoU in percent.

    Args:
        rows: mappings with ``method``, ``iou`` (class name -> fraction or None), ``mean_iou`` and optionally
            ``ms`` (latency) and any ``note``.
        title: an optional heading line.
        runtime: include the ``ms`` column.
    """
    header = ["method", *(_SHORT[CLASS_NAMES[c]] for c in EVAL_CLASSES), "avg"] + (["ms"] if runtime else [])
    lines = [f"**{title}**", ""] if title else []
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [str(row["method"])]
        cells += [_pct(row["iou"].get(CLASS_NAMES[c])) for c in EVAL_CLASSES]
        cells.append(_pct(row["mean_iou"]))
        if runtime:
            ms = row.get("ms")
            cells.append("-" if ms is None else f"{ms:.0f}" if ms >= 10 else f"{ms:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_results(out_dir: str | Path, stem: str, rows: Sequence[Mapping[str, Any]], title: str | None = None) -> str:
    """Write ``<stem>.md`` (the table) and ``<stem>.json`` (every number) to ``out_dir``; return the table."""
    from fuseseg.engine.atomic import clean_stale_temporaries, write_text  # complete or as it was, also when killed

    out = Path(out_dir)
    clean_stale_temporaries(out)  # what a killed earlier run left
    table = format_table(rows, title, runtime=any(r.get("ms") is not None for r in rows))
    write_text(out / f"{stem}.md", table)
    write_text(out / f"{stem}.json", json.dumps({"title": title, "rows": list(rows)}, indent=2, default=float))
    return table
