"""SyntheticScenes: determinism, labels on the analytic surfaces, scan-order beam ids, the common sample schema,
KITTI-like statistics and the true camera visibility."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from fuseseg.data import SyntheticScenes, collate
from fuseseg.data.sample import SAMPLE_KEYS, Sample, validate_sample
from fuseseg.data.synthetic import SyntheticFrame, kitti_calibration, objects
from fuseseg.data.synthetic.materials import Material
from fuseseg.data.synthetic.objects import Part
from fuseseg.data.synthetic.primitives import Box, GroundPlane
from fuseseg.data.synthetic.probe import knn_accuracy, person_features
from fuseseg.data.synthetic.raycast import LidarConfig, hits_by_part, scan
from fuseseg.data.synthetic.render import Camera, _pixel_geometry, camera_visibility, footprints, render
from fuseseg.data.synthetic.scene import Scene
from fuseseg_geo import LidarCameraCalibration, SensorSpec, beam_ids_from_scan_order

EXTRA_KEYS = {"point_camera_visible"}


@pytest.fixture(scope="module")
def data() -> SyntheticScenes:
    return SyntheticScenes(4, seed=3)


@pytest.fixture(scope="module")
def frames(data: SyntheticScenes) -> list[SyntheticFrame]:
    return [data.frame(i) for i in range(2)]


@pytest.fixture(scope="module")
def samples(data: SyntheticScenes, frames: list[SyntheticFrame]) -> list[Sample]:
    return [data.to_sample(frame, i) for i, frame in enumerate(frames)]


@pytest.fixture(scope="module")
def noise_free() -> list[SyntheticFrame]:
    data = SyntheticScenes(2, seed=11, range_noise_m=0.0)
    return [data.frame(i) for i in range(2)]


def _assert_samples_equal(a: Sample, b: Sample) -> None:
    assert a.keys() == b.keys()
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, b[key]), key  # type: ignore[literal-required]
        else:
            assert value == b[key], key  # type: ignore[literal-required]


class TestDeterminism:
    def test_sample_depends_on_seed_and_index_only(self, data: SyntheticScenes, samples: list[Sample]) -> None:
        fresh = SyntheticScenes(10, seed=3)  # another length, index 1 generated before index 0
        _assert_samples_equal(fresh[1], samples[1])
        _assert_samples_equal(pickle.loads(pickle.dumps(data))[0], samples[0])  # as in a DataLoader worker

    def test_different_seeds_and_indices_differ(self, samples: list[Sample]) -> None:
        other = SyntheticScenes(1, seed=4)[0]
        for a, b in ((samples[0], other), (samples[0], samples[1])):
            assert a["points"].shape != b["points"].shape or not torch.equal(a["points"], b["points"])
            assert not torch.equal(a["image"], b["image"])
        assert samples[0]["name"] == "synthetic_3_000000"

    def test_stages_draw_from_independent_streams(self) -> None:
        base = SyntheticScenes(1, seed=5).frame(0)
        quiet = SyntheticScenes(1, seed=5, range_noise_m=0.0).frame(0)
        np.testing.assert_array_equal(base.image, quiet.image)  # the LiDAR's noise does not move the scene
        np.testing.assert_array_equal(base.sweep.surface, quiet.sweep.surface)


class TestLabels:
    def test_labelled_points_lie_on_their_part(self, noise_free: list[SyntheticFrame]) -> None:
        for frame in noise_free:
            sweep, parts = frame.sweep, frame.scene.parts
            labels = frame.scene.part_labels
            np.testing.assert_array_equal(sweep.label, labels[sweep.part])
            assert set(np.unique(sweep.label)) == {0, 1, 2, 3}
            xyz = sweep.points[:, :3].astype(np.float64)
            for p in np.unique(sweep.part):
                sel = sweep.part == p
                # float32 storage costs at most ~5 um at 100 m; the surface points are exact.
                assert parts[p].shape.distance(xyz[sel]).max() < 2e-5
                assert parts[p].shape.distance(sweep.surface[sel]).max() < 1e-9

    def test_object_labels_follow_their_kind(self, noise_free: list[SyntheticFrame]) -> None:
        expected = {"car": 1, "pedestrian": 2, "cyclist": 3, "mannequin": 0, "building": 0, "tree": 0}
        for frame in noise_free:
            for obj in frame.scene.objects:
                labels = {p.label for p in frame.scene.parts[obj.parts]}
                assert labels == {expected.get(obj.kind, 0)}, obj.kind

    def test_noisy_points_stay_near_their_surface(self, data: SyntheticScenes, frames: list) -> None:
        frame = frames[0]
        xyz = frame.sweep.points[:, :3].astype(np.float64)
        error = np.linalg.norm(xyz - frame.sweep.surface, axis=1)
        assert error.max() < 6 * data.config.lidar.range_noise_m
        assert 0.5 * data.config.lidar.range_noise_m < error.std() * np.sqrt(np.pi / (np.pi - 2)) * 1.2


class TestScanOrder:
    def test_recovered_beam_ids_equal_the_generators(self, frames: list, noise_free: list) -> None:
        for frame in [*frames, *noise_free]:
            ids = beam_ids_from_scan_order(frame.sweep.points)
            np.testing.assert_array_equal(ids, frame.sweep.beam)
            assert int(ids.max()) == 63

    def test_beams_follow_the_sensor_table(self, noise_free: list[SyntheticFrame]) -> None:
        # Every return of beam b lies on the beam's cone z = h_b + rho * tan(incl_b) of SensorSpec.hdl64e().
        spec, sweep = SensorSpec.hdl64e(), noise_free[0].sweep
        xyz = sweep.points[:, :3].astype(np.float64)
        incl = np.radians(np.asarray(spec.inclinations_deg))[sweep.beam]
        height = np.asarray(spec.heights_m)[sweep.beam]
        residual = xyz[:, 2] - height - np.hypot(xyz[:, 0], xyz[:, 1]) * np.tan(incl)
        assert np.abs(residual).max() < 2e-5
        np.testing.assert_array_equal(spec.assign_beams(sweep.points), sweep.beam)

    def test_each_beam_is_one_turn_from_just_above_zero(self, noise_free: list[SyntheticFrame]) -> None:
        sweep = noise_free[0].sweep
        azimuth = np.arctan2(sweep.points[:, 1], sweep.points[:, 0])
        steps = LidarConfig().azimuth_steps
        assert 120_000 < sweep.points.shape[0] < 64 * steps
        for b in (0, 31, 63):
            turn = np.unwrap(azimuth[sweep.beam == b])
            assert turn[0] >= 0 and np.all(np.diff(turn) > 0) and turn[-1] < 2 * np.pi


class TestSchema:
    def test_keys_dtypes_and_shapes_match_the_kitti_loader(self, samples: list[Sample], kitti_root: Path) -> None:
        from fuseseg.data import KittiObjectDataset

        real = KittiObjectDataset(kitti_root)[0]
        for sample in samples:
            validate_sample(sample)
            assert set(sample) == set(SAMPLE_KEYS) | EXTRA_KEYS
            assert set(real) == set(SAMPLE_KEYS)
            for key in SAMPLE_KEYS:
                mine, theirs = sample[key], real[key]  # type: ignore[literal-required]
                if isinstance(theirs, torch.Tensor):
                    assert mine.dtype == theirs.dtype, key
                    assert mine.ndim == theirs.ndim, key
                    if key == "image":  # KITTI images vary in size (frame 000000: 370 x 1224); ours 375 x 1242
                        assert mine.shape == (3, 375, 1242) and theirs.shape[0] == 3
                    elif key in ("range_image", "mask", "labels", "index", "calibration"):
                        assert mine.shape == theirs.shape, key
                    else:
                        assert mine.shape[1:] == theirs.shape[1:], key
                else:
                    assert type(mine) is type(theirs), key
        batch = collate([samples[0], real, samples[1]])  # synthetic and real frames batch together
        assert batch["range_image"].shape == (3, 5, 64, 512)

    def test_calibration_is_the_bundled_frames(self, kitti_root: Path, samples: list[Sample]) -> None:
        bundled = LidarCameraCalibration.from_kitti_object(kitti_root / "training" / "calib" / "000000.txt")
        torch.testing.assert_close(kitti_calibration().projection, bundled.projection, rtol=0, atol=1e-12)
        torch.testing.assert_close(samples[0]["calibration"], bundled.projection, rtol=0, atol=1e-12)

    def test_visibility_key(self, samples: list[Sample]) -> None:
        for sample in samples:
            visible = sample["point_camera_visible"]  # type: ignore[typeddict-item]
            assert visible.dtype == torch.bool and visible.shape == sample["point_labels"].shape

    def test_transform_keeps_the_visibility(self, samples: list[Sample]) -> None:
        from fuseseg.data.transforms import PairedAugmentation

        flipped = SyntheticScenes(4, seed=3, transform=PairedAugmentation(flip_p=1.0, seed=0))[0]
        validate_sample(flipped)
        torch.testing.assert_close(flipped["points"][:, 1], -samples[0]["points"][:, 1])
        assert torch.equal(flipped["point_camera_visible"], samples[0]["point_camera_visible"])  # type: ignore[typeddict-item]

    def test_image_scale_renders_a_smaller_consistent_camera(self, samples: list[Sample]) -> None:
        small = SyntheticScenes(4, seed=3, image_scale=0.5)[0]
        validate_sample(small)
        assert small["image"].shape == (3, 188, 621)
        assert torch.equal(small["range_image"], samples[0]["range_image"])  # same scene and sweep
        # Same correspondences (up to pixels at the border), image positions scaled by one half.
        full = {tuple(p): q for p, q in zip(samples[0]["corr_range_xy"].tolist(), samples[0]["corr_image_xy"])}
        common = [(q, full[tuple(p)]) for p, q in zip(small["corr_range_xy"].tolist(), small["corr_image_xy"])
                  if tuple(p) in full]  # fmt: skip
        assert len(common) > 0.99 * len(full)
        mine, theirs = torch.stack([c[0] for c in common]), torch.stack([c[1] for c in common])
        torch.testing.assert_close(mine, 0.5 * theirs, atol=1e-3, rtol=0)

    def test_bad_options(self) -> None:
        with pytest.raises(TypeError, match="unknown SyntheticScenes option 'carz'"):
            SyntheticScenes(2, carz=(1, 2))
        with pytest.raises(ValueError, match="seed"):
            SyntheticScenes(2, seed=-1)
        with pytest.raises(IndexError):
            SyntheticScenes(2)[2]


class TestStatistics:
    def test_fill_and_correspondences_are_kitti_like(self, samples: list[Sample]) -> None:
        # KITTI (docs/paper.md): 85.7-89.5% of the 64 x 512 pixels filled, 17.3k-19.3k correspondences.
        for sample in samples:
            fill = sample["mask"].float().mean().item()
            assert 0.8 < fill < 0.96, fill
            assert 14_000 < sample["corr_mask"].shape[0] < 24_000
            valid = sample["mask"]
            counts = torch.bincount(sample["labels"][valid], minlength=4)
            assert counts[0] > 0.8 * valid.sum() and counts[1] > 0  # mostly background, some car

    def test_intensity_and_coordinates_near_kitti_normalisation(self, samples: list[Sample]) -> None:
        values = torch.cat([s["range_image"][:, s["mask"]] for s in samples], 1)
        mean = values.mean(1)
        # SqueezeSeg's means (x, y, z, range, intensity) = (10.88, 0.23, -1.04, 12.12, 0.21)
        torch.testing.assert_close(mean, torch.tensor([10.88, 0.23, -1.04, 12.12, 0.21]), atol=2.5, rtol=0.0)
        assert 0.1 < mean[4] < 0.35


def _occluder_scene() -> Scene:
    """A wall at 20 m, wider and taller than the camera's view, and directly in front of it at 8 m a box whose top
    is below the LiDAR: the box is the only thing that can hide a LiDAR return from the camera."""
    grey = Material((0.5, 0.5, 0.5), 0.3)
    scene = Scene([Part(GroundPlane(-1.73), grey, 0, 0)], -1.73, np.array([0.0, 0.0, 1.0]), [])
    scene.add("building", 20.0, 0.0, 0.0, [Part(Box(np.array([20.5, 0.0, 6.0]), np.array([0.5, 60.0, 8.0])),
                                                grey, 0, 0)])  # fmt: skip
    scene.add("car", 8.0, 0.0, 0.0, [Part(Box(np.array([8.0, 0.0, -1.0]), np.array([0.5, 1.0, 0.8])), grey, 1, 1)])
    return scene


class TestVisibility:
    def test_points_behind_an_occluder_are_flagged(self) -> None:
        scene = _occluder_scene()
        camera = Camera(kitti_calibration().projection.numpy(), (375, 1242))
        spec = SensorSpec.hdl64e()
        quiet = LidarConfig(range_noise_m=0.0, dropout=0.0)
        sweep = scan(scene, spec.inclinations_deg, spec.heights_m, np.random.default_rng(0), quiet)
        visible = camera_visibility(scene, camera, sweep.surface)
        uv, depth = camera.project(sweep.surface)
        inside = (depth > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < 1241.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < 374.5)
        # Independent truth: march the camera ray to each point near the box in the image and test the box's
        # interior (rays elsewhere cannot pass through it).
        box = scene.parts[2].shape
        assert isinstance(box, Box)
        box_uv = camera.project(box.corners())[0]
        near = inside & (uv >= box_uv.min(0) - 20).all(1) & (uv <= box_uv.max(0) + 20).all(1)
        rays = camera.center + np.linspace(0.0, 0.9999, 2000)[None, :, None] * (
            sweep.surface[near][:, None] - camera.center
        )
        occluded_truth = np.zeros_like(visible)
        occluded_truth[np.flatnonzero(near)[(np.abs(rays - box.center) < box.half).all(-1).any(1)]] = True
        assert occluded_truth.sum() > 100  # the band the LiDAR sees over and beside the box, the camera does not
        assert (occluded_truth & (sweep.part == 1)).sum() > 50  # on the wall, and on the ground
        assert not (occluded_truth & (sweep.part == 2)).any()  # the occluder itself is seen
        mismatch = int((visible != (inside & ~occluded_truth)).sum())
        # Only rays that clip a box corner for less than one march step may disagree.
        assert mismatch <= 0.01 * occluded_truth.sum(), (mismatch, int(occluded_truth.sum()))

    def test_visibility_in_random_scenes(self, samples: list[Sample]) -> None:
        for sample in samples:
            visible = sample["point_camera_visible"]  # type: ignore[typeddict-item]
            shown = sample["index"][sample["mask"]]
            calib = kitti_calibration()
            uv, depth = calib.project(sample["points"][shown, :3].double())
            xy = uv + 0.5
            inside = (depth > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < 1242) & (xy[:, 1] >= 0) & (xy[:, 1] < 375)
            assert int(inside.sum()) == sample["corr_mask"].shape[0]
            assert not (visible[shown] & ~inside).any()  # visible implies in the image
            occluded = int((inside & ~visible[shown]).sum())
            assert 100 < occluded < 0.1 * int(inside.sum()), occluded  # parallax: hundreds per frame


def test_person_like_classes_share_geometry_and_reflectance() -> None:
    """Colour carries information geometry does not: one seed, three kinds, identical shapes and intensity."""
    kinds = (objects.pedestrian, objects.mannequin, objects.cyclist)
    built = [make(np.random.default_rng(42), 10.0, 2.0, 0.3, -1.73, 1) for make in kinds]
    body = len(built[0])
    assert len(built[1]) == body and len(built[2]) > body  # the cyclist adds a bicycle
    for other in built[1:]:
        for a, b in zip(built[0], other[:body]):
            assert repr(a.shape) == repr(b.shape)
        assert {p.material.reflectance for p in other[:body]} == {p.material.reflectance for p in built[0]}
    colors = [{p.material.color for p in parts[:body]} for parts in built]
    assert len(colors[1]) == 1 and len(colors[0]) >= 2  # a mannequin is one colour; a pedestrian is not
    assert colors[0].isdisjoint(colors[2]) and colors[1].isdisjoint(colors[0])


def test_colour_separates_the_person_kinds_that_the_lidar_cannot() -> None:
    """The data design, measured without a network: leave-one-out 5-NN on hand-made per-object features."""
    data = SyntheticScenes(6, seed=7, pedestrians=(5, 5), cyclists=(5, 5), mannequins=(5, 5), cars=(2, 4))
    lidar, colour, kinds = (np.concatenate(f) for f in zip(*(person_features(data.frame(i)) for i in range(6))))
    assert np.bincount(kinds).min() >= 20
    lidar_acc, confusion = knn_accuracy(lidar, kinds)
    colour_acc, _ = knn_accuracy(colour, kinds)
    # pedestrians (0) vs mannequins (2): the LiDAR is at chance; colour is not
    ped_or_mannequin = confusion[np.ix_([0, 2], [0, 2])]
    assert np.trace(ped_or_mannequin) / ped_or_mannequin.sum() < 0.65
    assert lidar_acc < 0.6 and colour_acc > 0.9, (lidar_acc, colour_acc)


class TestShortcuts:
    """The per-frame shortcuts give the answers of the plain computations."""

    def test_hits_by_part_are_the_per_part_passes(self) -> None:
        part = np.random.default_rng(0).integers(-1, 180, 50_000)
        expected = [(int(p), np.flatnonzero(part == p)) for p in np.unique(part[part >= 0])]
        got = hits_by_part(part)
        assert [p for p, _ in got] == [p for p, _ in expected]
        assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, expected))
        assert hits_by_part(np.full(5, -1)) == [] and hits_by_part(np.zeros(0, dtype=np.int64)) == []
        wide = np.array([40_000, -1, 3, 40_000])  # ids past 16 bits sort as int64
        assert [(p, s.tolist()) for p, s in hits_by_part(wide)] == [(3, [2]), (40_000, [0, 3])]

    def test_shared_footprints_and_cached_rays_change_nothing(self, data: SyntheticScenes) -> None:
        frame = data.frame(1)
        scene, camera = frame.scene, data.camera
        boxes = footprints(camera, scene.parts)
        assert boxes == [camera.footprint(part) for part in scene.parts]
        cfg = data.config
        rng = lambda: np.random.default_rng(5)  # noqa: E731
        alone = render(scene, camera, rng(), data.render_scale, cfg.image_noise)
        np.testing.assert_array_equal(render(scene, camera, rng(), data.render_scale, cfg.image_noise, boxes), alone)
        directions = camera.pixel_rays(data.render_scale)
        np.testing.assert_array_equal(_pixel_geometry(camera, data.render_scale)[0], directions)
        surface, measured = frame.sweep.surface, frame.sweep.points[:, :3]
        np.testing.assert_array_equal(
            camera_visibility(scene, camera, surface, measured, boxes=boxes),
            camera_visibility(scene, camera, surface, measured),
        )
