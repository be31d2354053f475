"""SqueezeSeg's preprocessed KITTI frames (``lidar_2d/*.npy``), for the LiDAR-only baseline.

Each file is a (64, 512, 6) float32 array of channels x, y, z, intensity, range, label (0 unknown, 1 car,
2 pedestrian, 3 cyclist) over the front 90 degrees; the rows are beam ids and empty pixels are all zeros.
The channels are reordered to the range-image order x, y, z, range, intensity of :mod:`fuseseg.data.sample`,
``mask = range > 0`` (a pixel holding a non-finite value is treated as empty too), and empty pixels are
labelled ``IGNORE_INDEX``.

The files hold no sweep, no image and no calibration, so the sample fills those fields as follows:

- ``points`` are the valid pixels in row-major order (x, y, z, intensity), ``point_labels`` their labels,
  ``point_pixel`` their pixel and ``index`` maps each valid pixel to its point;
- ``image`` is all zeros of ``image_size`` (375 x 1242 by default, so that every model accepts the batch;
  pass a smaller size to save memory when only LiDAR-only models consume it);
- ``corr_range_xy`` / ``corr_image_xy`` / ``corr_mask`` are empty (M = 0) and ``calibration`` is all zeros
  (a zero projection puts every point at depth 0, i.e. outside the image).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from fuseseg.data.sample import IGNORE_INDEX, NUM_CLASSES, Sample, Transform, no_camera

__all__ = ["SqueezeSegNpyDataset", "read_squeezeseg_npy"]

# .npy channel order -> range-image channel order (x, y, z, range, intensity)
_TO_RANGE_IMAGE = [0, 1, 2, 4, 3]
_LABEL = 5


def read_squeezeseg_npy(path: str | Path, image_size: tuple[int, int] = (375, 1242)) -> Sample:
    """Read one SqueezeSeg ``.npy`` frame as a sample (see the module docstring for the filled-in fields).

    Args:
        path: the ``.npy`` file.
        image_size: (H, W) of the all-zero image.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: it is not a (H, W, 6) array, or a valid pixel's label is not one of 0..3.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SqueezeSeg frame not found: {path} (expected a 64 x 512 x 6 .npy array)")
    try:
        array = np.load(path, allow_pickle=False)
    except ValueError as error:
        raise ValueError(f"{path}: cannot be read as a .npy array ({error})") from None
    if array.ndim != 3 or array.shape[2] != 6:
        raise ValueError(
            f"{path}: expected an array of shape (64, 512, 6) (x, y, z, intensity, range, label), got {array.shape}"
        )
    grid = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))  # (H, W, 6)
    finite = torch.isfinite(grid).all(dim=-1)
    mask = finite & (grid[..., 4] > 0)
    label_values = grid[..., _LABEL][mask]
    bad = (label_values != label_values.round()) | (label_values < 0) | (label_values >= NUM_CLASSES)
    if bool(bad.any()):
        found = sorted(set(label_values[bad].tolist()))[:5]
        raise ValueError(f"{path}: labels of valid pixels must be integers 0..{NUM_CLASSES - 1}, got {found}")

    data = torch.where(mask[..., None], grid, torch.zeros(())).permute(2, 0, 1)  # (6, H, W)
    labels = torch.full(mask.shape, IGNORE_INDEX, dtype=torch.int64)
    labels[mask] = label_values.to(torch.int64)
    rows, cols = torch.nonzero(mask, as_tuple=True)  # row-major order of the valid pixels
    index = torch.full(mask.shape, -1, dtype=torch.int64)
    index[rows, cols] = torch.arange(rows.numel())
    return Sample(
        range_image=data[_TO_RANGE_IMAGE].contiguous(),
        mask=mask,
        labels=labels,
        index=index,
        image=torch.zeros(3, *image_size),
        **no_camera(),  # type: ignore[typeddict-item]
        points=data[:4, rows, cols].T.contiguous(),  # x, y, z, intensity in the file order
        point_labels=labels[rows, cols],
        point_pixel=torch.stack([rows, cols], dim=1),
        calibration=torch.zeros(3, 4, dtype=torch.float64),
        name=path.stem,
    )


class SqueezeSegNpyDataset(Dataset[Sample]):
    """A folder (or list) of SqueezeSeg ``.npy`` frames as :class:`~fuseseg.data.sample.Sample` dicts.

    Args:
        source: a folder of ``*.npy`` files (sorted by name) or a sequence of file paths.
        names: frame names (file stems such as ``2011_09_26_0001_0000000010``) to load from the folder, e.g. a
            split from :func:`fuseseg.data.splits.split_names`; all files when None.
        image_size: (H, W) of the all-zero image.
        transform: applied to every sample.

    Raises:
        FileNotFoundError: the folder, or a named frame, is missing (all missing names are reported).

    Example:
        >>> from fuseseg_geo import samples
        >>> data = SqueezeSegNpyDataset(samples.squeezeseg_npy_dir())
        >>> data[0]["labels"].shape
        torch.Size([64, 512])
    """

    def __init__(
        self,
        source: str | Path | Sequence[str | Path],
        names: Sequence[str] | None = None,
        *,
        image_size: tuple[int, int] = (375, 1242),
        transform: Transform | None = None,
    ) -> None:
        if isinstance(source, (str, Path)):
            folder = Path(source)
            if not folder.is_dir():
                raise FileNotFoundError(f"SqueezeSeg folder not found: {folder} (expected a folder of .npy files)")
            if names is None:
                self.files = sorted(folder.glob("*.npy"))
                if not self.files:
                    raise FileNotFoundError(f"no .npy frames in {folder}")
            else:
                self.files = [folder / f"{name}.npy" for name in names]
        else:
            if names is not None:
                raise ValueError("names selects frames of a folder; pass either a folder and names or a file list")
            self.files = [Path(p) for p in source]
        missing = [str(p) for p in self.files if not p.is_file()]
        if missing:
            shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            raise FileNotFoundError(f"{len(missing)} SqueezeSeg frame(s) missing: {shown}")
        self.image_size = image_size
        self.transform = transform

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> Sample:
        sample = read_squeezeseg_npy(self.files[index], self.image_size)
        return self.transform(sample) if self.transform is not None else sample
