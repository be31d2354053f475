"""The one sample type every fuseseg data source returns, and ``collate`` that batches it.

A sample is a plain ``dict`` (typed as :class:`Sample`) so that it survives ``DataLoader`` workers, pinning
and ``.to(device)`` loops without a custom class. Every data source (KITTI object, KITTI raw, SqueezeSeg
``.npy``, the synthetic scenes) returns exactly these keys:

=================  =========  ===============  ==========================================================
key                dtype      shape            meaning
=================  =========  ===============  ==========================================================
``range_image``    float32    (5, 64, W)       x, y, z, range, intensity per pixel; zero where empty
``mask``           bool       (64, W)          pixel holds a LiDAR return
``labels``         int64      (64, W)          class id per pixel (:data:`CLASS_NAMES`); :data:`IGNORE_INDEX`
                                               where ``mask`` is false
``index``          int64      (64, W)          index into ``points`` of the point shown in the pixel; -1 empty
``image``          float32    (3, H, W)        RGB in [0, 1] (KITTI: the left colour camera, 375 x 1242)
``corr_range_xy``  float32    (M, 2)           range-image positions (col + 0.5, row + 0.5) of the
                                               correspondences (corner convention of ``fuseseg_geo``)
``corr_image_xy``  float32    (M, 2)           their RGB-image positions (u + 0.5, v + 0.5), same convention
``corr_mask``      bool       (M,)             true for a real correspondence (all true in one sample;
                                               false only for ``collate``'s padding)
``corr_depth``     float32    (M,)             camera depth of each correspondence's point (m)
``corr_range``     float32    (M,)             its LiDAR range (m), the range channel at its range pixel
``focal_px``       float32    ()               horizontal focal length of ``image`` in pixels; 0 without camera
``points``         float32    (N, 4)           the sweep as loaded: x, y, z, intensity (LiDAR frame)
``point_labels``   int64      (N,)             class id per point; :data:`IGNORE_INDEX` for non-finite points
``point_pixel``    int64      (N, 2)           (row, col) of the pixel each point falls in, -1 if none
                                               (outside the field of view, non-finite): ``RangeImage.pixel``
``calibration``    float64    (3, 4)           LiDAR -> image projection ``P2 @ R0_rect @ Tr_velo_to_cam``;
                                               all zeros when the source has no camera
``name``           str        -                the frame's name (``000000``, ``2011_09_26_0001_0000000010``)
=================  =========  ===============  ==========================================================

Correspondences: only range pixels whose point projects into the image (camera depth > 0 and inside the
image) are kept, in row-major order of the range image, so ``M`` is the number of such pixels (about 19k on
KITTI). A source without a camera (SqueezeSeg ``.npy``) has ``M = 0``, an all-zero image and an all-zero
calibration; fusion models then receive no correspondence and must fall back to zero RGB features.

Predictions go back to the sweep with ``point_pixel``: ``pred_points = pred[point_pixel[:, 0],
point_pixel[:, 1]]`` where ``point_pixel[:, 0] >= 0`` (this is what ``RangeImage.pixels_to_points`` does).

``collate`` stacks the fixed-size entries, pads the variable-length ones and adds masks:

=================  =========  ===============  ==========================================================
batch key          dtype      shape            padding
=================  =========  ===============  ==========================================================
``range_image``    float32    (B, 5, 64, W)    -
``mask``           bool       (B, 64, W)       -
``labels``         int64      (B, 64, W)       -
``index``          int64      (B, 64, W)       -
``image``          float32    (B, 3, H, W)     zeros at the bottom / right when image sizes differ
``image_size``     int64      (B, 2)           (H, W) of each unpadded image
``corr_range_xy``  float32    (B, M, 2)        zeros
``corr_image_xy``  float32    (B, M, 2)        zeros
``corr_mask``      bool       (B, M)           false
``corr_depth``     float32    (B, M)           zeros
``corr_range``     float32    (B, M)           zeros
``focal_px``       float32    (B,)             -
``points``         float32    (B, N, 4)        zeros
``point_labels``   int64      (B, N)           :data:`IGNORE_INDEX`
``point_pixel``    int64      (B, N, 2)        -1
``points_mask``    bool       (B, N)           false
``calibration``    float64    (B, 3, 4)        -
``name``           list[str]  B                -
=================  =========  ===============  ==========================================================

``M`` and ``N`` are the largest lengths in the batch, except that ``M`` is at least 1 (one all-false
correspondence) so that a batch of camera-less frames still has a non-empty correspondence axis. Padding images
at the bottom and right keeps every ``corr_image_xy`` valid in the padded frame. A collated
batch feeds the models directly::

    logits = model(**{k: batch[k] for k in MODEL_INPUT_KEYS})  # or model(batch)

``corr_depth``, ``corr_range`` and ``focal_px`` (:data:`fuseseg.contract.FUSION_KEYS`) are what a fusion model's
warp options read beyond the positions (:class:`fuseseg.models.FusionInputs`); they are computed here, where the
projection has them, so that nothing downstream recomputes them.

Several cameras (nuScenes' six): the samples of :mod:`fuseseg.data.rig_sample` carry a camera axis on the camera
entries (``image (K, 3, H, W)``, ``corr_* (K, M, ...)``); ``collate`` batches them with
:func:`~fuseseg.data.rig_sample.collate_rig` to ``(B, K, ...)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, TypedDict

import torch
from torch import Tensor

from fuseseg.contract import CLASS_NAMES, IGNORE_INDEX, MODEL_INPUT_KEYS, NUM_CLASSES

if TYPE_CHECKING:  # the geometry types are only needed for annotations; importing them is deferred
    from fuseseg_geo import LidarCameraCalibration, RangeProjector

__all__ = [
    "CLASS_NAMES",
    "IGNORE_INDEX",
    "MODEL_INPUT_KEYS",
    "NUM_CLASSES",
    "Batch",
    "Sample",
    "Transform",
    "build_sample",
    "collate",
    "empty_correspondences",
    "no_camera",
    "validate_sample",
]

_FIXED_KEYS = ("range_image", "mask", "labels", "index", "calibration", "focal_px")
_PADDED: dict[str, tuple[str, int | float | bool]] = {
    # key: (length group, padding value)
    "corr_range_xy": ("corr", 0.0),
    "corr_image_xy": ("corr", 0.0),
    "corr_mask": ("corr", False),
    "corr_depth": ("corr", 0.0),
    "corr_range": ("corr", 0.0),
    "points": ("points", 0.0),
    "point_labels": ("points", IGNORE_INDEX),
    "point_pixel": ("points", -1),
}
SAMPLE_KEYS: tuple[str, ...] = (*_FIXED_KEYS, "image", *_PADDED, "name")


class Sample(TypedDict):
    """One frame; see the module docstring for the meaning, dtype and shape of every key."""

    range_image: Tensor
    mask: Tensor
    labels: Tensor
    index: Tensor
    image: Tensor
    corr_range_xy: Tensor
    corr_image_xy: Tensor
    corr_mask: Tensor
    corr_depth: Tensor
    corr_range: Tensor
    focal_px: Tensor
    points: Tensor
    point_labels: Tensor
    point_pixel: Tensor
    calibration: Tensor
    name: str


class Batch(TypedDict):
    """A collated list of samples; see the module docstring for the shapes and the padding."""

    range_image: Tensor
    mask: Tensor
    labels: Tensor
    index: Tensor
    image: Tensor
    image_size: Tensor
    corr_range_xy: Tensor
    corr_image_xy: Tensor
    corr_mask: Tensor
    corr_depth: Tensor
    corr_range: Tensor
    focal_px: Tensor
    points: Tensor
    point_labels: Tensor
    point_pixel: Tensor
    points_mask: Tensor
    calibration: Tensor
    name: list[str]


Transform = Callable[[Sample], Sample]
"""A per-sample transform, as the data sets' ``transform=`` argument takes (see :mod:`fuseseg.data.transforms`)."""


_DTYPES: dict[str, torch.dtype] = {
    "range_image": torch.float32,
    "mask": torch.bool,
    "labels": torch.int64,
    "index": torch.int64,
    "image": torch.float32,
    "corr_range_xy": torch.float32,
    "corr_image_xy": torch.float32,
    "corr_mask": torch.bool,
    "corr_depth": torch.float32,
    "corr_range": torch.float32,
    "focal_px": torch.float32,
    "points": torch.float32,
    "point_labels": torch.int64,
    "point_pixel": torch.int64,
    "calibration": torch.float64,
}


def validate_sample(sample: Sample) -> None:
    """Check that ``sample`` has every key with the documented dtype and consistent shapes.

    Args:
        sample: a sample from any fuseseg data source.

    Raises:
        KeyError: a key is missing.
        TypeError: an entry has the wrong type or dtype.
        ValueError: shapes disagree with each other or with the schema, or labels are out of range.
    """
    missing = [k for k in SAMPLE_KEYS if k not in sample]
    if missing:
        raise KeyError(f"sample lacks the keys {missing}; expected all of {list(SAMPLE_KEYS)}")
    if not isinstance(sample["name"], str):
        raise TypeError(f"sample['name'] must be a str, got {type(sample['name']).__name__}")
    for key, dtype in _DTYPES.items():
        value = sample[key]  # type: ignore[literal-required]
        if not isinstance(value, Tensor):
            raise TypeError(f"sample[{key!r}] must be a torch.Tensor, got {type(value).__name__}")
        if value.dtype != dtype:
            raise TypeError(f"sample[{key!r}] must have dtype {dtype}, got {value.dtype}")
    ri = sample["range_image"]
    if ri.ndim != 3 or ri.shape[0] != 5:
        raise ValueError(f"Invalid shape for range_image, expected 5xHxW. Got {tuple(ri.shape)}")
    image = sample["image"]
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"Invalid shape for image, expected 3xHxW. Got {tuple(image.shape)}")
    hw = tuple(ri.shape[1:])
    m, n = sample["corr_mask"].shape[0], sample["points"].shape[0]
    expected = {
        "mask": hw,
        "labels": hw,
        "index": hw,
        "corr_mask": (m,),
        "corr_range_xy": (m, 2),
        "corr_image_xy": (m, 2),
        "corr_depth": (m,),
        "corr_range": (m,),
        "focal_px": (),
        "points": (n, 4),
        "point_labels": (n,),
        "point_pixel": (n, 2),
        "calibration": (3, 4),
    }
    entries: dict = dict(sample)
    for key, shape in expected.items():
        if tuple(entries[key].shape) != shape:
            raise ValueError(f"Invalid shape for {key}, expected {shape}. Got {tuple(entries[key].shape)}")
    labels = sample["labels"]
    valid_labels = labels[sample["mask"]]
    if valid_labels.numel() and (int(valid_labels.min()) < 0 or int(valid_labels.max()) >= NUM_CLASSES):
        found = valid_labels.unique().tolist()
        raise ValueError(f"labels of valid pixels must lie in [0, {NUM_CLASSES}), got {found}")
    if bool((labels[~sample["mask"]] != IGNORE_INDEX).any()):
        raise ValueError(f"labels of empty pixels must be IGNORE_INDEX ({IGNORE_INDEX})")


def collate(samples: Sequence[Sample]) -> Batch:
    """Batch samples: stack fixed-size entries, pad variable-length ones to a common length with masks.

    Args:
        samples: B >= 1 samples with equal range-image sizes (images may differ in size).

    Returns:
        the batch described in the module docstring.

    Raises:
        ValueError: ``samples`` is empty, or the range images differ in size.
        KeyError: a sample lacks a key.

    Example:
        >>> from torch.utils.data import DataLoader
        >>> loader = DataLoader(dataset, batch_size=4, collate_fn=collate)  # doctest: +SKIP
    """
    if len(samples) == 0:
        raise ValueError("collate needs at least one sample, got an empty list")
    if samples[0]["image"].ndim == 4:  # samples of a camera rig, (K, 3, H, W) images: fuseseg.data.rig_sample
        from fuseseg.data.rig_sample import collate_rig

        return collate_rig(samples)  # type: ignore[arg-type, return-value]
    for i, s in enumerate(samples):
        missing = [k for k in SAMPLE_KEYS if k not in s]
        if missing:
            raise KeyError(f"sample {i} ({s.get('name', '?')}) lacks the keys {missing}")
    shapes = {tuple(s["range_image"].shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"range images of one batch must have one shape, got {sorted(shapes)}")

    batch: dict[str, object] = {k: torch.stack([s[k] for s in samples]) for k in _FIXED_KEYS}  # type: ignore[literal-required]

    sizes = torch.tensor([tuple(s["image"].shape[1:]) for s in samples], dtype=torch.int64)
    height, width = int(sizes[:, 0].max()), int(sizes[:, 1].max())
    images = samples[0]["image"].new_zeros((len(samples), 3, height, width))
    for i, s in enumerate(samples):
        images[i, :, : s["image"].shape[1], : s["image"].shape[2]] = s["image"]
    batch["image"], batch["image_size"] = images, sizes

    lengths = {
        # At least one (all-false) correspondence: a batch of camera-less frames (SqueezeSeg .npy) still
        # gives the spline fit a non-empty axis to index (SplineWarp.fit fails on M = 0).
        "corr": max(1, *(int(s["corr_mask"].shape[0]) for s in samples)),
        "points": max(int(s["points"].shape[0]) for s in samples),
    }
    for i, s in enumerate(samples):
        for group in lengths:
            sizes = {key: int(s[key].shape[0]) for key, (g, _) in _PADDED.items() if g == group}  # type: ignore[literal-required]
            if len(set(sizes.values())) > 1:
                raise ValueError(f"sample {i} ({s['name']}): its {group} entries differ in length: {sizes}")
    for key, (group, fill) in _PADDED.items():
        batch[key] = _pad([s[key] for s in samples], lengths[group], fill)  # type: ignore[literal-required]
    batch["points_mask"] = _pad(
        [torch.ones(s["points"].shape[0], dtype=torch.bool) for s in samples], lengths["points"], False
    )
    batch["name"] = [s["name"] for s in samples]
    return batch  # type: ignore[return-value]


def _pad(tensors: list[Tensor], length: int, fill: int | float | bool) -> Tensor:
    """Stack (L_i, ...) tensors into (B, length, ...) filled with ``fill`` past each L_i."""
    first = tensors[0]
    out = first.new_full((len(tensors), length, *first.shape[1:]), fill)
    for i, t in enumerate(tensors):
        out[i, : t.shape[0]] = t
    return out


def empty_correspondences() -> tuple[Tensor, Tensor, Tensor]:
    """``(corr_range_xy (0, 2), corr_image_xy (0, 2), corr_mask (0,))`` for a source without a camera."""
    return torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0, dtype=torch.bool)


def no_camera() -> dict[str, Tensor]:
    """The camera entries of a sample from a source without a camera: no correspondence, no focal length."""
    range_xy, image_xy, mask = empty_correspondences()
    return {
        "corr_range_xy": range_xy,
        "corr_image_xy": image_xy,
        "corr_mask": mask,
        "corr_depth": torch.zeros(0),
        "corr_range": torch.zeros(0),
        "focal_px": torch.tensor(0.0),
    }


def build_sample(
    points: Tensor,
    point_labels: Tensor,
    image: Tensor,
    calibration: LidarCameraCalibration,
    *,
    projector: RangeProjector,
    name: str,
    beam_ids: Tensor | None = None,
) -> Sample:
    """Project a labelled sweep and pair it with its image: the one path every camera source shares.

    Non-finite points (NaN or inf in any of the four values) are kept in ``points`` so that indices still
    match the file, but they are left out of the projection: their ``point_pixel`` is -1 and their label
    :data:`IGNORE_INDEX`. An empty sweep (N = 0, or no finite point) gives an all-empty range image and M = 0.

    Args:
        points: (N, 4) float32 x, y, z, intensity in the LiDAR frame, in the sensor's scan order.
        point_labels: (N,) int64 class ids.
        image: (3, H, W) float32 RGB in [0, 1].
        calibration: the LiDAR-camera calibration of ``image``.
        projector: the range projector (64 x W, beam mode for FuseSeg).
        name: the frame's name.
        beam_ids: (N,) int64 beam ids if known (synthetic data); else recovered from the scan order.

    Returns:
        a :class:`Sample`.
    """
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"Invalid shape for points of {name}, expected Nx4. Got {tuple(points.shape)}")
    if point_labels.shape != points.shape[:1]:
        raise ValueError(
            f"Invalid shape for point_labels of {name}, expected ({points.shape[0]},). Got {tuple(point_labels.shape)}"
        )
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"Invalid shape for image of {name}, expected 3xHxW. Got {tuple(image.shape)}")
    points = points.to(torch.float32)
    n = points.shape[0]
    height, width = projector.height, projector.width
    # The usual sweep is all finite: projected as it is, no subset to copy and map back. A finite sum proves it in
    # one pass (any inf or NaN makes the sum non-finite); only a non-finite sum (or an overflowing one) needs the
    # per-point test.
    finite = None
    every = n > 0 and bool(torch.isfinite(points.sum()))
    if not every:
        finite = torch.isfinite(points).all(dim=1)
        every = n > 0 and bool(finite.all())
    kept = None if every else torch.nonzero(finite).squeeze(1)  # (K,) indices into the sweep; None for all of it

    labels_out = point_labels.to(torch.int64).clone()
    if not every:
        assert finite is not None
        labels_out[~finite] = IGNORE_INDEX
    # -1 for the points left out of the projection; the usual sweep takes the projection's own map instead.
    point_pixel = torch.full((n, 2), -1, dtype=torch.int64) if not every else None
    if kept is not None and kept.numel() == 0:
        # The projector cannot recover beams from nothing: an empty sweep is an all-empty frame.
        data = torch.zeros(5, height, width)
        mask = torch.zeros(height, width, dtype=torch.bool)
        index = torch.full((height, width), -1, dtype=torch.int64)
        corr = no_camera()
    else:
        sweep = points if kept is None else points[kept]
        ri = projector(sweep, beam_ids=beam_ids if kept is None or beam_ids is None else beam_ids[kept])
        data, mask = ri.data.to(torch.float32), ri.mask
        if kept is None:  # the projected points are the sweep: its maps are the sample's (index is -1 where empty)
            index, point_pixel = ri.index, ri.pixel
        else:  # indices of the projected subset -> indices of the full sweep
            index = torch.where(mask, kept[ri.index.clamp(min=0)], torch.full_like(ri.index, -1))
            assert point_pixel is not None
            point_pixel[kept] = ri.pixel
        found = calibration.correspondences(ri, image_size=(int(image.shape[1]), int(image.shape[2])))
        keep = torch.nonzero(found.valid).squeeze(1)  # one search, then gathers (boolean indexing searches each time)
        # The correspondences are the valid range pixels in row-major order, as nonzero of the mask lists them.
        shown = torch.nonzero(mask.reshape(-1)).squeeze(1)
        corr = {
            "corr_range_xy": found.range_xy.index_select(0, keep).to(torch.float32),
            "corr_image_xy": found.image_xy.index_select(0, keep).to(torch.float32),
            "corr_mask": torch.ones(keep.shape[0], dtype=torch.bool),
            "corr_depth": found.depth.index_select(0, keep).to(torch.float32),
            "corr_range": data[3].reshape(-1).index_select(0, shown.index_select(0, keep)),
            "focal_px": calibration.p_rect[0, 0].to(torch.float32),
        }

    # A gather of every pixel, then the empty ones set: cheaper than boolean-mask indexing, which finds the pixels
    # first. On the CPU in numpy, a third of torch's cost (the arrays are views); -1 gathers the last point, which
    # the mask then overwrites.
    if not n:
        labels = torch.full_like(index, IGNORE_INDEX)
    elif index.device.type == "cpu" and labels_out.device.type == "cpu":
        labels = torch.from_numpy(labels_out.numpy()[index.numpy()])
        labels.numpy()[~mask.numpy()] = IGNORE_INDEX
    else:
        labels = torch.where(mask, labels_out[index.clamp(min=0)], IGNORE_INDEX)
    return Sample(
        range_image=data,
        mask=mask,
        labels=labels,
        index=index,
        image=image.to(torch.float32),
        **corr,  # type: ignore[typeddict-item]
        points=points,
        point_labels=labels_out,
        point_pixel=point_pixel,  # type: ignore[arg-type]  # set on every path above
        calibration=calibration.projection.to(torch.float64),
        name=name,
    )
