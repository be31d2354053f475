"""Samples of a camera rig: one sweep and K cameras, the sample schema with a camera axis, and their batching.

A rig sample holds the keys of :class:`~fuseseg.data.sample.Sample`; the camera entries gain a leading camera axis
``K`` (the rig's order) and ``image_size`` is added:

=================  =========  ===============  ==========================================================
key                dtype      shape            meaning
=================  =========  ===============  ==========================================================
``image``          float32    (K, 3, H, W)     RGB in [0, 1]; zeros at the bottom / right of a camera whose
                                               image is smaller than the largest one
``image_size``     int64      (K, 2)           (H, W) of each camera's image
``corr_range_xy``  float32    (K, M, 2)        range-image positions of the correspondences with camera k
``corr_image_xy``  float32    (K, M, 2)        their positions in camera k's image
``corr_mask``      bool       (K, M)           true for a real correspondence; false for the padding of a
                                               camera that sees fewer than ``M`` range pixels
``corr_depth``     float32    (K, M)           camera depth of each correspondence's point (> 0; 0 padding)
``corr_range``     float32    (K, M)           its LiDAR range (the range channel of its pixel; 0 padding)
``focal_px``       float32    (K,)             horizontal focal length of each camera in pixels
``calibration``    float64    (K, 3, 4)        ``K [R | t]`` of each camera (its lens distortion is not part
                                               of it; the correspondences include it)
=================  =========  ===============  ==========================================================

``M`` is the largest number of range pixels one camera sees. A range pixel seen by two cameras (nuScenes' cameras
overlap at their edges) has one correspondence with each. Everything per point (``points``, ``point_labels``,
``point_pixel``) and per range pixel (``range_image``, ``mask``, ``labels``, ``index``) is as in a one-camera
sample. :func:`collate_rig` batches rig samples of one camera count to ``(B, K, ...)`` (``image_size``
``(B, K, 2)``), padding as :func:`fuseseg.data.collate` does; that function hands rig samples to it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from fuseseg.data.sample import _PADDED, IGNORE_INDEX, _pad

if TYPE_CHECKING:
    from fuseseg_geo import Camera, CameraRig, RangeProjector, SensorSpec

__all__ = [
    "build_rig_sample",
    "camera_projection",
    "check_ring_rows",
    "collate_rig",
    "is_rig_sample",
    "range_projector",
    "resize_image",
    "sensor_from_config",
    "single_camera",
]

_FIXED_KEYS = ("range_image", "mask", "labels", "index", "calibration", "focal_px", "image_size")
# The padding values are collate's (one table in fuseseg.data.sample), so both collates pad alike.
_CAMERA_PADDED = {key: fill for key, (group, fill) in _PADDED.items() if group == "corr"}
_POINT_PADDED = {key: fill for key, (group, fill) in _PADDED.items() if group == "points"}


def sensor_from_config(value: str | Mapping[str, Any], points: Any = None, ring: Any = None) -> SensorSpec:
    """The LiDAR of ``data.sensor``: a :class:`fuseseg_geo.SensorSpec` preset name, ``"fit"`` or a table.

    Args:
        value: a preset (``"hdl64e"``, ``"nuscenes"``, ...: a constructor of ``SensorSpec``), ``"fit"`` (a table
            fitted to ``points`` and their ``ring`` column, :meth:`SensorSpec.fit`) or a mapping with
            ``inclinations_deg`` (top beam first), ``heights_m`` and optionally ``name`` and ``rings`` (the ring
            number of each row).
        points: ``(N, >=3)`` the sweep, for ``"fit"``.
        ring: ``(N,)`` its ring column, for ``"fit"``.

    Raises:
        ValueError: an unknown preset, ``"fit"`` without a ring column, a malformed table.

    Example:
        >>> sensor_from_config("nuscenes").num_beams, sensor_from_config("nuscenes").rings[:3]
        (32, (31, 30, 29))
        >>> sensor_from_config({"name": "two", "inclinations_deg": [2.0, -2.0], "heights_m": [0.0, 0.0]}).num_beams
        2
    """
    from fuseseg_geo import SensorSpec

    if isinstance(value, Mapping):
        rings = value.get("rings")
        return SensorSpec(
            str(value.get("name", "configured")),
            tuple(value["inclinations_deg"]),
            tuple(value["heights_m"]),
            None if rings is None else tuple(int(r) for r in rings),
        )
    if value == "fit":
        if points is None or ring is None:
            raise ValueError("data.sensor='fit' fits the beam table to the sweep's ring column: this sweep has none")
        return SensorSpec.fit(points, ring, name="fitted to the sweep")
    from fuseseg.config import SENSOR_PRESETS  # the preset names, kept equal to SensorSpec's constructors by a test

    if value not in SENSOR_PRESETS:
        raise ValueError(f"data.sensor: {value!r} is not one of the presets {', '.join(SENSOR_PRESETS)} (or fit)")
    return getattr(SensorSpec, value)()


def range_projector(
    sensor: SensorSpec, width: int, fov_deg: Sequence[float], azimuth_origin_deg: float = 0.0
) -> RangeProjector:
    """A beam-mode projector with one row per beam of ``sensor`` (rows from the sweep's ring column).

    Args:
        sensor: the LiDAR's beam table.
        width: columns over ``fov_deg``.
        fov_deg: ``(min, max)`` azimuth in degrees around the forward direction.
        azimuth_origin_deg: the forward direction's azimuth in the LiDAR frame (0: x forward, 90: y forward).

    Example:
        >>> from fuseseg_geo import SensorSpec
        >>> projector = range_projector(SensorSpec.nuscenes(), 1024, (-180.0, 180.0), azimuth_origin_deg=90.0)
        >>> projector.height, projector.width
        (32, 1024)
    """
    from fuseseg_geo import RangeProjector

    return RangeProjector(
        sensor.num_beams,
        int(width),
        fov_deg=(float(fov_deg[0]), float(fov_deg[1])),
        mode="beam",
        sensor=sensor,
        azimuth_origin_deg=float(azimuth_origin_deg),
    )


def scaled_size(size: tuple[int, int], scale: float) -> tuple[int, int]:
    """Image size after resizing by ``scale`` (at least 1 x 1)."""
    return max(1, round(size[0] * scale)), max(1, round(size[1] * scale))


def resize_image(image: Tensor, size: tuple[int, int]) -> Tensor:
    """``(3, H, W)`` image resized to ``size`` ``(H', W')``: area averaging when shrinking (no aliasing of thin
    structures), bilinear when growing, as the engine's image scaling; the camera follows with
    :meth:`fuseseg_geo.Camera.resized`."""
    if tuple(image.shape[1:]) == tuple(size):
        return image
    import cv2  # only needed here

    array = image.permute(1, 2, 0).contiguous().numpy()
    shrink = size[0] < image.shape[1]
    resized = cv2.resize(array, (size[1], size[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return torch.from_numpy(resized).permute(2, 0, 1).contiguous().clamp(0.0, 1.0)


def check_ring_rows(points: Tensor, ring: Tensor, sensor: SensorSpec, source: str = "the sweep") -> None:
    """Refuse a ring column that ``sensor``'s table would turn into a wrong range image.

    The table maps ring numbers to rows (top beam first). With the wrong sensor the rows come out unsorted (a
    ring column numbered from the bottom read as top-first, an upside-down image) or most rows stay empty (a
    32-ring sweep through a 64-beam table). Checked: the median elevation of the rows that hold points falls from
    row to row, and at least half of the table's rows hold points.

    Raises:
        ValueError: naming ``source``, the sensor and what disagrees.
    """
    from fuseseg_geo import median_beam_elevations

    rings = ring.to(torch.int64)
    if rings.numel() == 0:
        return
    if int(rings.min()) < 0 or int(rings.max()) >= sensor.num_beams:
        raise ValueError(
            f"{source}: ring numbers {int(rings.min())}..{int(rings.max())} lie outside {sensor.name!r}'s "
            f"{sensor.num_beams} beams (is data.sensor this LiDAR? 'fit' fits a table to the ring column)"
        )
    rows = sensor.ring_to_row()[rings]
    medians = median_beam_elevations(points[:, :3], rows)
    used = ~np.isnan(medians)
    hint = "is data.sensor this LiDAR? ('fit' fits a table to the ring column)"
    if int(used.sum()) < sensor.num_beams / 2:
        raise ValueError(
            f"{source}: only {int(used.sum())} of {sensor.name!r}'s {sensor.num_beams} rows hold points; {hint}"
        )
    falling = np.diff(medians[used])
    if not bool((falling < 0).all()):
        raise ValueError(
            f"{source}: through {sensor.name!r}'s table the rows' median elevations do not fall from the top row "
            f"down ({int((falling >= 0).sum())} of {falling.size} steps rise); {hint}"
        )


def is_rig_sample(sample: Any) -> bool:
    """Whether ``sample`` (or a batch) carries a camera axis: its ``image`` is ``(K, 3, H, W)``."""
    return isinstance(sample.get("image"), Tensor) and sample["image"].ndim == 4


def camera_projection(camera: Camera) -> Tensor:
    """``(3, 4)`` float64 ``K [R | t]`` of a camera (the pinhole part: distortion is not linear)."""
    return camera.intrinsics.detach().to(torch.float64) @ camera.lidar_to_camera.detach().to(torch.float64)[:3]


def build_rig_sample(
    points: Tensor,
    point_labels: Tensor,
    images: Sequence[Tensor],
    cameras: CameraRig,
    *,
    projector: RangeProjector,
    name: str,
    beam_ids: Tensor | None = None,
) -> dict[str, Any]:
    """Project a labelled sweep and pair it with every camera of a rig (the rig form of ``build_sample``).

    Non-finite points stay in ``points`` (label :data:`IGNORE_INDEX`, no pixel), as in
    :func:`fuseseg.data.build_sample`.

    Args:
        points: (N, 4) float32 x, y, z, intensity in the LiDAR frame.
        point_labels: (N,) int64 class ids.
        images: K (3, H_k, W_k) float32 RGB images in [0, 1], one per camera.
        cameras: the rig of K cameras (:class:`fuseseg_geo.CameraRig`), each of its image's size.
        projector: the range projector (rows from ``beam_ids`` when given).
        name: the frame's name.
        beam_ids: (N,) int64 beam ids (the sweep's ring column), or None to let the projector find them.

    Returns:
        a rig sample (see the module docstring).

    Raises:
        ValueError: no camera, as many images as cameras expected, an image of another size than its camera's,
            malformed points or labels.
    """
    if len(cameras) == 0:
        raise ValueError("cameras is empty: a rig sample needs at least one camera")
    if len(images) != len(cameras):
        raise ValueError(f"expected one image per camera ({len(cameras)}), got {len(images)}")
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"Invalid shape for points of {name}, expected Nx4. Got {tuple(points.shape)}")
    if point_labels.shape != points.shape[:1]:
        raise ValueError(
            f"Invalid shape for point_labels of {name}, expected ({points.shape[0]},). Got {tuple(point_labels.shape)}"
        )
    for k, (image, camera) in enumerate(zip(images, cameras)):
        if image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(f"Invalid shape for image {k} of {name}, expected 3xHxW. Got {tuple(image.shape)}")
        camera.check_image(image, name=f"image {k} of {name}")
    points = points.to(torch.float32)
    n = points.shape[0]
    height, width = projector.height, projector.width
    finite = torch.isfinite(points).all(dim=1)
    kept = torch.nonzero(finite).squeeze(1)
    labels_out = point_labels.to(torch.int64).clone()
    labels_out[~finite] = IGNORE_INDEX
    point_pixel = torch.full((n, 2), -1, dtype=torch.int64)

    k = len(cameras)
    if kept.numel() == 0:
        data = torch.zeros(5, height, width)
        mask = torch.zeros(height, width, dtype=torch.bool)
        index = torch.full((height, width), -1, dtype=torch.int64)
        corr_range_xy, corr_image_xy = torch.zeros(k, 0, 2), torch.zeros(k, 0, 2)
        corr_depth, corr_mask = torch.zeros(k, 0), torch.zeros(k, 0, dtype=torch.bool)
        corr_range = torch.zeros(k, 0)
    else:
        if beam_ids is not None and projector.sensor is not None:
            check_ring_rows(points[kept], beam_ids[kept], projector.sensor, source=f"frame {name!r}")
        ri = projector(points[kept], beam_ids=None if beam_ids is None else beam_ids[kept])
        data, mask = ri.data.to(torch.float32), ri.mask
        index = torch.where(mask, kept[ri.index.clamp(min=0)], torch.full_like(ri.index, -1))
        point_pixel[kept] = ri.pixel
        found = cameras.correspondences(ri)  # one batched projection into every camera, (1, K, M, ...)
        corr_range_xy, corr_image_xy = found.target_xy[0].cpu(), found.source_xy[0].cpu()
        corr_depth, corr_mask = found.depth[0].cpu(), found.mask[0].cpu()
        cols, rows = corr_range_xy.floor().long().unbind(-1)  # (K, M) each; padding reads pixel (0, 0)
        corr_range = torch.where(corr_mask, data[3][rows, cols], torch.zeros(()))

    sizes = torch.tensor([tuple(image.shape[1:]) for image in images], dtype=torch.int64)
    stacked = torch.zeros(k, 3, int(sizes[:, 0].max()), int(sizes[:, 1].max()))
    for c, image in enumerate(images):
        stacked[c, :, : image.shape[1], : image.shape[2]] = image
    labels = torch.full((height, width), IGNORE_INDEX, dtype=torch.int64)
    labels[mask] = labels_out[index[mask]]
    return {
        "range_image": data,
        "mask": mask,
        "labels": labels,
        "index": index,
        "image": stacked,
        "image_size": sizes,
        "corr_range_xy": corr_range_xy,
        "corr_image_xy": corr_image_xy,
        "corr_mask": corr_mask,
        "corr_depth": corr_depth,
        "corr_range": corr_range,
        "focal_px": torch.tensor([camera.focal_length for camera in cameras], dtype=torch.float32),
        "points": points,
        "point_labels": labels_out,
        "point_pixel": point_pixel,
        "calibration": torch.stack([camera_projection(camera).cpu() for camera in cameras]),
        "name": name,
    }


def single_camera(sample: dict[str, Any], camera: int = 0) -> dict[str, Any]:
    """The one-camera sample (:class:`fuseseg.data.Sample`) of camera ``camera`` of a rig sample.

    Raises:
        IndexError: no such camera.
    """
    count = int(sample["image"].shape[0])
    if not -count <= camera < count:
        raise IndexError(f"camera {camera} out of range for a rig sample of {count} cameras")
    out = {k: v for k, v in sample.items() if k != "image_size"}
    height, width = (int(v) for v in sample["image_size"][camera])
    out["image"] = sample["image"][camera, :, :height, :width].contiguous()
    used = sample["corr_mask"][camera]
    for key in _CAMERA_PADDED:
        out[key] = sample[key][camera][used]
    out["focal_px"] = sample["focal_px"][camera]
    out["calibration"] = sample["calibration"][camera]
    return out


def collate_rig(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch rig samples of one camera count: ``(B, K, ...)`` camera entries, padded as ``collate`` pads.

    Raises:
        ValueError: no samples, range images of different sizes, or different camera counts.
    """
    if len(samples) == 0:
        raise ValueError("collate_rig needs at least one sample, got an empty list")
    shapes = {tuple(s["range_image"].shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"range images of one batch must have one shape, got {sorted(shapes)}")
    counts = {int(s["image"].shape[0]) for s in samples}
    if len(counts) != 1:
        raise ValueError(f"rig samples of one batch must have one camera count, got {sorted(counts)}")
    batch: dict[str, Any] = {key: torch.stack([s[key] for s in samples]) for key in _FIXED_KEYS}
    k = counts.pop()
    height = max(int(s["image"].shape[-2]) for s in samples)
    width = max(int(s["image"].shape[-1]) for s in samples)
    images = samples[0]["image"].new_zeros((len(samples), k, 3, height, width))
    for i, s in enumerate(samples):
        images[i, :, :, : s["image"].shape[-2], : s["image"].shape[-1]] = s["image"]
    batch["image"] = images
    m = max(1, *(int(s["corr_mask"].shape[1]) for s in samples))  # >= 1, as collate keeps for the spline fit
    for key, fill in _CAMERA_PADDED.items():
        first = samples[0][key]
        out = first.new_full((len(samples), k, m, *first.shape[2:]), fill)
        for i, s in enumerate(samples):
            out[i, :, : s[key].shape[1]] = s[key]
        batch[key] = out
    n = max(int(s["points"].shape[0]) for s in samples)
    for key, fill in _POINT_PADDED.items():
        batch[key] = _pad([s[key] for s in samples], n, fill)
    batch["points_mask"] = _pad([torch.ones(s["points"].shape[0], dtype=torch.bool) for s in samples], n, False)
    batch["name"] = [s["name"] for s in samples]
    return batch
