"""SqueezeSegNpyDataset on the two bundled SqueezeSeg frames, and its handling of malformed files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fuseseg.data import IGNORE_INDEX, KittiObjectDataset, SqueezeSegNpyDataset, collate
from fuseseg.data.sample import validate_sample
from fuseseg_geo import samples


@pytest.fixture(scope="module")
def dataset() -> SqueezeSegNpyDataset:
    return SqueezeSegNpyDataset(samples.squeezeseg_npy_dir())


class TestBundledFrames:
    def test_schema_and_channels(self, dataset: SqueezeSegNpyDataset) -> None:
        assert len(dataset) == 2
        for i, path in enumerate(samples.squeezeseg_npy_files()):
            raw = torch.from_numpy(np.load(path))
            s = dataset[i]
            validate_sample(s)
            assert s["name"] == path.stem
            mask = raw[..., 4] > 0
            assert torch.equal(s["mask"], mask)
            # x, y, z, intensity, range, label -> x, y, z, range, intensity
            for ours, theirs in enumerate([0, 1, 2, 4, 3]):
                assert torch.equal(s["range_image"][ours], raw[..., theirs])
            assert torch.equal(s["labels"][mask], raw[..., 5][mask].long())
            assert bool((s["labels"][~mask] == IGNORE_INDEX).all())
            counts = torch.bincount(s["labels"][mask], minlength=4).tolist()
            print(f"{path.stem}: {int(mask.sum())} valid pixels, labels per class {counts}")

    def test_points_and_index_maps(self, dataset: SqueezeSegNpyDataset) -> None:
        s = dataset[0]
        n = int(s["mask"].sum())
        assert s["points"].shape == (n, 4) and s["point_labels"].shape == (n,)
        assert torch.equal(s["index"][s["mask"]], torch.arange(n))
        assert torch.equal(s["point_pixel"], torch.nonzero(s["mask"]))
        rows, cols = s["point_pixel"].unbind(1)
        assert torch.equal(s["points"][:, :3], s["range_image"][:3, rows, cols].T)
        assert torch.equal(s["points"][:, 3], s["range_image"][4, rows, cols])
        assert torch.equal(s["point_labels"], s["labels"][rows, cols])

    def test_no_camera_fields(self, dataset: SqueezeSegNpyDataset) -> None:
        s = dataset[1]
        assert s["image"].shape == (3, 375, 1242) and not bool(s["image"].any())
        assert s["corr_range_xy"].shape == (0, 2) and s["corr_mask"].shape == (0,)
        assert not bool(s["calibration"].any())
        small = SqueezeSegNpyDataset(samples.squeezeseg_npy_dir(), image_size=(1, 1))[0]
        assert small["image"].shape == (3, 1, 1)

    def test_collates_with_a_camera_source(self, dataset: SqueezeSegNpyDataset, kitti_root: Path) -> None:
        batch = collate([dataset[0], KittiObjectDataset(kitti_root, ["000001"])[0]])
        assert batch["corr_mask"][0].sum() == 0 and batch["corr_mask"][1].all()
        assert batch["range_image"].shape == (2, 5, 64, 512)

    def test_names_and_file_lists(self) -> None:
        name = samples.squeezeseg_npy_files()[1].stem
        data = SqueezeSegNpyDataset(samples.squeezeseg_npy_dir(), [name])
        assert len(data) == 1 and data[0]["name"] == name
        assert len(SqueezeSegNpyDataset(samples.squeezeseg_npy_files())) == 2


class TestBadInput:
    def _write(self, tmp_path: Path, array: np.ndarray, name: str = "f") -> Path:
        path = tmp_path / f"{name}.npy"
        np.save(path, array)
        return path

    def test_missing(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="SqueezeSeg folder not found"):
            SqueezeSegNpyDataset(tmp_path / "absent")
        with pytest.raises(FileNotFoundError, match=r"no \.npy frames"):
            SqueezeSegNpyDataset(tmp_path)
        with pytest.raises(FileNotFoundError, match=r"2 SqueezeSeg frame\(s\) missing: .*a\.npy, .*b\.npy"):
            SqueezeSegNpyDataset(samples.squeezeseg_npy_dir(), ["a", "b"])
        with pytest.raises(ValueError, match="either a folder and names"):
            SqueezeSegNpyDataset(samples.squeezeseg_npy_files(), ["a"])

    def test_wrong_shape(self, tmp_path: Path) -> None:
        path = self._write(tmp_path, np.zeros((64, 512, 5), dtype=np.float32))
        with pytest.raises(ValueError, match=r"f\.npy: expected an array of shape \(64, 512, 6\).*got \(64, 512, 5\)"):
            SqueezeSegNpyDataset([path])[0]

    def test_not_npy(self, tmp_path: Path) -> None:
        path = tmp_path / "f.npy"
        path.write_bytes(b"garbage")
        with pytest.raises(ValueError, match=r"f\.npy: cannot be read"):
            SqueezeSegNpyDataset([path])[0]

    def test_bad_labels(self, tmp_path: Path) -> None:
        array = np.zeros((64, 512, 6), dtype=np.float32)
        array[3, 4] = [10.0, 0.0, -1.0, 0.3, 10.05, 7.0]
        with pytest.raises(ValueError, match=r"labels of valid pixels must be integers 0..3, got \[7.0\]"):
            SqueezeSegNpyDataset([self._write(tmp_path, array)])[0]
        array[3, 4, 5] = 1.5
        with pytest.raises(ValueError, match=r"got \[1\.5\]"):
            SqueezeSegNpyDataset([self._write(tmp_path, array)])[0]
        array[3, 4, 4] = 0.0  # an empty pixel's label is not checked
        assert not bool(SqueezeSegNpyDataset([self._write(tmp_path, array)])[0]["mask"].any())

    def test_non_finite_pixel_is_empty(self, tmp_path: Path) -> None:
        array = np.zeros((64, 512, 6), dtype=np.float32)
        array[0, 0] = [10.0, 0.0, -1.0, 0.3, 10.05, 1.0]
        array[0, 1] = [np.nan, 0.0, -1.0, 0.3, 10.05, 1.0]
        s = SqueezeSegNpyDataset([self._write(tmp_path, array)])[0]
        validate_sample(s)
        assert s["mask"].sum() == 1 and bool(s["mask"][0, 0]) and bool(torch.isfinite(s["range_image"]).all())
