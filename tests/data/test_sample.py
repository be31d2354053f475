"""The sample schema and collate: shapes, dtypes, padding values, errors."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from fuseseg.data import IGNORE_INDEX, MODEL_INPUT_KEYS, collate
from fuseseg.data.sample import SAMPLE_KEYS, Sample, validate_sample

FakeSample = Callable[..., Sample]


class TestCollate:
    def test_shapes_and_dtypes(self, fake_sample: FakeSample) -> None:
        batch = collate([fake_sample(7, 3, name="a"), fake_sample(4, 5, name="b")])
        assert batch["range_image"].shape == (2, 5, 64, 16)
        assert batch["mask"].shape == (2, 64, 16) and batch["mask"].dtype == torch.bool
        assert batch["labels"].dtype == torch.int64 and batch["index"].shape == (2, 64, 16)
        assert batch["corr_range_xy"].shape == (2, 5, 2) and batch["corr_image_xy"].shape == (2, 5, 2)
        assert batch["corr_mask"].shape == (2, 5)
        assert batch["points"].shape == (2, 7, 4) and batch["point_labels"].shape == (2, 7)
        assert batch["point_pixel"].shape == (2, 7, 2) and batch["points_mask"].shape == (2, 7)
        assert batch["calibration"].shape == (2, 3, 4) and batch["calibration"].dtype == torch.float64
        assert batch["image_size"].tolist() == [[6, 10], [6, 10]]
        assert batch["name"] == ["a", "b"]

    def test_padding_values(self, fake_sample: FakeSample) -> None:
        a, b = fake_sample(7, 3), fake_sample(4, 5)
        batch = collate([a, b])
        assert batch["corr_mask"].tolist() == [[True] * 3 + [False] * 2, [True] * 5]
        assert torch.equal(batch["corr_range_xy"][0, :3], a["corr_range_xy"])
        assert torch.all(batch["corr_range_xy"][0, 3:] == 0)
        assert batch["points_mask"].tolist() == [[True] * 7, [True] * 4 + [False] * 3]
        assert torch.all(batch["point_labels"][1, 4:] == IGNORE_INDEX)
        assert torch.all(batch["point_pixel"][1, 4:] == -1)
        assert torch.equal(batch["points"][1, :4], b["points"])

    def test_images_of_different_size_are_padded_bottom_right(self, fake_sample: FakeSample) -> None:
        a, b = fake_sample(3, 2, image_hw=(6, 10)), fake_sample(3, 2, image_hw=(5, 12))
        batch = collate([a, b])
        assert batch["image"].shape == (2, 3, 6, 12)
        assert batch["image_size"].tolist() == [[6, 10], [5, 12]]
        assert torch.equal(batch["image"][0, :, :6, :10], a["image"])
        assert torch.all(batch["image"][0, :, :, 10:] == 0) and torch.all(batch["image"][1, :, 5:] == 0)

    def test_fusion_entries_are_padded_with_the_correspondences(self, fake_sample: FakeSample) -> None:
        a, b = fake_sample(7, 3), fake_sample(4, 5)
        batch = collate([a, b])
        for key in ("corr_depth", "corr_range"):
            assert batch[key].shape == (2, 5) and batch[key].dtype == torch.float32
            assert torch.equal(batch[key][0, :3], a[key]) and torch.all(batch[key][0, 3:] == 0)
        assert batch["focal_px"].shape == (2,) and batch["focal_px"].tolist() == [a["focal_px"], b["focal_px"]]

    def test_correspondence_entries_of_different_lengths_are_an_error(self, fake_sample: FakeSample) -> None:
        broken = dict(fake_sample(3, 4, name="odd"))
        broken["corr_depth"] = broken["corr_depth"][:2]
        with pytest.raises(ValueError, match=r"sample 1 \(odd\): its corr entries differ in length: .*'corr_depth': 2"):
            collate([fake_sample(3, 4), broken])  # type: ignore[list-item]

    def test_model_keys_present(self, fake_sample: FakeSample) -> None:
        batch = collate([fake_sample(3, 2)])
        kwargs = {k: batch[k] for k in MODEL_INPUT_KEYS}
        assert set(kwargs) == {"range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask"}

    def test_zero_correspondences(self, fake_sample: FakeSample) -> None:
        batch = collate([fake_sample(3, 0), fake_sample(2, 0)])
        # padded to one all-false entry, so that the spline fit has an axis to index
        assert batch["corr_mask"].tolist() == [[False], [False]] and batch["corr_range_xy"].shape == (2, 1, 2)

    def test_works_with_dataloader(self, fake_sample: FakeSample) -> None:
        samples = [fake_sample(i + 1, i) for i in range(5)]
        loader = torch.utils.data.DataLoader(samples, batch_size=2, collate_fn=collate)
        assert [b["range_image"].shape[0] for b in loader] == [2, 2, 1]

    def test_errors(self, fake_sample: FakeSample) -> None:
        with pytest.raises(ValueError, match="at least one sample"):
            collate([])
        with pytest.raises(ValueError, match="one shape"):
            collate([fake_sample(3, 2, width=16), fake_sample(3, 2, width=32)])
        broken = dict(fake_sample(3, 2))
        del broken["corr_mask"]
        with pytest.raises(KeyError, match="corr_mask"):
            collate([fake_sample(3, 2), broken])  # type: ignore[list-item]


class TestValidateSample:
    def test_accepts_fake(self, fake_sample: FakeSample) -> None:
        validate_sample(fake_sample(5, 4))

    @pytest.mark.parametrize("key", SAMPLE_KEYS)
    def test_missing_key(self, key: str, fake_sample: FakeSample) -> None:
        s = dict(fake_sample(5, 4))
        del s[key]
        with pytest.raises(KeyError, match=key):
            validate_sample(s)  # type: ignore[arg-type]

    def test_wrong_dtype_and_shape(self, fake_sample: FakeSample) -> None:
        s = fake_sample(5, 4)
        s["labels"] = s["labels"].to(torch.int32)
        with pytest.raises(TypeError, match="labels"):
            validate_sample(s)
        s = fake_sample(5, 4)
        s["corr_image_xy"] = torch.zeros(3, 2)
        with pytest.raises(ValueError, match="corr_image_xy"):
            validate_sample(s)

    def test_label_of_empty_pixel(self, fake_sample: FakeSample) -> None:
        s = fake_sample(5, 4)
        s["labels"][~s["mask"]] = 0
        with pytest.raises(ValueError, match="IGNORE_INDEX"):
            validate_sample(s)
