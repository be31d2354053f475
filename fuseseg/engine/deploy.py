"""``fuseseg export``: a trained model's inference graph as ONNX or a ``torch.export`` program, checked on a frame.

The example input is the bundled KITTI frame 000000 prepared as the model's configuration prepares its data
(``data.range_width``, ``data.image_scale``): shapes are static, so the graph is for that frame size. Every
registered model and any model of an import path exports the same way: the model says what its graph is
(:meth:`fuseseg.models.RangeSegmenter.inference_graph`); a fusion model's fit stays outside the graph and its
spline tensors are graph inputs (:mod:`fuseseg.models.export`). After writing, the file is loaded again (ONNX:
onnxruntime when installed) and run on the frame; the largest difference to the eager model is reported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from fuseseg.config import Config
from fuseseg.engine.atomic import atomic_path

__all__ = ["EXPORT_FORMATS", "export_model"]

#: ``onnx`` (opset >= 17, for onnxruntime and other runtimes) or ``program`` (``torch.export``'s ``.pt2``).
EXPORT_FORMATS = ("onnx", "program")


def export_model(model: nn.Module, cfg: Config, path: str | Path, fmt: str = "onnx", opset: int = 18) -> dict[str, Any]:
    """Export ``model`` (eval mode) for the frame size of ``cfg`` and check the written file against it.

    Args:
        model: a fuseseg model (registered or of an import path).
        cfg: its configuration (the data settings give the frame size).
        path: the file to write (written to a temporary file beside it, then renamed into place).
        fmt: one of :data:`EXPORT_FORMATS`.
        opset: the ONNX opset.

    Returns:
        ``{"path", "format", "inputs" (names), "max_abs_diff" (None when no runtime checked it)}``.

    Raises:
        ValueError: an unknown format, or a model that does not export (e.g. ``warp_mode="hybrid"``).
    """
    from fuseseg.engine.bench import bench_input
    from fuseseg.engine.modeling import model_inputs
    from fuseseg.models import export_onnx, export_program, graph_inputs, inference_graph
    from fuseseg.models.export import input_names

    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    model = model.eval()
    device = next(model.parameters()).device
    batch = model_inputs(bench_input(cfg.data.range_width, cfg.data.image_scale), device, model)
    args = graph_inputs(model, batch)
    with torch.no_grad():
        expected = inference_graph(model)(*args)
    path = Path(path)
    with atomic_path(path) as tmp:  # a killed export leaves the old file, and a name the next run cleans up
        if fmt == "onnx":
            export_onnx(model, tmp, args, opset=opset)
            got = _run_onnx(tmp, args)
        else:
            program = export_program(model, args)
            torch.export.save(program, tmp)
            with torch.no_grad():
                got = torch.export.load(tmp).module()(*args)
    diff = None if got is None else float((got.to(expected.dtype) - expected).abs().max())
    return {"path": path, "format": fmt, "inputs": input_names(model), "max_abs_diff": diff}


def _run_onnx(path: Path, args: tuple[torch.Tensor, ...]) -> torch.Tensor | None:
    try:
        import onnxruntime as ort
    except ImportError:  # the runtime is a dev extra; the export itself needs only torch and onnxscript
        return None
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {i.name: t.cpu().numpy() for i, t in zip(session.get_inputs(), args)}
    (logits,) = session.run(["logits"], feeds)
    return torch.from_numpy(logits)
