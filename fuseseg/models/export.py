"""Inference graphs for ``torch.export`` and ONNX, split at the spline fit.

ONNX has no linear-solve operator (both of torch 2.13's ONNX exporters fail on ``aten::linalg_solve``), so a
fusion model's graph cannot contain the warp's fit. The deployment recipe splits the model there:

1. outside the graph (data pipeline or caller, PyTorch + :mod:`fuseseg_geo`): ``field = model.fit(batch)``; its
   state is plain tensors, padded to N control points (:func:`spline_tensors`: ``centers (B, N, 2),
   weights (B, N, 2), affine (B, 3, 2), offset (B, 1, 2), scale (B, 1, 1), valid (B,)``), and beside it the
   range pixels that hold a correspondence, ``visible (B, H, W)`` bool (the warped features are zero elsewhere;
   the graph max-pools it to each level, so it needs no correspondences);
2. inside the graph (:class:`FusionGraph`): rebuild the spline from those tensors and run the model's
   ``forward_fitted`` (for FuseSeg: evaluate it at the range feature pixels, ``grid_sample`` the RGB features, run
   both branches and the CRF).

Each model says what its graph is (:meth:`fuseseg.models.base.RangeSegmenter.inference_graph` and its
``graph_input_names`` / ``graph_inputs``); this module holds the graph wrappers and the exporters, and knows no
model class. The warp options ``warp_sampler="edge_aware"`` and ``warp_occlusion="drop"`` change only the fit (pass
the batch's ``corr_depth`` and ``focal_px`` to :func:`graph_inputs` for the latter), so they export like the
paper's warp. ``warp_mode="hybrid"`` does not: its field carries a per-pixel grid of exact positions that the
graph's rebuilt spline would drop, so a fusion model refuses it.

A model without a fit needs no split: :class:`PositionalGraph` takes the tensors it reads, ``(range_image, mask)``
for ``sqseg`` (plus image and correspondences for ``sqseg_rgb``). Shapes are static: export once per frame size.

Example:
    >>> import torch
    >>> from fuseseg.models import build_model, export_onnx, graph_inputs
    >>> model = build_model("sqseg").eval()
    >>> inputs = graph_inputs(model, torch.rand(1, 5, 64, 64), torch.ones(1, 64, 64, dtype=torch.bool))
    >>> path = export_onnx(model, "/tmp/sqseg_doctest.onnx", inputs)  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from fuseseg_geo import PolyharmonicSpline

if TYPE_CHECKING:  # the models import this module for their graphs; it imports none of them
    from fuseseg.models.base import RangeSegmenter
    from fuseseg.models.fusion import FusionSegmenter

__all__ = [
    "SPLINE_TENSOR_NAMES",
    "FusionGraph",
    "PositionalGraph",
    "export_onnx",
    "export_program",
    "graph_inputs",
    "inference_graph",
    "input_names",
    "spline_tensors",
]

#: The fitted spline's tensors in the order :class:`FusionGraph` takes them.
SPLINE_TENSOR_NAMES = PolyharmonicSpline.TENSOR_NAMES


def spline_tensors(field: PolyharmonicSpline) -> tuple[Tensor, ...]:
    """The fitted state of ``field`` as tensors, in the order of :data:`SPLINE_TENSOR_NAMES`.

    ``valid`` is ``(B,)`` bool (all true when the spline carries none).
    """
    return field.to_tensors()


class PositionalGraph(nn.Module):
    """A model's forward with positional tensor inputs, named by ``names`` (the batch keys they stand for).

    ``forward(*tensors) -> logits``; e.g. ``sqseg``: ``(range_image (B, 5, 64, W), mask (B, 64, W))``, ``sqseg_rgb``
    also ``image, corr_range_xy, corr_image_xy, corr_mask``.
    """

    def __init__(self, model: RangeSegmenter, names: list[str]) -> None:
        super().__init__()
        self.model = model
        self.names = tuple(names)

    def forward(self, *tensors: Tensor) -> Tensor:
        return self.model(dict(zip(self.names, tensors)))


class FusionGraph(nn.Module):
    """A fusion model's inference with its warp fit done outside the graph.

    ``forward(range_image (B, 5, 64, W), mask (B, 64, W), image (B, 3, Hi, Wi), centers (B, N, 2),
    weights (B, N, 2), affine (B, 3, 2), offset (B, 1, 2), scale (B, 1, 1), valid (B,), visible (B, 64, W))
    -> logits``: the spline is rebuilt from its tensors and passed to the model's ``forward_fitted`` with the
    visibility in effect (:meth:`~fuseseg.models.FusionSegmenter.run_fitted`).
    """

    def __init__(self, model: FusionSegmenter) -> None:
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
        visible: Tensor,
    ) -> Tensor:
        field = PolyharmonicSpline.from_tensors(
            centers, weights, affine, offset, scale, valid, order=self.model.warp.order
        )
        return self.model.run_fitted(range_image, mask, image, field, visible, static_shapes=True)


def _segmenter(model: nn.Module) -> RangeSegmenter:
    if not callable(getattr(model, "inference_graph", None)):
        raise TypeError(f"Expected a fuseseg model (a RangeSegmenter), got {type(model).__name__}")
    return model  # type: ignore[return-value]


def inference_graph(model: nn.Module) -> nn.Module:
    """The model's graph for export (:meth:`~fuseseg.models.base.RangeSegmenter.inference_graph`), in its mode."""
    # The wrapper takes the model's mode: a fresh nn.Module starts in training mode, which exporters warn about.
    return _segmenter(model).inference_graph().train(model.training)


def input_names(model: nn.Module) -> list[str]:
    """Names of the graph inputs of :func:`inference_graph` (used for the ONNX inputs)."""
    return _segmenter(model).graph_input_names()


@torch.no_grad()
def graph_inputs(
    model: nn.Module,
    range_image: Tensor | Mapping[str, Any],
    mask: Tensor | None = None,
    image: Tensor | None = None,
    corr_range_xy: Tensor | None = None,
    corr_image_xy: Tensor | None = None,
    corr_mask: Tensor | None = None,
    **extra: Tensor,
) -> tuple[Tensor, ...]:
    """The positional inputs of ``inference_graph(model)`` for one batch; a fusion model's fit happens here.

    Args:
        model: a fuseseg model.
        range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask: the model contract's tensors, or a
            batch mapping as ``range_image``.
        **extra: the model's ``extra_input_keys`` (e.g. ``corr_depth`` and ``focal_px`` for
            ``warp_occlusion="drop"``).

    Returns:
        The tensors named by :func:`input_names`; for a fusion model ``(range_image, mask, image,
        *spline_tensors(fit), visible)``.
    """
    return _segmenter(model).graph_inputs(range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask, **extra)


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
