"""Augmentations applied consistently to both modalities of a sample: paired horizontal flip, colour jitter.

Flip convention:
    Mirroring the scene about the LiDAR's x-z plane negates y. The range image's columns mirror
    (column ``c -> W - 1 - c``, because column 0 is azimuth +45 deg and the field of view is symmetric), the
    camera image's columns mirror (``u -> W_img - 1 - u``) and the projection becomes
    ``F_img @ P @ diag(1, -1, 1, 1)`` (what ``LidarCameraCalibration.hflip`` builds), so the correspondences
    of the flipped pair are exactly those computed from the flipped data: ``x -> W - x`` in the corner
    convention, re-sorted into row-major order. Beam ids (rows) do not change.

Seeding:
    Each augmentation draws its randomness from a generator seeded with ``(seed, epoch, sample name, the
    augmentation's kind)``. The draws therefore do not depend on the order in which ``DataLoader`` workers
    see the frames nor on their number; call ``set_epoch`` once per epoch (as with ``DistributedSampler``)
    to get new draws. ``seed=None`` draws from torch's global generator instead (not reproducible).
    ``enabled=False`` makes an augmentation the identity.
"""

from __future__ import annotations

import hashlib

import kornia.augmentation as KA
import torch
from torch import Tensor

from fuseseg.data.sample import Sample

__all__ = ["ColorJitter", "PairedAugmentation", "RandomHorizontalFlip", "hflip_projection", "hflip_sample"]


def hflip_projection(projection: Tensor, image_width: int) -> Tensor:
    """(3, 4) projection of the mirrored pair: LiDAR ``y -> -y`` and image ``u -> W - 1 - u``."""
    flip_image = projection.new_tensor([[-1.0, 0.0, image_width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    flip_lidar = torch.diag(projection.new_tensor([1.0, -1.0, 1.0, 1.0]))
    return flip_image @ projection @ flip_lidar


def hflip_sample(sample: Sample) -> Sample:
    """Mirror a sample (both modalities, the calibration and every index map); see the module convention.

    Args:
        sample: an unbatched sample.

    Returns:
        a new sample; ``sample`` is not modified.
    """
    range_width = int(sample["range_image"].shape[-1])
    image_width = int(sample["image"].shape[-1])
    range_image = sample["range_image"].flip(-1)
    range_image = torch.cat([range_image[:1], -range_image[1:2], range_image[2:]])

    range_xy = sample["corr_range_xy"].clone()
    image_xy = sample["corr_image_xy"].clone()
    range_xy[:, 0] = range_width - range_xy[:, 0]
    image_xy[:, 0] = image_width - image_xy[:, 0]
    # Mirroring reverses the order within each row; restore the row-major order of the correspondences.
    order = torch.argsort(torch.floor(range_xy[:, 1]) * range_width + torch.floor(range_xy[:, 0]), stable=True)

    points = sample["points"].clone()
    points[:, 1] = -points[:, 1]
    point_pixel = sample["point_pixel"].clone()
    has_pixel = point_pixel[:, 1] >= 0
    point_pixel[has_pixel, 1] = range_width - 1 - point_pixel[has_pixel, 1]
    return Sample(
        range_image=range_image,
        mask=sample["mask"].flip(-1),
        labels=sample["labels"].flip(-1),
        index=sample["index"].flip(-1),
        image=sample["image"].flip(-1),
        corr_range_xy=range_xy[order],
        corr_image_xy=image_xy[order],
        corr_mask=sample["corr_mask"][order],
        corr_depth=sample["corr_depth"][order],
        corr_range=sample["corr_range"][order],
        focal_px=sample["focal_px"],
        points=points,
        point_labels=sample["point_labels"].clone(),
        point_pixel=point_pixel,
        calibration=hflip_projection(sample["calibration"], image_width),
        name=sample["name"],
    )


class _Seeded:
    """Shared seeding of the augmentations (see the module docstring)."""

    def __init__(self, seed: int | None, enabled: bool) -> None:
        self.seed = seed
        self.enabled = enabled
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Draw new augmentations for ``epoch``."""
        self.epoch = int(epoch)

    def _generator(self, sample: Sample) -> torch.Generator | None:
        if self.seed is None:
            return None
        key = f"{type(self).__name__}:{self.seed}:{self.epoch}:{sample['name']}".encode()
        # blake2b, not hash(): Python salts str hashes per process, which would differ between workers.
        return torch.Generator().manual_seed(int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "big"))


class RandomHorizontalFlip(_Seeded):
    """Flip a sample with probability ``p`` (:func:`hflip_sample`).

    Args:
        p: flip probability.
        seed: see the module docstring; None for torch's global generator.
        enabled: False makes this the identity.
    """

    def __init__(self, p: float = 0.5, *, seed: int | None = 0, enabled: bool = True) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        super().__init__(seed, enabled)
        self.p = p

    def __call__(self, sample: Sample) -> Sample:
        if not self.enabled:
            return sample
        draw = float(torch.rand((), generator=self._generator(sample)))
        return hflip_sample(sample) if draw < self.p else sample


class ColorJitter(_Seeded):
    """Random brightness, contrast and saturation of the image, with ``kornia.augmentation.ColorJitter``.

    Only ``image`` changes; the geometry (range image, correspondences) is untouched. Factors are drawn from
    ``[max(0, 1 - b), 1 + b]`` for ``b`` each of ``brightness``, ``contrast``, ``saturation`` (torchvision's
    convention); hue stays. FuseSeg names "slight" changes without figures; 0.1 is our default.

    Args:
        brightness: brightness jitter.
        contrast: contrast jitter.
        saturation: saturation jitter.
        p: probability of jittering a sample.
        seed: see the module docstring; None for torch's global generator.
        enabled: False makes this the identity.
    """

    def __init__(
        self,
        brightness: float = 0.1,
        contrast: float = 0.1,
        saturation: float = 0.1,
        *,
        p: float = 1.0,
        seed: int | None = 0,
        enabled: bool = True,
    ) -> None:
        for name, value in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} must lie in [0, 1), got {value}")
        super().__init__(seed, enabled)
        self.jitter = KA.ColorJitter(brightness=brightness, contrast=contrast, saturation=saturation, hue=0.0, p=p)

    def __call__(self, sample: Sample) -> Sample:
        if not self.enabled:
            return sample
        image = sample["image"]
        if image.numel() == 0:
            return sample
        generator = self._generator(sample)
        if generator is None:
            jittered = self.jitter(image[None])[0]
        else:
            # kornia samples from torch's global generator: run it on a forked, locally seeded one.
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(torch.randint(0, 2**62, (), generator=generator)))
                jittered = self.jitter(image[None])[0]
        out = dict(sample)
        out["image"] = jittered
        return out  # type: ignore[return-value]


class PairedAugmentation:
    """FuseSeg's training augmentation: a paired horizontal flip, then colour jitter of the image.

    Args:
        flip_p: flip probability (0 switches the flip off).
        brightness: see :class:`ColorJitter`.
        contrast: see :class:`ColorJitter`.
        saturation: see :class:`ColorJitter`.
        seed: see the module docstring.
        enabled: False makes this the identity (for validation).

    Example:
        >>> augment = PairedAugmentation(seed=0)
        >>> dataset = KittiObjectDataset(root, transform=augment)  # doctest: +SKIP
    """

    def __init__(
        self,
        flip_p: float = 0.5,
        brightness: float = 0.1,
        contrast: float = 0.1,
        saturation: float = 0.1,
        *,
        seed: int | None = 0,
        enabled: bool = True,
    ) -> None:
        self.flip = RandomHorizontalFlip(flip_p, seed=seed)
        self.color = ColorJitter(brightness, contrast, saturation, seed=seed)
        self.enabled = enabled

    def set_epoch(self, epoch: int) -> None:
        """Draw new augmentations for ``epoch``."""
        self.flip.set_epoch(epoch)
        self.color.set_epoch(epoch)

    def __call__(self, sample: Sample) -> Sample:
        if not self.enabled:
            return sample
        return self.color(self.flip(sample))
