"""torch.export and ONNX (opset >= 17) of sqseg and fuseseg inference, split at the spline fit; onnxruntime
matches PyTorch to 1e-4 on the real KITTI frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from fuseseg.models import build_model, export_onnx, export_program, graph_inputs, inference_graph
from fuseseg.models.export import SPLINE_TENSOR_NAMES, input_names

# torch's own exporter internals raise this deprecation; it is not ours to fix.
pytestmark = pytest.mark.filterwarnings("ignore:.*LeafSpec.*:FutureWarning")

INPUTS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")


@pytest.fixture(scope="module")
def models(kitti_batch: dict, calibrate) -> dict[str, torch.nn.Module]:
    inputs = {k: kitti_batch[k] for k in INPUTS}
    return {
        "sqseg": build_model("sqseg").eval(),
        # Calibrated BatchNorm statistics so that the RGB path moves the logits (see conftest.calibrate_batchnorm).
        "fuseseg": calibrate(build_model("fuseseg"), **inputs),
    }


@pytest.fixture(scope="module")
def graph_args(models: dict, kitti_batch: dict) -> dict[str, tuple[torch.Tensor, ...]]:
    inputs = [kitti_batch[k] for k in INPUTS]
    return {name: graph_inputs(model, *inputs) for name, model in models.items()}


@pytest.mark.parametrize("name", ["sqseg", "fuseseg"])
class TestExport:
    def test_graph_equals_model(self, name: str, models: dict, graph_args: dict, kitti_batch: dict) -> None:
        with torch.no_grad():
            eager = models[name](**{k: kitti_batch[k] for k in INPUTS})
            graph = inference_graph(models[name])(*graph_args[name])
        torch.testing.assert_close(graph, eager, rtol=0, atol=0)

    def test_torch_export(self, name: str, models: dict, graph_args: dict) -> None:
        program = export_program(models[name], graph_args[name])
        with torch.no_grad():
            expected = inference_graph(models[name])(*graph_args[name])
            got = program.module()(*graph_args[name])
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
        ops = {str(n.target) for n in program.graph.nodes if n.op == "call_function"}
        assert not any("linalg" in op or "lu_" in op for op in ops)  # the fit stayed outside

    def test_onnx_runtime(self, name: str, models: dict, graph_args: dict, tmp_path: Path) -> None:
        path = export_onnx(models[name], tmp_path / f"{name}.onnx", graph_args[name], opset=18)
        proto = onnx.load(str(path))
        assert proto.opset_import[0].version >= 17
        assert [i.name for i in proto.graph.input] == input_names(models[name])
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        feeds = {i.name: t.numpy() for i, t in zip(session.get_inputs(), graph_args[name])}
        (logits,) = session.run(["logits"], feeds)
        with torch.no_grad():
            expected = inference_graph(models[name])(*graph_args[name]).numpy()
        assert logits.shape == (1, 4, 64, 512)
        np.testing.assert_allclose(logits, expected, rtol=1e-4, atol=1e-4)


def test_fuseseg_graph_takes_the_fitted_spline(models: dict, graph_args: dict) -> None:
    model = models["fuseseg"]
    names = input_names(model)
    assert names[3:-1] == list(SPLINE_TENSOR_NAMES) and names[-1] == "visible"
    shapes = {n: tuple(t.shape) for n, t in zip(names, graph_args["fuseseg"])}
    assert shapes["visible"] == (1, 64, 512) and graph_args["fuseseg"][-1].dtype == torch.bool
    assert shapes["centers"] == (1, 48, 2) and shapes["weights"] == (1, 48, 2) and shapes["affine"] == (1, 3, 2)
    assert shapes["offset"] == (1, 1, 2) and shapes["scale"] == (1, 1, 1) and shapes["valid"] == (1,)


def test_export_errors(models: dict, graph_args: dict, tmp_path: Path) -> None:
    model = build_model("sqseg")  # training mode
    with pytest.raises(ValueError, match="eval"):
        export_program(model, graph_args["sqseg"])
    with pytest.raises(ValueError, match="opset must be >= 17"):
        export_onnx(models["sqseg"], tmp_path / "x.onnx", graph_args["sqseg"], opset=16)
    with pytest.raises(TypeError, match=r"Expected a fuseseg model \(a RangeSegmenter\), got Linear"):
        inference_graph(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="image is required by this model"):
        graph_inputs(models["fuseseg"], *graph_args["sqseg"])


def test_warp_options_export(kitti_batch: dict, calibrate) -> None:
    """The edge-aware sampler and occlusion dropping change only the fit: their graph equals the eager model (and
    its fit is not the paper's); the hybrid's field does not fit in the graph, so it is refused."""
    inputs = {k: kitti_batch[k] for k in INPUTS}
    extra = {k: kitti_batch[k] for k in ("corr_range", "corr_depth", "focal_px")}
    model = calibrate(build_model("fuseseg", warp_sampler="edge_aware", warp_occlusion="drop"), **inputs, **extra)
    args = graph_inputs(model, *inputs.values(), **extra)
    with torch.no_grad():
        eager = model(**inputs, **extra)
        graph = inference_graph(model)(*args)
    torch.testing.assert_close(graph, eager, rtol=0, atol=0)
    assert torch.equal(torch.stack(graph_inputs(model, kitti_batch)[3:5]), torch.stack(args[3:5]))  # a batch works
    paper = graph_inputs(build_model("fuseseg").eval(), *inputs.values())
    assert not torch.equal(args[3], paper[3])  # the control points (centers) differ from the paper's
    with pytest.raises(ValueError, match="warp_occlusion='drop' needs the camera depth"):
        graph_inputs(model, *inputs.values(), corr_range=extra["corr_range"])
    hybrid = build_model("fuseseg", warp_mode="hybrid").eval()
    with pytest.raises(ValueError, match="warp_mode='hybrid' does not export"):
        graph_inputs(hybrid, *inputs.values())
    with pytest.raises(ValueError, match="warp_mode='hybrid' does not export"):
        inference_graph(hybrid)


def test_fuseseg_graph_masks_with_its_visibility_input(models: dict, graph_args: dict) -> None:
    """The graph's ``visible`` input is what zeroes the RGB features: all true, the logits change."""
    args = list(graph_args["fuseseg"])
    with torch.no_grad():
        masked = inference_graph(models["fuseseg"])(*args)
        args[-1] = torch.ones_like(args[-1])
        unmasked = inference_graph(models["fuseseg"])(*args)
    assert not torch.equal(masked, unmasked)


def test_rgb_crop_exports_uncropped(kitti_batch: dict, calibrate) -> None:
    """An ``rgb_crop=True`` model's graph has static shapes: it computes what the same model without the crop does."""
    inputs = [kitti_batch[k] for k in INPUTS]
    model = calibrate(build_model("fuseseg", rgb_crop=True), *inputs)
    args = graph_inputs(model, *inputs)
    program = export_program(model, args)
    with torch.no_grad():
        got = program.module()(*args)
        model.rgb_crop = False
        uncropped = model(*inputs)
    torch.testing.assert_close(got, uncropped, rtol=1e-5, atol=1e-5)
