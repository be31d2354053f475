"""The training loss of SqueezeSeg and FuseSeg (``docs/paper.md``, section "SqueezeSeg (range branch)").

"pixel-wise cross entropy masked by the validity mask, normalised by the number of valid pixels, times 15", with
the class weights 1/15, 1, 10, 10 (unknown, car, pedestrian, cyclist). As in the release
(``sum(CE * mask * weight[label]) / sum(mask) * CLS_LOSS_COEF``) the normaliser is the valid pixel count, not the
sum of the weights, so the loss of a frame full of background is small, not average.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DEFAULT_CLASS_WEIGHTS", "SegmentationLoss", "segmentation_loss"]

#: Loss weight per class: unknown, car, pedestrian, cyclist (docs/paper.md).
DEFAULT_CLASS_WEIGHTS = (1.0 / 15.0, 1.0, 10.0, 10.0)


def segmentation_loss(
    logits: Tensor,
    labels: Tensor,
    mask: Tensor | None = None,
    class_weights: Tensor | Sequence[float] = DEFAULT_CLASS_WEIGHTS,
    coefficient: float = 15.0,
) -> Tensor:
    """Class-weighted cross entropy over the valid pixels, normalised by their count, times ``coefficient``.

    Args:
        logits: ``(B, C, H, W)``.
        labels: ``(B, H, W)`` integer class ids; any value (e.g. an ignore value) where ``mask`` is false.
        mask: ``(B, H, W)`` bool validity mask; ``None`` means pixels whose label is in ``[0, C)``.
        class_weights: ``(C,)`` weight of each class.
        coefficient: the loss coefficient (paper: 15).

    Returns:
        Scalar loss (zero, with a gradient, when no pixel is valid).

    Example:
        >>> logits = torch.zeros(1, 4, 2, 2)
        >>> float(segmentation_loss(logits, torch.ones(1, 2, 2, dtype=torch.long)))  # 15 * ln 4 * weight 1
        20.79441...
    """
    if logits.ndim != 4:
        raise ValueError(f"Invalid shape for logits, expected BxCxHxW. Got {tuple(logits.shape)}")
    B, C, H, W = logits.shape
    if tuple(labels.shape) != (B, H, W):
        raise ValueError(
            f"Invalid shape for labels, expected {B}x{H}x{W} (the logits' B, H, W). Got {tuple(labels.shape)}"
        )
    if labels.dtype.is_floating_point or labels.dtype == torch.bool:
        raise TypeError(f"labels must be an integer tensor, got dtype {labels.dtype}")
    in_range = (labels >= 0) & (labels < C)
    if mask is None:
        mask = in_range
    else:
        if tuple(mask.shape) != (B, H, W) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape {B}x{H}x{W}. Got {mask.dtype} {tuple(mask.shape)}")
        if bool((mask & ~in_range).any()):
            bad = labels[mask & ~in_range].unique()[:8].tolist()
            raise ValueError(f"labels at valid pixels must lie in [0, {C}); found {bad}")
    weights = torch.as_tensor(class_weights, dtype=logits.dtype, device=logits.device)
    if weights.shape != (C,):
        raise ValueError(f"class_weights needs {C} entries (one per class). Got {tuple(weights.shape)}")
    safe = torch.where(mask, labels, torch.zeros_like(labels))  # masked pixels may hold any ignore value
    ce = F.cross_entropy(logits, safe, reduction="none")  # (B, H, W)
    valid = mask.to(logits.dtype)
    total = (ce * weights[safe] * valid).sum()
    return total / valid.sum().clamp(min=1.0) * coefficient


class SegmentationLoss(nn.Module):
    """Module form of :func:`segmentation_loss` with the weights as a buffer.

    Args:
        class_weights: weight per class (paper: 1/15, 1, 10, 10).
        coefficient: loss coefficient (paper: 15).

    Shape:
        - logits ``(B, C, H, W)``, labels ``(B, H, W)``, mask ``(B, H, W)`` bool -> scalar
    """

    def __init__(self, class_weights: Sequence[float] = DEFAULT_CLASS_WEIGHTS, coefficient: float = 15.0) -> None:
        super().__init__()
        self.register_buffer("class_weights", torch.tensor(class_weights, dtype=torch.float32), persistent=False)
        self.coefficient = float(coefficient)

    def forward(self, logits: Tensor, labels: Tensor, mask: Tensor | None = None) -> Tensor:
        return segmentation_loss(logits, labels, mask, self.class_weights, self.coefficient)
