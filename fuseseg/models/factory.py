"""The paper's model variants by name (``docs/paper.md``, sections "FuseSeg (RGB branch and fusion)" and
"Results to compare with").

========================  ==========================================================================  ===========
name                      what                                                                        paper row
========================  ==========================================================================  ===========
``"sqseg"``               SqueezeSeg, range image only                                                SqSeg w/o RGB
``"sqseg_rgb"``           SqueezeSeg with each point's colour as 3 extra input channels               SqSeg w/ RGB
``"fuseseg_rrgb"``        FuseSeg with the RGB image warped into the range view before the RGB branch  FuseSeg R-RGB
``"fuseseg"``             FuseSeg: MobileNetV2 features warped into the range branch                  FuseSeg
========================  ==========================================================================  ===========

All four take the same forward arguments (``range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask``
or a batch mapping) and return ``(B, 4, 64, W)`` logits; variants without RGB ignore the last four.
"""

from __future__ import annotations

import inspect
from typing import Any

from torch import nn

from fuseseg.models.fuseseg import FuseSeg
from fuseseg.models.squeezeseg import SqueezeSeg

__all__ = ["MODEL_NAMES", "build_model"]

#: The names :func:`build_model` accepts.
MODEL_NAMES = ("sqseg", "sqseg_rgb", "fuseseg_rrgb", "fuseseg")


def build_model(name: str, **kwargs: Any) -> nn.Module:
    """Build one of the paper's variants.

    Args:
        name: one of :data:`MODEL_NAMES`.
        **kwargs: constructor arguments of :class:`~fuseseg.models.squeezeseg.SqueezeSeg` (``sqseg``,
            ``sqseg_rgb``) or :class:`~fuseseg.models.fuseseg.FuseSeg` (``fuseseg``, ``fuseseg_rrgb``), e.g.
            ``num_control_points=48``, ``rgb_weights="mobilenet_v2-b0353104.pth"``, ``crf=False``.

    Returns:
        The model (in training mode, as every ``nn.Module`` starts).

    Example:
        >>> build_model("sqseg", crf=False).crf is None
        True
    """
    variants: dict[str, tuple[type[nn.Module], dict[str, Any]]] = {
        "sqseg": (SqueezeSeg, {}),
        "sqseg_rgb": (SqueezeSeg, {"point_colors": True}),
        "fuseseg_rrgb": (FuseSeg, {"rgb_input": "range_view"}),
        "fuseseg": (FuseSeg, {}),
    }
    if name not in variants:
        raise ValueError(f"Unknown model {name!r}: expected one of {', '.join(MODEL_NAMES)}")
    cls, fixed = variants[name]
    accepted = [p for p in inspect.signature(cls.__init__).parameters if p != "self" and p not in fixed]
    unknown = sorted(set(kwargs) - set(accepted))
    fixed_given = sorted(set(kwargs) & set(fixed))
    if unknown or fixed_given:
        raise TypeError(
            f"build_model({name!r}) got unexpected arguments {unknown + fixed_given}; "
            f"{name} takes {', '.join(accepted)}"
        )
    return cls(**fixed, **kwargs)
