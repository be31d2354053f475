"""Paired horizontal flip (exactly the correspondences of the flipped data) and seeded kornia colour jitter."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import kornia.augmentation
import pytest
import torch

from fuseseg.data import KittiObjectDataset
from fuseseg.data.kitti_io import read_image, read_velodyne
from fuseseg.data.sample import Sample, build_sample, validate_sample
from fuseseg.data.transforms import (
    ColorJitter,
    PairedAugmentation,
    RandomHorizontalFlip,
    hflip_projection,
    hflip_sample,
)
from fuseseg_geo import LidarCameraCalibration, RangeProjector, beam_ids_from_scan_order

FakeSample = Callable[..., Sample]


def _on_column_boundary(points: torch.Tensor, width: int = 512) -> torch.Tensor:
    """Points whose azimuth falls exactly on a column edge (x == |y| at +-45 deg, y == 0 at the centre).

    The columns are half-open, [c, c + 1), so such a point's mirror lands one column off its mirrored column;
    KITTI's millimetre coordinates put a handful of points exactly there.
    """
    xyz = points[:, :3].double()
    bins = (math.radians(45.0) - torch.atan2(xyz[:, 1], xyz[:, 0])) / math.radians(90.0) * width
    return bins == torch.floor(bins)


@pytest.fixture(scope="module", params=["000000", "000001"])
def frame(request: pytest.FixtureRequest, kitti_root: Path):
    training = kitti_root / "training"
    points = read_velodyne(training / "velodyne" / f"{request.param}.bin")
    beams = beam_ids_from_scan_order(points)
    keep = ~_on_column_boundary(points)
    print(f"frame {request.param}: {int((~keep).sum())} points exactly on a column edge left out")
    calib = LidarCameraCalibration.from_kitti_object(training / "calib" / f"{request.param}.txt")
    image = read_image(training / "image_2" / f"{request.param}.png")
    labels = torch.randint(0, 4, (int(keep.sum()),), generator=torch.Generator().manual_seed(0))
    return points[keep], beams[keep], labels, calib, image


class TestHorizontalFlip:
    def test_equals_the_flipped_data(self, frame) -> None:
        points, beams, labels, calib, image = frame
        projector = RangeProjector()
        sample = build_sample(points, labels, image, calib, projector=projector, name="f", beam_ids=beams)
        flipped = hflip_sample(sample)
        validate_sample(flipped)

        mirrored = points.clone()
        mirrored[:, 1] = -mirrored[:, 1]
        # Beam ids belong to the sensor, not to the azimuth: mirroring keeps them.
        expected = build_sample(
            mirrored,
            labels,
            image.flip(-1),
            calib.hflip(image.shape[-1]),
            projector=projector,
            name="f",
            beam_ids=beams,
        )
        for key in ("range_image", "mask", "labels", "index", "image", "points", "point_labels", "point_pixel"):
            assert torch.equal(flipped[key], expected[key]), key
        assert torch.equal(flipped["corr_range_xy"], expected["corr_range_xy"])
        assert torch.equal(flipped["corr_mask"], expected["corr_mask"])
        assert torch.allclose(flipped["corr_image_xy"], expected["corr_image_xy"], atol=1e-3)
        assert torch.allclose(flipped["calibration"], expected["calibration"], atol=1e-9)

    def test_correspondences_keep_their_colour(self, frame) -> None:
        points, beams, labels, calib, image = frame
        sample = build_sample(points, labels, image, calib, projector=RangeProjector(), name="f", beam_ids=beams)
        flipped = hflip_sample(sample)

        def colours(s: Sample) -> torch.Tensor:
            u, v = torch.floor(s["corr_image_xy"]).long().unbind(1)
            c, r = torch.floor(s["corr_range_xy"]).long().unbind(1)
            order = torch.argsort(s["index"][r, c])  # compare per point, not per position
            return s["image"][:, v, u].T[order]

        same = (colours(sample) == colours(flipped)).all(1).float().mean()
        assert same > 0.999  # float32 rounding may move a point across a pixel edge

    def test_twice_is_identity(self, frame) -> None:
        points, beams, labels, calib, image = frame
        sample = build_sample(points, labels, image, calib, projector=RangeProjector(), name="f", beam_ids=beams)
        back = hflip_sample(hflip_sample(sample))
        for key in ("range_image", "mask", "index", "image", "points", "point_pixel", "corr_range_xy"):
            assert torch.equal(back[key], sample[key]), key
        assert torch.allclose(back["corr_image_xy"], sample["corr_image_xy"], atol=1e-4)
        assert torch.allclose(back["calibration"], sample["calibration"])

    def test_projection_matches_the_calibration_flip(self, frame) -> None:
        *_, calib, image = frame
        width = image.shape[-1]
        assert torch.allclose(hflip_projection(calib.projection, width), calib.hflip(width).projection)

    def test_random_flip_probability_seed_and_switch(self, fake_sample: FakeSample) -> None:
        names = [f"{i:06d}" for i in range(200)]
        samples = [fake_sample(5, 3, name=n) for n in names]
        flip = RandomHorizontalFlip(0.5, seed=3)

        def flipped(aug: RandomHorizontalFlip) -> list[bool]:
            return [not torch.equal(aug(s)["mask"], s["mask"]) for s in samples]

        first = flipped(flip)
        assert 70 < sum(first) < 130
        assert first == flipped(RandomHorizontalFlip(0.5, seed=3))  # same seed, same draws
        assert first != flipped(RandomHorizontalFlip(0.5, seed=4))
        flip.set_epoch(1)
        assert first != flipped(flip)
        assert not any(flipped(RandomHorizontalFlip(1.0, enabled=False)))
        assert all(flipped(RandomHorizontalFlip(1.0))) and not any(flipped(RandomHorizontalFlip(0.0)))
        with pytest.raises(ValueError, match="p must"):
            RandomHorizontalFlip(1.5)


class TestColorJitter:
    def test_uses_kornia_and_changes_only_the_image(self, fake_sample: FakeSample) -> None:
        jitter = ColorJitter(0.2, 0.2, 0.2, seed=0)
        assert isinstance(jitter.jitter, kornia.augmentation.ColorJitter)
        sample = fake_sample(5, 3, image_hw=(32, 48))
        out = jitter(sample)
        assert not torch.equal(out["image"], sample["image"])
        assert float(out["image"].min()) >= 0.0 and float(out["image"].max()) <= 1.0
        assert float((out["image"] - sample["image"]).abs().mean()) < 0.2  # slight
        for key in sample:
            if key != "image":
                assert out[key] is sample[key], key

    def test_seeded_and_switchable(self, fake_sample: FakeSample) -> None:
        sample = fake_sample(5, 3, image_hw=(16, 16), name="a")
        a = ColorJitter(0.3, 0.3, 0.3, seed=1)(sample)["image"]
        torch.rand(10)  # the global generator state must not matter
        assert torch.equal(a, ColorJitter(0.3, 0.3, 0.3, seed=1)(sample)["image"])
        assert not torch.equal(a, ColorJitter(0.3, 0.3, 0.3, seed=2)(sample)["image"])
        state = torch.random.get_rng_state()
        ColorJitter(seed=5)(sample)
        assert torch.equal(torch.random.get_rng_state(), state)  # the global generator is left alone
        assert ColorJitter(enabled=False)(sample) is sample

    def test_brightness_alone_scales(self, fake_sample: FakeSample) -> None:
        sample = fake_sample(5, 3, image_hw=(16, 16))
        sample["image"] = sample["image"] * 0.5  # stay clear of the clamp at 1
        out = ColorJitter(brightness=0.4, contrast=0.0, saturation=0.0, seed=0)(sample)["image"]
        ratio = out / sample["image"].clamp_min(1e-6)
        assert float(ratio.std()) < 1e-4 and 0.6 <= float(ratio.mean()) <= 1.4

    def test_argument_check(self) -> None:
        with pytest.raises(ValueError, match="saturation"):
            ColorJitter(saturation=1.5)


class TestPairedAugmentation:
    def test_on_a_dataset(self, kitti_root: Path) -> None:
        augment = PairedAugmentation(flip_p=1.0, seed=0)
        data = KittiObjectDataset(kitti_root, ["000000"], transform=augment)
        plain = KittiObjectDataset(kitti_root, ["000000"])[0]
        out = data[0]
        validate_sample(out)
        assert torch.equal(out["mask"], plain["mask"].flip(-1))
        assert torch.equal(out["range_image"][1], -plain["range_image"][1].flip(-1))
        assert not torch.equal(out["image"], plain["image"].flip(-1))  # jittered as well
        assert torch.equal(data[0]["image"], out["image"])  # reproducible
        augment.set_epoch(1)
        assert not torch.equal(data[0]["image"], out["image"])
        augment.enabled = False
        assert torch.equal(data[0]["image"], plain["image"])
