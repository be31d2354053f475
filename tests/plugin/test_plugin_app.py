"""Your own model through the whole application: ``my_fusion.models:TwoLevelFusion`` (defined in this folder, named
nowhere in the package) is trained by ``fuseseg train``, evaluated, run by ``infer`` on a real KITTI frame,
exported to ONNX and benchmarked, by its import path alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fuseseg.cli import main
from fuseseg.engine.checkpoint import load_checkpoint
from fuseseg.engine.demo import quick_overrides
from fuseseg_geo import samples

HERE = Path(__file__).resolve().parent
VARIANT = "my_fusion.models:TwoLevelFusion"
KITTI = samples.kitti_object_root() / "training"
# The model's own setting goes through model.options; the warp keys reach it because it takes them.
MODEL = [
    "model.variant=" + VARIANT,
    "model.num_control_points=8",
    "model.warp_occlusion=drop",
    "model.options={width: 8}",
]


@pytest.fixture
def user_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """What ``PYTHONPATH=tests/plugin`` (or installing the user's package) does."""
    monkeypatch.syspath_prepend(str(HERE))


def test_own_model_through_the_app(
    user_path: None, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    run = tmp_path / "run"
    # The demo preset switches SqueezeSeg's CRF off; this model has none, so the key goes back to its default
    # (a changed key that the model does not take is an error, never silently unused).
    sets = [*quick_overrides(), *MODEL, "model.crf=true", "train.progress=false", f"train.out_dir={run}"]
    assert main(["train", "--config", "demo", *(arg for s in sets for arg in ("--set", s))]) == 0
    checkpoint = load_checkpoint(run / "last.pt")
    assert checkpoint["variant"] == VARIANT and checkpoint["step"] == 2
    assert checkpoint["config"]["model"]["options"] == {"width": 8}
    assert any(key.startswith("down2.") for key in checkpoint["model"])  # the plug-in's own modules were trained
    capsys.readouterr()

    assert main(["evaluate", "--checkpoint", str(run / "last.pt"), "--out", str(tmp_path / "eval")]) == 0
    evaluation = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert "my_fusion.models:TwoLevelFusion" in json.dumps(evaluation)

    frame = ["--velodyne", str(KITTI / "velodyne" / "000000.bin"), "--image", str(KITTI / "image_2" / "000000.png"),
             "--calib", str(KITTI / "calib" / "000000.txt")]  # fmt: skip
    assert main(["infer", "--checkpoint", str(run / "last.pt"), *frame, "--out", str(tmp_path / "pred")]) == 0
    labels = np.load(tmp_path / "pred" / "000000.label.npy")
    points = np.fromfile(KITTI / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    assert labels.shape == (points.shape[0],) and labels.dtype == np.int64 and set(labels.tolist()) <= {0, 1, 2, 3}
    capsys.readouterr()

    onnx_path = tmp_path / "mine.onnx"
    assert main(["export", "--checkpoint", str(run / "last.pt"), "--out", str(onnx_path)]) == 0
    out = capsys.readouterr().out
    assert onnx_path.is_file() and "inputs range_image, mask, image, centers, weights" in out
    difference = float(out.rsplit("KITTI 000000: ", 1)[1].rstrip(")\n"))  # onnxruntime against PyTorch
    assert difference < 1e-4

    bench = ["bench", "--variants", VARIANT, "--control-points", "", "--repeats", "1", "--warmup", "0",
             "--range-width", "32", "--image-scale", "0.125", "--out", str(tmp_path / "bench")]  # fmt: skip
    assert main(bench) == 0
    rows = json.loads((tmp_path / "bench" / "bench.json").read_text())["rows"]
    assert [(r["variant"], r["num_control_points"]) for r in rows] == [(VARIANT, 48)]


def test_unknown_import_path_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--set", "model.variant=no_such_package.models:Net", "--print-config"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fuseseg train: error: model.variant: ") and "cannot import 'no_such_package.models'" in err
