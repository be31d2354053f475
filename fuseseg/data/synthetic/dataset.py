"""``SyntheticScenes``: a seeded, file-free torch Dataset of multi-modal street scenes in the KITTI sample format.

Sample ``i`` is a pure function of ``(seed, i)`` (a ``numpy`` ``SeedSequence`` of both), whatever the access
order, worker or process. Each sample goes through the same path as a KITTI frame: the sweep, in KITTI's point
order, is projected by ``fuseseg_geo.RangeProjector`` with beam ids recovered from the scan order, and paired with
the image by ``LidarCameraCalibration.correspondences`` (:func:`fuseseg.data.sample.build_sample`). On top of the
common keys a synthetic sample carries ``point_camera_visible`` ``(N,)`` bool, the true camera visibility of every
point (see :func:`fuseseg.data.synthetic.render.camera_visibility`), which no real data set provides.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from fuseseg.data.sample import Sample, build_sample
from fuseseg.data.synthetic.raycast import LidarConfig, LidarSweep, scan
from fuseseg.data.synthetic.render import Camera, camera_visibility, footprints, render
from fuseseg.data.synthetic.scene import Scene, SceneConfig, sample_scene
from fuseseg_geo import LidarCameraCalibration, RangeProjector, SensorSpec

__all__ = ["KITTI_000000_CALIBRATION", "SyntheticConfig", "SyntheticFrame", "SyntheticScenes"]

KITTI_000000_CALIBRATION: dict[str, tuple[float, ...]] = {
    "P2": (7.070493e02, 0.0, 6.040814e02, 4.575831e01, 0.0, 7.070493e02, 1.805066e02, -3.454157e-01,
           0.0, 0.0, 1.0, 4.981016e-03),
    "R0_rect": (9.999128e-01, 1.009263e-02, -8.511932e-03, -1.012729e-02, 9.999406e-01, -4.037671e-03,
                8.470675e-03, 4.123522e-03, 9.999556e-01),
    "Tr_velo_to_cam": (6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02, -1.162982e-03, 2.749836e-03,
                       -9.999955e-01, -6.127237e-02, 9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01),
}  # fmt: skip
"""P2, R0_rect and Tr_velo_to_cam of the bundled KITTI object frame 000000
(``fuseseg_geo/samples/kitti_object/training/calib/000000.txt``), copied so that generation needs no file."""

KITTI_IMAGE_SIZE = (375, 1242)


def kitti_calibration() -> LidarCameraCalibration:
    """The calibration of the bundled KITTI frame 000000."""
    c = KITTI_000000_CALIBRATION
    return LidarCameraCalibration(
        np.reshape(c["P2"], (3, 4)), np.reshape(c["R0_rect"], (3, 3)), np.reshape(c["Tr_velo_to_cam"], (3, 4))
    )


@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that shapes a synthetic sample.

    Args:
        scene: object counts and placement.
        lidar: the simulated sensor's noise and resolution.
        render_scale: the camera image is ray cast at this fraction of its full size (1242 x 375 before
            ``image_scale``) and resized (bilinear).
        image_noise: standard deviation of the pixel noise.
        range_width: range-image columns over ``fov_deg`` (FuseSeg: 512).
        fov_deg: range-image azimuth field of view (FuseSeg: the labelled front 90 degrees).
    """

    scene: SceneConfig = field(default_factory=SceneConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    render_scale: float = 0.5
    image_noise: float = 0.01
    range_width: int = 512
    fov_deg: tuple[float, float] = (-45.0, 45.0)

    @classmethod
    def from_options(cls, **options: Any) -> SyntheticConfig:
        """Build a config from flat keyword options: any field of this class, of :class:`SceneConfig` or of
        :class:`~fuseseg.data.synthetic.raycast.LidarConfig`, e.g. ``cars=(0, 2), range_noise_m=0.0``.

        Raises:
            TypeError: an option names no field.
        """
        groups = {name: {f.name for f in dataclasses.fields(kind)} for name, kind in
                  (("scene", SceneConfig), ("lidar", LidarConfig), ("top", cls))}  # fmt: skip
        picked: dict[str, dict[str, Any]] = {"scene": {}, "lidar": {}, "top": {}}
        for key, value in options.items():
            group = next((g for g, names in groups.items() if key in names), None)
            if group is None:
                valid = sorted(set().union(*groups.values()) - {"scene", "lidar"})
                raise TypeError(f"unknown SyntheticScenes option {key!r}; valid options: {valid}")
            picked[group][key] = value
        top = picked["top"]
        scene = dataclasses.replace(top.pop("scene", SceneConfig()), **picked["scene"])
        lidar = dataclasses.replace(top.pop("lidar", LidarConfig()), **picked["lidar"])
        return cls(scene=scene, lidar=lidar, **top)


@dataclass(frozen=True)
class SyntheticFrame:
    """Everything the generator knows about one sample (for tests, figures and occlusion studies).

    Attributes:
        scene: the scene.
        sweep: the LiDAR sweep (points in KITTI order, true beam ids, parts, labels, noise-free surface points).
        image: ``(H, W, 3)`` float32 RGB in [0, 1].
        visible: ``(N,)`` bool true camera visibility of every point of the sweep.
        camera: the camera the image was rendered with.
    """

    scene: Scene
    sweep: LidarSweep
    image: np.ndarray
    visible: np.ndarray
    camera: Camera


class SyntheticScenes(Dataset[Sample]):
    """Seeded synthetic LiDAR + camera street scenes, in the sample format of every fuseseg data source.

    Args:
        num_samples: length of the dataset.
        seed: non-negative integer; sample ``i`` depends on ``(seed, i)`` only.
        **options: overrides of :class:`SyntheticConfig` (flat, see :meth:`SyntheticConfig.from_options`), or
            ``config=SyntheticConfig(...)``; ``calibration=LidarCameraCalibration`` (default: the bundled KITTI
            frame 000000's), ``image_size=(H, W)`` (default 375 x 1242), ``image_scale`` (default 1: a smaller
            camera image, e.g. 0.5 for 188 x 621, with ``P_rect`` scaled to match, for cheap CPU training; not
            to be confused with ``render_scale``, the internal ray-casting resolution), and, as for
            ``KittiObjectDataset``, ``projector=RangeProjector`` (default 64 x ``range_width`` over ``fov_deg``)
            and ``transform`` (applied to every sample, e.g. ``PairedAugmentation``).

    Example:
        >>> data = SyntheticScenes(4, seed=0)
        >>> sample = data[0]
        >>> tuple(sample["range_image"].shape), tuple(sample["image"].shape)
        ((5, 64, 512), (3, 375, 1242))
    """

    def __init__(self, num_samples: int, seed: int = 0, **options: Any) -> None:
        if not isinstance(num_samples, int) or num_samples < 0:
            raise ValueError(f"num_samples must be a non-negative int, got {num_samples!r}")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        calibration: LidarCameraCalibration = options.pop("calibration", None) or kitti_calibration()
        image_size: tuple[int, int] = tuple(options.pop("image_size", KITTI_IMAGE_SIZE))  # type: ignore[assignment]
        image_scale = options.pop("image_scale", 1.0)
        self.calibration, self.image_size = _scaled_camera(calibration, image_size, image_scale)
        self.transform: Callable[[Sample], Sample] | None = options.pop("transform", None)
        projector: RangeProjector | None = options.pop("projector", None)
        config = options.pop("config", None)
        self.config = dataclasses.replace(config, **options) if config else SyntheticConfig.from_options(**options)
        self.num_samples, self.seed = num_samples, seed
        self.sensor = SensorSpec.hdl64e()
        self.projector = projector or RangeProjector(
            64, self.config.range_width, fov_deg=self.config.fov_deg, mode="beam", sensor=self.sensor
        )
        self.camera = Camera(self.calibration.projection.numpy(), self.image_size)
        # render_scale is relative to the full-size image: a smaller image is ray cast at the same detail.
        self.render_scale = min(1.0, self.config.render_scale / image_scale)

    def __len__(self) -> int:
        return self.num_samples

    def _check_index(self, index: int) -> int:
        if not -self.num_samples <= index < self.num_samples:
            raise IndexError(f"index {index} out of range for SyntheticScenes of {self.num_samples} samples")
        return index % self.num_samples

    def frame(self, index: int) -> SyntheticFrame:
        """Generate sample ``index`` with all its ground truth (the scene, true beam ids, visibility)."""
        index = self._check_index(index)
        # Independent streams per stage: changing e.g. the LiDAR noise leaves the scene and the image unchanged.
        scene_seq, lidar_seq, camera_seq = np.random.SeedSequence([self.seed, index]).spawn(3)
        cfg = self.config
        scene = sample_scene(np.random.default_rng(scene_seq), cfg.scene)
        sweep = scan(scene, self.sensor.inclinations_deg, self.sensor.heights_m, np.random.default_rng(lidar_seq),
                     cfg.lidar)  # fmt: skip
        boxes = footprints(self.camera, scene.parts)  # the parts' image rectangles, for both camera passes
        image = render(scene, self.camera, np.random.default_rng(camera_seq), self.render_scale, cfg.image_noise, boxes)
        visible = camera_visibility(scene, self.camera, sweep.surface, sweep.points[:, :3], boxes=boxes)
        return SyntheticFrame(scene, sweep, image, visible, self.camera)

    def __getitem__(self, index: int) -> Sample:
        """Sample ``index``: the keys of :mod:`fuseseg.data.sample` plus ``point_camera_visible`` ``(N,)`` bool."""
        index = self._check_index(index)
        return self.to_sample(self.frame(index), index)

    def to_sample(self, frame: SyntheticFrame, index: int) -> Sample:
        """The sample of a frame generated by :meth:`frame` (``self[index] == self.to_sample(self.frame(index),
        index)``), for callers that want both without generating twice."""
        sample = build_sample(
            torch.from_numpy(frame.sweep.points),
            torch.from_numpy(frame.sweep.label),
            torch.from_numpy(np.ascontiguousarray(frame.image.transpose(2, 0, 1))),
            self.calibration,
            projector=self.projector,
            name=f"synthetic_{self.seed}_{index:06d}",
            beam_ids=None,  # recovered from the scan order, exactly as for a KITTI .bin sweep
        )
        visible = torch.from_numpy(frame.visible)
        sample["point_camera_visible"] = visible  # type: ignore[typeddict-unknown-key]
        if self.transform is None:
            return sample
        out = self.transform(sample)
        # A paired flip mirrors LiDAR, camera and image together (visibility is unchanged) and keeps the point
        # order, but transforms may rebuild the dict with the common keys only: put the flag back.
        if "point_camera_visible" not in out and out["points"].shape[0] == visible.shape[0]:
            out["point_camera_visible"] = visible  # type: ignore[typeddict-unknown-key]
        return out


def _scaled_camera(
    calibration: LidarCameraCalibration, image_size: tuple[int, int], scale: float
) -> tuple[LidarCameraCalibration, tuple[int, int]]:
    """Calibration and size of the camera image resized by ``scale`` (corner convention: ``x' = scale * x``)."""
    if not (isinstance(scale, (int, float)) and 0 < scale <= 4):
        raise ValueError(f"image_scale must be a number in (0, 4], got {scale!r}")
    if scale == 1:
        return calibration, image_size
    # KITTI pixel coordinates have the first pixel's centre at 0: u' + 0.5 = scale * (u + 0.5).
    offset = 0.5 * (scale - 1.0)
    resize = torch.tensor([[scale, 0.0, offset], [0.0, scale, offset], [0.0, 0.0, 1.0]], dtype=torch.float64)
    size = (max(1, round(image_size[0] * scale)), max(1, round(image_size[1] * scale)))
    return LidarCameraCalibration(resize @ calibration.p_rect, calibration.r_rect, calibration.velo_to_cam), size
