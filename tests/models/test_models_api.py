"""The public surface of fuseseg.models and its registry: removing or renaming a name fails here; every registered
model keeps the forward contract and exports."""

from __future__ import annotations

import importlib
import os
import pkgutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

import fuseseg.models as models
from fuseseg.contract import MODEL_INPUT_KEYS, PAPER_VARIANTS
from fuseseg.models import RangeSegmenter, build_model, get_model, list_models, register_model

ROOT = Path(__file__).resolve().parents[2]
MODULES = sorted(info.name for info in pkgutil.iter_modules(models.__path__))


def test_contract_names() -> None:
    from fuseseg.models import FuseSeg, MobileNetV2, SqueezeSeg, build_model  # the fixed public contract

    assert all(callable(obj) for obj in (FuseSeg, MobileNetV2, SqueezeSeg, build_model))
    assert models.MODEL_NAMES == PAPER_VARIANTS == ("sqseg", "sqseg_rgb", "fuseseg_rrgb", "fuseseg")
    assert set(PAPER_VARIANTS) <= set(list_models())


def test_all_is_complete_and_resolves() -> None:
    assert sorted(models.__all__) == sorted(set(models.__all__))
    for name in models.__all__:
        assert getattr(models, name) is not None, name
    expected = {"SqueezeSeg", "MobileNetV2", "FuseSeg", "build_model", "SegmentationLoss", "export_onnx"}
    assert expected | {"register_model", "list_models", "RangeSegmenter", "FusionInputs", "fit_warp"} <= set(
        models.__all__
    )


@pytest.mark.parametrize("module", MODULES)
def test_every_module_declares_all(module: str) -> None:
    mod = importlib.import_module(f"fuseseg.models.{module}")
    assert isinstance(mod.__all__, list) and all(hasattr(mod, n) for n in mod.__all__)
    assert mod.__doc__ and len(mod.__doc__) > 40


def test_no_torchvision_dependency() -> None:
    assert "torchvision" not in sys.modules


def _build(name: str) -> RangeSegmenter:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # MobileNetV2 without ImageNet weights warns
        entry = get_model(name)
        small = {"num_control_points": 8} if "num_control_points" in entry.arguments else {}
        return entry.build(**small).eval()


def _inputs(model: RangeSegmenter) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(1, 200, 2, generator=g) * torch.tensor([64.0, 64.0])
    batch = {
        "range_image": torch.randn(1, 5, 64, 64, generator=g),
        "mask": torch.rand(1, 64, 64, generator=g) > 0.1,
        "image": torch.rand(1, 3, 64, 96, generator=g),
        "corr_range_xy": xy,
        "corr_image_xy": xy * torch.tensor([1.5, 1.0]),
        "corr_mask": torch.ones(1, 200, dtype=torch.bool),
        "corr_depth": torch.rand(1, 200, generator=g) * 20 + 2,
        "corr_range": torch.rand(1, 200, generator=g) * 20 + 2,
        "focal_px": torch.tensor([300.0]),
    }
    return {k: batch[k] for k in model.input_keys}


@pytest.mark.parametrize("name", list_models())
class TestEveryRegisteredModel:
    """What the application relies on, for every name of the registry (a newly registered model included)."""

    def test_forward_contract(self, name: str) -> None:
        model = _build(name)
        assert isinstance(model, RangeSegmenter)
        assert model.input_keys[: len(MODEL_INPUT_KEYS)] == MODEL_INPUT_KEYS
        inputs = _inputs(model)
        with torch.no_grad():
            by_keywords = model(**inputs)
            by_batch = model(inputs)
        assert by_keywords.shape == (1, 4, 64, 64) and torch.isfinite(by_keywords).all()
        torch.testing.assert_close(by_batch, by_keywords, rtol=0, atol=0)

    def test_inference_graph_equals_model(self, name: str) -> None:
        model = _build(name)
        inputs = _inputs(model)
        args = models.graph_inputs(model, inputs)
        assert len(args) == len(models.export.input_names(model))
        with torch.no_grad():
            torch.testing.assert_close(models.inference_graph(model)(*args), model(inputs), rtol=0, atol=0)


class TestRegistry:
    def test_sorted_names_and_fixed_arguments(self) -> None:
        assert list_models() == sorted(list_models())
        assert get_model("sqseg_rgb").fixed == {"point_colors": True}
        assert "point_colors" not in get_model("sqseg_rgb").arguments
        assert "num_control_points" in get_model("fuseseg").arguments

    def test_register_and_build(self, monkeypatch: pytest.MonkeyPatch) -> None:
        from fuseseg.models import registry

        monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))  # leave the real one as it was

        @register_model("tiny_test_model", num_classes=4)
        class Tiny(RangeSegmenter):
            def __init__(self, num_classes: int, width: int = 2) -> None:
                super().__init__()
                self.head = torch.nn.Conv2d(5, num_classes, 1)
                self.width = width

            def segment_inputs(self, inputs):
                return self.head(inputs.range_image)

        assert "tiny_test_model" in list_models()
        assert build_model("tiny_test_model", width=3).width == 3
        with pytest.raises(TypeError, match=r"model 'tiny_test_model' got unexpected arguments \['num_classes'\]"):
            build_model("tiny_test_model", num_classes=5)
        with pytest.raises(ValueError, match="already registered"):
            register_model("tiny_test_model")(torch.nn.Linear)

    def test_import_path(self) -> None:
        assert type(build_model("fuseseg.models.squeezeseg:SqueezeSeg", crf=False)) is models.SqueezeSeg
        with pytest.raises(ValueError, match="cannot import 'no_such_package.models'"):
            get_model("no_such_package.models:Net")
        with pytest.raises(ValueError, match="has no attribute 'Nope'"):
            get_model("fuseseg.models:Nope")
        with pytest.raises(TypeError, match="built a dict, expected a torch.nn.Module"):
            build_model("builtins:dict")
        with pytest.raises(ValueError, match="Unknown model 'squeezeseg'.* or an import path"):
            get_model("squeezeseg")

    def test_a_new_file_in_the_package_registers_itself(self, tmp_path: Path) -> None:
        """Adding a model is one file: a module in fuseseg/models/ with @register_model, listed nowhere else.

        Run in a fresh interpreter with a folder added to the package's path, so that the real tree stays as it is.
        """
        (tmp_path / "twolevel_registered.py").write_text(
            "from fuseseg.models import register_model\n"
            "from my_fusion.models import TwoLevelFusion\n"
            "register_model('twolevel')(TwoLevelFusion)\n"
        )
        code = (
            "import sys, fuseseg.models as m\n"
            f"m.__path__.append({str(tmp_path)!r})\n"
            "from fuseseg.config import load_config\n"
            "from fuseseg.engine.modeling import build_from_config\n"
            "cfg = load_config(overrides=['model.variant=twolevel', 'model.num_control_points=8'])\n"
            "print(m.list_models(), type(build_from_config(cfg.model)).__name__)\n"
        )
        env = {**os.environ, "PYTHONPATH": str(ROOT / "tests" / "plugin")}
        out = subprocess.run(
            [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stderr
        assert "'twolevel'" in out.stdout and out.stdout.strip().endswith("TwoLevelFusion")


class TestRangeSegmenterBase:
    """What a subclass declares is what the application passes and what the base checks."""

    @staticmethod
    def _batch() -> dict[str, torch.Tensor]:
        xy = torch.rand(1, 20, 2) * 32
        return {
            "range_image": torch.rand(1, 5, 64, 32),
            "mask": torch.ones(1, 64, 32, dtype=torch.bool),
            "image": torch.rand(1, 3, 40, 60),
            "corr_range_xy": xy,
            "corr_image_xy": xy,
            "corr_mask": torch.ones(1, 20, dtype=torch.bool),
            "calibration": torch.eye(3, 4, dtype=torch.float64)[None],
            "labels": torch.zeros(1, 64, 32, dtype=torch.int64),
        }

    def test_needs_calibration_brings_the_batch_calibration(self) -> None:
        from fuseseg.engine.modeling import model_inputs

        seen = {}

        class WithCamera(RangeSegmenter):
            needs_calibration = True

            def segment_inputs(self, inputs):
                seen.update(inputs.extra)
                return inputs.range_image[:, :4]

        model = WithCamera()
        inputs = model_inputs(self._batch(), torch.device("cpu"), model)
        assert set(inputs) == {*MODEL_INPUT_KEYS, "calibration"}  # not the labels: only what the model reads
        model(**inputs)
        assert torch.equal(seen["calibration"], self._batch()["calibration"])
        with pytest.raises(KeyError, match=r"the batch lacks \['calibration'\], which WithCamera reads"):
            model_inputs({k: v for k, v in self._batch().items() if k != "calibration"}, torch.device("cpu"), model)

    def test_checks_name_the_argument(self) -> None:
        class NeedsImage(RangeSegmenter):
            needs_image = True
            min_image_size = 50

            def segment_inputs(self, inputs):
                return inputs.range_image[:, :4]

        model, batch = NeedsImage(), self._batch()
        with pytest.raises(
            ValueError, match=r"image is too small for the RGB branch: expected .* >= 50. Got \(40, 60\)"
        ):
            model(batch)
        with pytest.raises(ValueError, match="image is required by this model"):
            model(batch["range_image"], batch["mask"])
        with pytest.raises(TypeError, match=r"unexpected keyword arguments \['calibration'\]"):
            model(batch["range_image"], calibration=batch["calibration"])
        with pytest.raises(TypeError, match="Pass either a batch mapping or tensors, not both"):
            model(batch, batch["mask"])
        with pytest.raises(ValueError, match=r"Invalid shape for image, expected Bx3xHixWi. Got \(1, 4, 40, 60\)"):
            model({**batch, "image": torch.rand(1, 4, 40, 60)})
        with pytest.raises(ValueError, match="image has batch size 2, expected 1"):
            model({**batch, "image": torch.rand(2, 3, 60, 60)})
