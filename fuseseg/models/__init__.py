"""FuseSeg's networks: SqueezeSeg with its recurrent CRF, MobileNetV2, FuseSeg and the paper's baselines.

Every architectural number follows ``docs/paper.md``; each module cites its section. Every model is a
:class:`~fuseseg.models.base.RangeSegmenter` (the forward contract, its checks, the export graph), registered by
name (:mod:`.registry`: :func:`register_model`, :func:`list_models`, :func:`build_model`); the fusion models are
:class:`~fuseseg.models.fusion.FusionSegmenter` (one warp fit per batch from :class:`FusionInputs`).

Example:
    >>> from fuseseg.models import build_model
    >>> model = build_model("sqseg").eval()
"""

from fuseseg.contract import CLASS_NAMES, PAPER_VARIANTS
from fuseseg.models.base import ModelInputs, RangeSegmenter
from fuseseg.models.crf import RecurrentCRF
from fuseseg.models.export import (
    FusionGraph,
    PositionalGraph,
    export_onnx,
    export_program,
    graph_inputs,
    inference_graph,
    spline_tensors,
)
from fuseseg.models.fire import Fire, FireDeconv
from fuseseg.models.fuseseg import PAPER_FUSED_LAYERS, FuseSeg
from fuseseg.models.fusion import FusionInputs, FusionSegmenter, fit_warp
from fuseseg.models.loss import DEFAULT_CLASS_WEIGHTS, SegmentationLoss, segmentation_loss
from fuseseg.models.mobilenetv2 import MobileNetV2, RandomInitWarning, WeightsMismatchError
from fuseseg.models.point_colors import point_colors
from fuseseg.models.registry import build_model, get_model, list_models, register_model
from fuseseg.models.squeezeseg import KITTI_MEAN, KITTI_STD, SqueezeSeg

#: The paper's variants (every registered name: :func:`list_models`).
MODEL_NAMES = PAPER_VARIANTS

__all__ = [
    "CLASS_NAMES",
    "DEFAULT_CLASS_WEIGHTS",
    "KITTI_MEAN",
    "KITTI_STD",
    "MODEL_NAMES",
    "PAPER_FUSED_LAYERS",
    "Fire",
    "FireDeconv",
    "FuseSeg",
    "FusionGraph",
    "FusionInputs",
    "FusionSegmenter",
    "MobileNetV2",
    "ModelInputs",
    "PositionalGraph",
    "RandomInitWarning",
    "RangeSegmenter",
    "RecurrentCRF",
    "SegmentationLoss",
    "SqueezeSeg",
    "WeightsMismatchError",
    "build_model",
    "export_onnx",
    "export_program",
    "fit_warp",
    "get_model",
    "graph_inputs",
    "inference_graph",
    "list_models",
    "point_colors",
    "register_model",
    "segmentation_loss",
    "spline_tensors",
]
