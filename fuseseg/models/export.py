"""Inference graphs for ``torch.export`` and ONNX, split at the spline fit.

ONNX has no linear-solve operator (both of torch 2.13's ONNX exporters fail on ``aten::linalg_solve``), so a
FuseSeg graph cannot contain the warp's fit. The deployment recipe splits the model there:

1. outside the graph (data pipeline or caller, PyTorch + :mod:`fuseseg_geo`): ``field = model.fit(corr_range_xy,
   corr_image_xy, corr_mask)``; its state is plain tensors, padded to N control points
   (:func:`spline_tensors`: ``centers (B, N, 2), weights (B, N, 2), affine (B, 3, 2), offset (B, 1, 2),
   scale (B, 1, 1), valid (B,)``);
2. inside the graph (:class:`FuseSegGraph`): rebuild the spline from those tensors, evaluate it at the range
   feature pixels, ``grid_sample`` the RGB features, and run both branches and the CRF.

The warp options ``warp_sampler="edge_aware"`` and ``warp_occlusion="drop"`` change only the fit (pass the batch's
``calibration`` to :func:`graph_inputs` for the latter), so they export like the paper's warp. ``warp_mode="hybrid"``
does not: its field carries a per-pixel grid of exact positions that the graph's rebuilt spline would drop, so
:func:`inference_graph` and :func:`graph_inputs` refuse it.

SqueezeSeg needs no split: :class:`SqueezeSegGraph` takes ``(range_image, mask)`` (plus image and correspondences
for ``sqseg_rgb``). Shapes are static: export once per frame size.

Example:
    >>> import torch
    >>> from fuseseg.models import build_model, export_onnx, graph_inputs
    >>> model = build_model("sqseg").eval()
    >>> inputs = graph_inputs(model, torch.rand(1, 5, 64, 64), torch.ones(1, 64, 64, dtype=torch.bool))
    >>> path = export_onnx(model, "/tmp/sqseg_doctest.onnx", inputs)  # doctest: +SKIP
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import torch
from torch import Tensor, nn

from fuseseg.models.fuseseg import FuseSeg
from fuseseg.models.squeezeseg import SqueezeSeg
from fuseseg_geo import PolyharmonicSpline

__all__ = [
    "SPLINE_TENSOR_NAMES",
    "FuseSegGraph",
    "SqueezeSegGraph",
    "export_onnx",
    "export_program",
    "graph_inputs",
    "inference_graph",
    "input_names",
    "spline_tensors",
]

#: The fitted spline's tensors in the order :class:`FuseSegGraph` takes them.
SPLINE_TENSOR_NAMES = ("centers", "weights", "affine", "offset", "scale", "valid")


def spline_tensors(field: PolyharmonicSpline) -> tuple[Tensor, ...]:
    """The fitted state of ``field`` as tensors, in the order of :data:`SPLINE_TENSOR_NAMES`.

    ``valid`` is ``(B,)`` bool (all true when the spline carries none).
    """
    valid = field.valid
    if valid is None:
        valid = torch.ones(field.centers.shape[0], dtype=torch.bool, device=field.centers.device)
    return (field.centers, field.weights, field.affine, field.offset, field.scale, valid)


class SqueezeSegGraph(nn.Module):
    """Positional-argument inference wrapper of a :class:`~fuseseg.models.squeezeseg.SqueezeSeg` for export.

    ``forward(range_image (B, 5, 64, W), mask (B, 64, W) bool) -> logits (B, 4, 64, W)``; with point colours
    (``sqseg_rgb``) also ``image, corr_range_xy, corr_image_xy, corr_mask``.
    """

    def __init__(self, model: SqueezeSeg) -> None:
        super().__init__()
        self.model = model

    def forward(self, range_image: Tensor, mask: Tensor, *rgb: Tensor) -> Tensor:
        return self.model(range_image, mask, *rgb)


class FuseSegGraph(nn.Module):
    """:class:`~fuseseg.models.fuseseg.FuseSeg` inference with the spline fit done outside the graph.

    ``forward(range_image (B, 5, 64, W), mask (B, 64, W), image (B, 3, Hi, Wi), centers (B, N, 2),
    weights (B, N, 2), affine (B, 3, 2), offset (B, 1, 2), scale (B, 1, 1), valid (B,)) -> logits (B, 4, 64, W)``.
    """

    def __init__(self, model: FuseSeg) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        range_image: Tensor,
        mask: Tensor,
        image: Tensor,
        centers: Tensor,
        weights: Tensor,
        affine: Tensor,
        offset: Tensor,
        scale: Tensor,
        valid: Tensor,
    ) -> Tensor:
        field = PolyharmonicSpline(centers, weights, affine, offset, scale, order=self.model.order, valid=valid)
        return self.model.forward_fitted(range_image, mask, image, field)


def _check_exportable(model: FuseSeg) -> None:
    if model.warp.mode != "spline":
        raise ValueError(
            f"FuseSeg with warp_mode={model.warp.mode!r} does not export: the graph rebuilds the spline from its "
            "tensors, without the hybrid's per-pixel exact positions (export a warp_mode='spline' model)"
        )


def inference_graph(model: nn.Module) -> nn.Module:
    """Wrap a model of :func:`~fuseseg.models.factory.build_model` for export (the wrapper shares its weights)."""
    # The wrapper takes the model's mode: a fresh nn.Module starts in training mode, which exporters warn about.
    if isinstance(model, FuseSeg):
        _check_exportable(model)
        return FuseSegGraph(model).train(model.training)
    if isinstance(model, SqueezeSeg):
        return SqueezeSegGraph(model).train(model.training)
    raise TypeError(f"Expected a SqueezeSeg or FuseSeg model, got {type(model).__name__}")


def input_names(model: nn.Module) -> list[str]:
    """Names of the graph inputs of :func:`inference_graph` (used for the ONNX inputs)."""
    if isinstance(model, FuseSeg):
        return ["range_image", "mask", "image", *SPLINE_TENSOR_NAMES]
    if isinstance(model, SqueezeSeg) and model.point_colors:
        return ["range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask"]
    return ["range_image", "mask"]


@torch.no_grad()
def graph_inputs(
    model: nn.Module,
    range_image: Tensor,
    mask: Tensor,
    image: Tensor | None = None,
    corr_range_xy: Tensor | None = None,
    corr_image_xy: Tensor | None = None,
    corr_mask: Tensor | None = None,
    *,
    calibration: Tensor | None = None,
) -> tuple[Tensor, ...]:
    """The positional inputs of ``inference_graph(model)`` for one batch; does the fit for FuseSeg.

    Args:
        model: a SqueezeSeg or FuseSeg.
        range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask: the model contract's tensors.
        calibration: ``(B, 3, 4)`` LiDAR -> image projection, needed by a FuseSeg with ``warp_occlusion="drop"``
            (see :meth:`~fuseseg.models.fuseseg.FuseSeg.fit`); ignored otherwise.

    Returns:
        ``(range_image, mask)`` for SqueezeSeg; for FuseSeg ``(range_image, mask, image, *spline_tensors(fit))``.
    """
    if isinstance(model, FuseSeg):
        _check_exportable(model)
        if image is None or corr_range_xy is None or corr_image_xy is None:
            raise ValueError("FuseSeg's graph inputs need image, corr_range_xy and corr_image_xy")
        if corr_mask is None:
            corr_mask = torch.ones(corr_range_xy.shape[:2], dtype=torch.bool, device=corr_range_xy.device)
        field = model.fit(corr_range_xy, corr_image_xy, corr_mask, range_image=range_image, calibration=calibration)
        return (range_image, mask, image, *spline_tensors(field))
    if isinstance(model, SqueezeSeg):
        if model.point_colors:
            if image is None or corr_range_xy is None or corr_image_xy is None or corr_mask is None:
                raise ValueError("sqseg_rgb's graph inputs need image and the three correspondence tensors")
            return (range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask)
        return (range_image, mask)
    raise TypeError(f"Expected a SqueezeSeg or FuseSeg model, got {type(model).__name__}")


def export_program(model: nn.Module, inputs: tuple[Tensor, ...]) -> torch.export.ExportedProgram:
    """``torch.export`` the inference graph of ``model`` (put it in ``eval()`` mode first) for ``inputs``."""
    if model.training:
        raise ValueError("Export the model in eval() mode (dropout and BatchNorm statistics differ in training)")
    return torch.export.export(inference_graph(model), inputs)


def export_onnx(
    model: nn.Module,
    path: str | PathLike[str],
    inputs: tuple[Tensor, ...],
    opset: int = 18,
) -> Path:
    """Export the inference graph of ``model`` to an ONNX file (opset >= 17; default 18).

    Args:
        model: a SqueezeSeg or FuseSeg in ``eval()`` mode.
        path: the ``.onnx`` file to write.
        inputs: from :func:`graph_inputs`.
        opset: ONNX opset version.

    Returns:
        ``path``. The graph's inputs are named as :func:`input_names`, its output ``logits``.
    """
    if opset < 17:
        raise ValueError(f"opset must be >= 17 (the deployment target; GridSample itself needs 16). Got {opset}")
    if model.training:
        raise ValueError("Export the model in eval() mode (dropout and BatchNorm statistics differ in training)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    program = torch.onnx.export(
        inference_graph(model),
        inputs,
        dynamo=True,
        opset_version=opset,
        input_names=input_names(model),
        output_names=["logits"],
        external_data=False,
        verbose=False,
    )
    program.save(str(path))
    return path
