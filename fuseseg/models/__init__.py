"""FuseSeg's networks: SqueezeSeg with its recurrent CRF, MobileNetV2, FuseSeg and the paper's baselines.

Every architectural number follows ``docs/paper.md``; each module cites its section.

Example:
    >>> from fuseseg.models import build_model
    >>> model = build_model("sqseg").eval()
"""

from fuseseg.models.crf import RecurrentCRF
from fuseseg.models.export import (
    FuseSegGraph,
    SqueezeSegGraph,
    export_onnx,
    export_program,
    graph_inputs,
    inference_graph,
    spline_tensors,
)
from fuseseg.models.factory import MODEL_NAMES, build_model
from fuseseg.models.fire import Fire, FireDeconv
from fuseseg.models.fuseseg import PAPER_FUSED_LAYERS, FuseSeg
from fuseseg.models.loss import DEFAULT_CLASS_WEIGHTS, SegmentationLoss, segmentation_loss
from fuseseg.models.mobilenetv2 import MobileNetV2, RandomInitWarning, WeightsMismatchError
from fuseseg.models.point_colors import point_colors
from fuseseg.models.squeezeseg import CLASS_NAMES, KITTI_MEAN, KITTI_STD, SqueezeSeg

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
    "FuseSegGraph",
    "MobileNetV2",
    "RandomInitWarning",
    "RecurrentCRF",
    "SegmentationLoss",
    "SqueezeSeg",
    "SqueezeSegGraph",
    "WeightsMismatchError",
    "build_model",
    "export_onnx",
    "export_program",
    "graph_inputs",
    "inference_graph",
    "point_colors",
    "segmentation_loss",
    "spline_tensors",
]
