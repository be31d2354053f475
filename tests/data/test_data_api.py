"""The public surface of fuseseg.data: removing or renaming a name fails here."""

from __future__ import annotations

import fuseseg.data as data


def test_public_names() -> None:
    expected = {"KittiObjectDataset", "KittiRawDataset", "SqueezeSegNpyDataset", "SyntheticScenes", "collate"}
    assert expected <= set(data.__all__)
    for name in data.__all__:
        assert getattr(data, name) is not None, name


def test_constants() -> None:
    assert data.IGNORE_INDEX == -1 and data.NUM_CLASSES == 4
    assert data.CLASS_NAMES == ("unknown", "car", "pedestrian", "cyclist")
    assert data.MODEL_INPUT_KEYS == ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")


def test_one_class_list_everywhere() -> None:
    """The data, the models, the metrics and the pictures read the contract's names: they cannot disagree."""
    from fuseseg import contract
    from fuseseg.engine import metrics
    from fuseseg.models import CLASS_NAMES as MODEL_CLASS_NAMES

    for names in (data.CLASS_NAMES, MODEL_CLASS_NAMES, metrics.CLASS_NAMES):
        assert names is contract.CLASS_NAMES
    assert data.MODEL_INPUT_KEYS is contract.MODEL_INPUT_KEYS
