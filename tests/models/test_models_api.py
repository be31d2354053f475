"""The public surface of fuseseg.models: removing or renaming a name fails here."""

from __future__ import annotations

import importlib

import pytest

import fuseseg.models as models

MODULES = [
    "_checks",
    "crf",
    "export",
    "factory",
    "fire",
    "fuseseg",
    "loss",
    "mobilenetv2",
    "point_colors",
    "squeezeseg",
]


def test_contract_names() -> None:
    from fuseseg.models import FuseSeg, MobileNetV2, SqueezeSeg, build_model  # the fixed public contract

    assert all(callable(obj) for obj in (FuseSeg, MobileNetV2, SqueezeSeg, build_model))
    assert models.MODEL_NAMES == ("sqseg", "sqseg_rgb", "fuseseg_rrgb", "fuseseg")


def test_all_is_complete_and_resolves() -> None:
    assert sorted(models.__all__) == sorted(set(models.__all__))
    for name in models.__all__:
        assert getattr(models, name) is not None, name
    assert {"SqueezeSeg", "MobileNetV2", "FuseSeg", "build_model", "SegmentationLoss", "export_onnx"} <= set(
        models.__all__
    )


@pytest.mark.parametrize("module", MODULES)
def test_every_module_declares_all(module: str) -> None:
    mod = importlib.import_module(f"fuseseg.models.{module}")
    assert isinstance(mod.__all__, list) and all(hasattr(mod, n) for n in mod.__all__)
    assert mod.__doc__ and len(mod.__doc__) > 40


def test_no_torchvision_dependency() -> None:
    import sys

    assert "torchvision" not in sys.modules
