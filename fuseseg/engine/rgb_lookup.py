"""``fuseseg rgb-lookup``: the paper's RGB-only comparison (points labelled by an image segmentation).

Given a per-pixel class mask for each camera image, every range pixel whose point projects into the image takes
the mask's class at that position; the IoU is then counted only over those in-image pixels (points outside the
image have no RGB label). FuseSeg models can be evaluated on exactly the same pixels for the comparison
(``evaluate_model(...)["in_image"]``).

Mask files: ``<masks>/<frame name>.png``, 8-bit, one channel (a 3-channel file with equal channels is accepted),
pixel value = class id (0 unknown/background, 1 car, 2 pedestrian, 3 cyclist); any other value (e.g. 255 for
"no label") counts as class 0. A mask of another size than the (possibly rescaled) camera image is looked up
at the proportional position (nearest pixel).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from fuseseg.engine.metrics import ConfusionMatrix

__all__ = ["lookup_labels", "read_mask", "rgb_lookup"]


def read_mask(path: Path) -> np.ndarray:
    """``(H, W)`` int64 class ids of a mask PNG.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: it cannot be decoded, or is a colour image.
    """
    import cv2

    if not path.is_file():
        raise FileNotFoundError(f"mask not found: {path} (expected <masks>/<frame name>.png with class ids)")
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise ValueError(f"{path}: cannot be decoded as a PNG")
    if mask.ndim == 3:
        if not (np.array_equal(mask[..., 0], mask[..., 1]) and np.array_equal(mask[..., 0], mask[..., 2])):
            raise ValueError(f"{path}: a colour mask; expected one channel whose values are class ids 0..3")
        mask = mask[..., 0]
    mask = mask.astype(np.int64)
    mask[(mask < 0) | (mask > 3)] = 0
    return mask


def lookup_labels(sample: dict, mask: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Class per range pixel from the image mask, and the in-image pixel mask.

    Returns:
        ``pred`` ``(H, W)`` int64 (0 where no correspondence) and ``inside`` ``(H, W)`` bool.
    """
    h, w = (int(s) for s in sample["labels"].shape)
    img_h, img_w = (int(s) for s in sample["image"].shape[-2:])
    mh, mw = mask.shape
    xy = sample["corr_image_xy"].numpy().astype(np.float64)
    cols = np.clip(np.floor(xy[:, 0] * mw / img_w).astype(np.int64), 0, mw - 1)
    rows = np.clip(np.floor(xy[:, 1] * mh / img_h).astype(np.int64), 0, mh - 1)
    values = torch.from_numpy(np.asarray(mask, dtype=np.int64)[rows, cols])
    rc = sample["corr_range_xy"].floor().long()
    pred = torch.zeros(h, w, dtype=torch.int64)
    inside = torch.zeros(h, w, dtype=torch.bool)
    pred[rc[:, 1], rc[:, 0]] = values
    inside[rc[:, 1], rc[:, 0]] = True
    return pred, inside


def rgb_lookup(dataset: Dataset, masks: Path, progress: bool = False) -> ConfusionMatrix:
    """Confusion matrix of the mask lookup over the in-image valid pixels of ``dataset``."""
    masks = Path(masks)
    if not masks.is_dir():
        raise FileNotFoundError(f"mask folder not found: {masks}")
    cm = ConfusionMatrix(4)
    indices = range(len(dataset))  # type: ignore[arg-type]
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc="rgb-lookup", leave=False)
    for i in indices:
        sample = dataset[i]
        pred, inside = lookup_labels(sample, read_mask(masks / f"{sample['name']}.png"))
        cm.update(pred, sample["labels"], sample["mask"] & inside)
    return cm
