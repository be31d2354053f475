import math

import numpy as np
import pytest
import torch

from fuseseg_geo import RangeProjector, SensorSpec, beam_ids_from_scan_order

FILL = {"000000": 0.895, "000001": 0.857}  # docs/paper.md "LiDAR geometry": fill fraction of the 64 x 512 image


def _point(azimuth_deg: float, distance: float = 10.0, z: float = -1.0, intensity: float = 0.5) -> list[float]:
    a = math.radians(azimuth_deg)
    return [distance * math.cos(a), distance * math.sin(a), z, intensity]


class TestRealFrames:
    def test_size_and_fill_fraction(self, frame):
        image = frame.range_image
        assert image.data.shape == (5, 64, 512) and image.data.dtype == torch.float32
        assert image.mask.shape == (64, 512) and image.mask.dtype == torch.bool
        assert image.mask.float().mean().item() == pytest.approx(FILL[frame.name], abs=0.01)

    def test_channels_are_the_shown_points(self, frame):
        image = frame.range_image
        index = image.index[image.mask]
        xyz = torch.from_numpy(frame.points[index.numpy(), :3])
        torch.testing.assert_close(image.data[:3][:, image.mask].T, xyz)
        torch.testing.assert_close(image.data[3][image.mask], xyz.norm(dim=1))
        torch.testing.assert_close(image.data[4][image.mask], torch.from_numpy(frame.points[index.numpy(), 3]))
        assert (image.data[:, ~image.mask] == 0).all() and (image.index[~image.mask] == -1).all()

    def test_rows_are_beams_and_pixel_map_is_consistent(self, frame):
        image = frame.range_image
        beams = torch.from_numpy(beam_ids_from_scan_order(frame.points))
        inside = image.pixel[:, 0] >= 0
        assert (image.pixel[inside, 0] == beams[inside]).all()
        shown = image.index[image.mask]
        rows, cols = torch.nonzero(image.mask, as_tuple=True)
        assert (image.pixel[shown] == torch.stack([rows, cols], 1)).all()
        # every point of the front 90 degrees has a pixel
        azimuth = np.degrees(np.arctan2(frame.points[:, 1], frame.points[:, 0]))
        front = torch.from_numpy((azimuth > -44.99) & (azimuth < 44.99))
        assert inside[front].all()

    def test_labels_travel_both_ways(self, frame):
        image = frame.range_image
        point_labels = torch.randint(0, 4, (image.num_points,), generator=torch.Generator().manual_seed(0))
        pixel_labels = image.points_to_pixels(point_labels, fill=-1)
        assert (pixel_labels[image.mask] == point_labels[image.index[image.mask]]).all()
        back = image.pixels_to_points(pixel_labels, fill=-7)
        winners = image.index[image.mask]
        assert (back[winners] == point_labels[winners]).all()  # the shown points get their own label back
        inside = image.pixel[:, 0] >= 0
        assert (back[~inside] == -7).all()
        # a point that lost its pixel takes the winner's label
        loser = torch.nonzero(
            inside
            & (
                image.index[image.pixel[:, 0].clamp_min(0), image.pixel[:, 1].clamp_min(0)]
                != torch.arange(image.num_points)
            )
        )[0, 0]
        row, col = image.pixel[loser]
        assert back[loser] == point_labels[image.index[row, col]]
        multi = image.points_to_pixels(torch.stack([point_labels, -point_labels], 1))
        assert multi.shape == (2, 64, 512)
        assert image.pixels_to_points(multi).shape == (image.num_points, 2)

    def test_shuffled_with_beam_ids_gives_the_same_image(self, frame):
        beams = beam_ids_from_scan_order(frame.points)
        order = np.random.default_rng(1).permutation(len(frame.points))
        shuffled = RangeProjector()(frame.points[order], beam_ids=beams[order])
        torch.testing.assert_close(shuffled.data, frame.range_image.data)
        original_index = torch.from_numpy(order)[shuffled.index.clamp_min(0)]
        assert (original_index[shuffled.mask] == frame.range_image.index[shuffled.mask]).all()

    def test_shuffled_without_beam_ids_raises(self, frame):
        order = np.random.default_rng(2).permutation(len(frame.points))
        with pytest.raises(ValueError, match="scan order gives .* beams, expected 64"):
            RangeProjector()(frame.points[order])

    def test_table_beams_for_shuffled_points(self, frame):
        order = np.random.default_rng(3).permutation(len(frame.points))
        image = RangeProjector(sensor=SensorSpec.hdl64e(), beam_source="table")(frame.points[order])
        agree = (image.mask == frame.range_image.mask).float().mean()
        assert agree > 0.995

    def test_spherical_mode_has_more_holes_and_collisions(self, frame):
        beam = frame.range_image
        spherical = RangeProjector(mode="spherical")(frame.points)
        assert spherical.mask.float().mean() < beam.mask.float().mean() - 0.05
        collisions = lambda img: int((img.pixel[:, 0] >= 0).sum()) - int(img.mask.sum())  # noqa: E731
        assert collisions(spherical) > collisions(beam)

    def test_full_turn(self, frame):
        image = RangeProjector(64, 2048, fov_deg=(-180.0, 180.0))(frame.points)
        assert image.data.shape == (5, 64, 2048)
        assert (image.pixel[:, 0] >= 0).all()


class TestConventions:
    def test_columns_and_centre_tiebreak(self):
        points = torch.tensor([_point(44.9), _point(0.01), _point(-44.9), _point(90.0)])
        image = RangeProjector()(points, beam_ids=torch.tensor([5, 5, 5, 5]))
        assert image.pixel.tolist() == [[5, 0], [5, 255], [5, 511], [-1, -1]]

    def test_nearest_azimuth_to_the_pixel_centre_wins(self):
        width_deg = 90.0 / 512
        centre = 45.0 - 100.5 * width_deg  # centre azimuth of column 100
        points = torch.tensor([_point(centre + 0.4 * width_deg), _point(centre - 0.1 * width_deg), _point(centre)])
        image = RangeProjector()(points, beam_ids=torch.tensor([3, 3, 3]))
        assert image.index[3, 100] == 2
        image = RangeProjector()(points[:2], beam_ids=torch.tensor([3, 3]))
        assert image.index[3, 100] == 1

    def test_ties_go_to_the_lower_index_whatever_the_order(self):
        points = torch.tensor([_point(10.0, 5.0), _point(10.0, 20.0)])  # same azimuth, other distance
        for order in ([0, 1], [1, 0]):
            image = RangeProjector()(points[order], beam_ids=torch.tensor([7, 7]))
            assert image.index[7, image.pixel[0, 1]] == 0

    def test_point_zero_is_kept(self):
        # semantic-kitti-api's `proj_idx > 0` mask drops the point with index 0
        points = torch.tensor([_point(0.5), _point(-20.0)])
        image = RangeProjector()(points, beam_ids=torch.tensor([0, 1]))
        row, col = image.pixel[0]
        assert image.mask[row, col] and image.index[row, col] == 0
        assert image.pixels_to_points(torch.full((64, 512), 3))[0] == 3

    def test_invalid_points_get_no_pixel(self):
        points = torch.tensor([_point(1.0), [float("nan"), 0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 0.0], _point(2.0)])
        image = RangeProjector()(points, beam_ids=torch.tensor([1, 1, 1, 2]))
        assert image.pixel[1].tolist() == [-1, -1] and image.pixel[2].tolist() == [-1, -1]
        assert int(image.mask.sum()) == 2 and torch.isfinite(image.data).all()

    def test_beam_id_minus_one_gets_no_pixel(self):
        image = RangeProjector()(torch.tensor([_point(1.0), _point(2.0)]), beam_ids=torch.tensor([3, -1]))
        assert image.pixel[1].tolist() == [-1, -1] and int(image.mask.sum()) == 1

    @pytest.mark.parametrize("ids", [[64, 0], [0, -2]])
    def test_out_of_range_beam_ids_raise(self, ids):
        with pytest.raises(ValueError, match="beam_ids hold values .* outside 64 rows"):
            RangeProjector()(torch.tensor([_point(1.0), _point(2.0)]), beam_ids=torch.tensor(ids))
        with pytest.raises(ValueError, match="outside the 32 rings of sensor 'Velodyne HDL-32E"):
            RangeProjector(32, 512, sensor=SensorSpec.nuscenes())(
                torch.tensor([_point(1.0), _point(2.0)]), beam_ids=torch.tensor([32, 0])
            )

    def test_no_return_points_in_a_kitti_sweep(self, frames):
        # sensors write (0, 0, 0) for "no return": such points get no beam of their own and no pixel
        points = frames["000000"].points
        holes = np.sort(np.random.default_rng(4).choice(len(points), 10, replace=False))
        with_holes = points.copy()
        with_holes[holes, :3] = 0.0
        image = RangeProjector()(with_holes)
        assert (image.pixel[torch.from_numpy(holes)] == -1).all()
        reference = RangeProjector()(np.delete(points, holes, 0))
        kept = torch.from_numpy(np.setdiff1d(np.arange(len(points)), holes))
        assert torch.equal(image.pixel[kept], reference.pixel)
        torch.testing.assert_close(image.data, reference.data)

    def test_empty_sweep(self):
        image = RangeProjector()(np.zeros((0, 4), np.float32))
        assert not image.mask.any() and image.pixel.shape == (0, 2) and (image.index == -1).all()

    def test_xyz_only_and_float64(self):
        points = torch.tensor([_point(1.0)[:3]], dtype=torch.float64)
        image = RangeProjector()(points, beam_ids=torch.tensor([0]))
        assert image.data.dtype == torch.float32 and image.data[4].abs().sum() == 0

    def test_spherical_rows(self):
        points = torch.tensor([[10.0, 0.0, 10.0 * math.tan(math.radians(1.9)), 0.0]])
        image = RangeProjector(64, 512, mode="spherical", vertical_fov_deg=(-25.0, 2.0))(points)
        assert image.pixel[0, 0] == math.floor((2.0 - 1.9) / 27.0 * 64)


class TestBadInput:
    @pytest.mark.parametrize("shape", [(10,), (10, 2), (10, 5)])
    def test_points_shape(self, shape):
        with pytest.raises(ValueError, match="points"):
            RangeProjector()(torch.zeros(shape))

    def test_points_dtype(self):
        with pytest.raises(TypeError, match="floating"):
            RangeProjector()(torch.zeros(3, 4, dtype=torch.int32), beam_ids=torch.zeros(3, dtype=torch.int64))

    def test_beam_ids(self):
        with pytest.raises(ValueError, match="beam_ids"):
            RangeProjector()(torch.zeros(3, 4), beam_ids=torch.zeros(2, dtype=torch.int64))
        with pytest.raises(TypeError, match="beam_ids"):
            RangeProjector()(torch.zeros(3, 4), beam_ids=torch.zeros(3))

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"mode": "zenith"},
            {"fov_deg": (45.0, -45.0)},
            {"height": 0},
            {"beam_source": "x"},
            {"height": 32, "beam_source": "table"},
            {"beam_source": "table"},  # height 64 does not make the projector pick the HDL-64E table
            {"winner": "first"},
            {"azimuth_origin_deg": float("nan")},
            {"height": 64, "sensor": SensorSpec.nuscenes()},
            {"vertical_fov_deg": (5.0, 1.0)},
        ],
    )
    def test_constructor(self, kwargs):
        with pytest.raises(ValueError):
            RangeProjector(**kwargs)

    def test_value_maps(self, frame):
        with pytest.raises(ValueError, match="values"):
            frame.range_image.pixels_to_points(torch.zeros(64, 511))
        with pytest.raises(ValueError, match="values"):
            frame.range_image.points_to_pixels(torch.zeros(3))


def _elevation(xyz: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))


class TestAnyRig:
    def nuscenes_projector(self) -> RangeProjector:
        return RangeProjector(32, 1024, (-180.0, 180.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0)

    def test_nuscenes_rows_from_the_ring_column(self, nuscenes):
        image = self.nuscenes_projector()(nuscenes.points, beam_ids=nuscenes.ring)
        assert image.data.shape == (5, 32, 1024)
        # every point has a pixel, on row 31 - ring (ring 0 is the lowest beam, row 0 the top one)
        assert (image.pixel[:, 0] == 31 - torch.from_numpy(nuscenes.ring)).all()
        shown = image.index[image.mask].numpy()
        rows = torch.nonzero(image.mask)[:, 0].numpy()
        medians = np.array([np.median(_elevation(nuscenes.points[shown[rows == r]])) for r in range(32)])
        assert np.all(np.diff(medians) < 0)  # the image's rows, top to bottom
        point_rows = image.pixel[:, 0].numpy()
        all_medians = np.array([np.median(_elevation(nuscenes.points[point_rows == r])) for r in range(32)])
        np.testing.assert_allclose(all_medians, SensorSpec.nuscenes().inclinations_deg, atol=0.1)
        # the fill fraction is the share of distinct (row, col) pixels the points reach
        distinct = np.unique(image.pixel.numpy(), axis=0)
        assert int(image.mask.sum()) == len(distinct)
        assert 0.5 < image.mask.float().mean() < 1.0

    def test_forward_is_the_centre_in_both_frames(self):
        kitti = RangeProjector(32, 1024, (-180.0, 180.0))
        nuscenes = self.nuscenes_projector()
        ids = torch.tensor([0, 0, 0])
        # forward, left, right: KITTI x forward / y left; nuScenes y forward / -x left
        kitti_points = torch.tensor([[10.0, 0.01, 0.0], [0.01, 10.0, 0.0], [0.01, -10.0, 0.0]])
        nuscenes_points = torch.stack([-kitti_points[:, 1], kitti_points[:, 0], kitti_points[:, 2]], 1)
        a = kitti(kitti_points, beam_ids=ids).pixel[:, 1]
        b = nuscenes(nuscenes_points, beam_ids=ids).pixel[:, 1]
        assert a.tolist() == b.tolist()
        assert a[0] == 511 and a[1] == 256 and a[2] == 767  # just left of forward, of left, of right

    def test_origin_rotates_the_image(self, frame):
        # the KITTI sweep written in nuScenes' axes (x right, y forward) with origin 90 gives the same image
        points = frame.points
        turned = np.stack([-points[:, 1], points[:, 0], points[:, 2], points[:, 3]], 1)
        beams = beam_ids_from_scan_order(points)
        a = RangeProjector(64, 2048, (-180.0, 180.0))(points, beam_ids=beams)
        b = RangeProjector(64, 2048, (-180.0, 180.0), azimuth_origin_deg=90.0)(turned, beam_ids=beams)
        assert (a.pixel == b.pixel).all(1).float().mean() > 0.9999  # float round-off at column edges only
        assert (a.mask == b.mask).float().mean() > 0.9999

    def test_cropped_field_of_view(self, nuscenes):
        image = RangeProjector(32, 256, (-45.0, 45.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0)(
            nuscenes.points, beam_ids=nuscenes.ring
        )
        azimuth = np.degrees(np.arctan2(nuscenes.points[:, 0], nuscenes.points[:, 1]))  # from y forward, + right
        inside = image.pixel[:, 0] >= 0
        front = torch.from_numpy(np.abs(azimuth) < 44.99)
        assert inside[front].all() and not inside[torch.from_numpy(np.abs(azimuth) > 45.01)].any()

    def test_opencalib_rows_from_a_fitted_table(self, opencalib):
        cloud = opencalib.cloud
        points = np.stack([cloud["x"], cloud["y"], cloud["z"], cloud["intensity"]], 1)
        sensor = SensorSpec.fit(points, cloud["ring"].astype(np.int64), name="opencalib")
        image = RangeProjector(64, 2048, (-180.0, 180.0), sensor=sensor)(points, beam_ids=cloud["ring"])
        shown = image.index[image.mask].numpy()
        rows = torch.nonzero(image.mask)[:, 0].numpy()
        medians = np.array([np.median(_elevation(points[shown[rows == r]])) for r in range(64)])
        assert np.all(np.diff(medians) < 0)

    def test_range_winner_is_the_closest_point(self, frame):
        image = RangeProjector(64, 2048, (-180.0, 180.0), mode="spherical", winner="range")(frame.points)
        rng = np.linalg.norm(frame.points[:, :3].astype(np.float64), axis=1)
        pixel = image.pixel.numpy()
        inside = pixel[:, 0] >= 0
        linear = pixel[inside, 0] * 2048 + pixel[inside, 1]
        best = np.full(64 * 2048, np.inf)
        np.minimum.at(best, linear, rng[inside])
        shown = image.index.numpy().reshape(-1)
        assert np.array_equal(shown >= 0, np.isfinite(best))
        np.testing.assert_array_equal(rng[shown[shown >= 0]], best[np.isfinite(best)])


def _projector(one_pass: bool, *args, **kwargs) -> RangeProjector:
    projector = RangeProjector(*args, **kwargs)
    projector._one_pass = one_pass  # the accelerator's path (one pass over the batch), checked here on the CPU
    return projector


@pytest.mark.parametrize("one_pass", [False, True], ids=["per-sweep", "one-pass"])
class TestBatched:
    @pytest.mark.parametrize(
        "kwargs",
        [{}, {"height": 64, "width": 2048, "fov_deg": (-180.0, 180.0), "mode": "spherical"}],
        ids=["beam", "spherical"],
    )
    def test_list_equals_single_calls(self, frames, kwargs, one_pass):
        projector = _projector(one_pass, **kwargs)
        sweeps = [frames["000000"].points, frames["000001"].points, frames["000000"].points[:60000]]
        sweeps[2] = sweeps[2][beam_ids_from_scan_order(sweeps[2]) < 64] if kwargs else frames["000001"].points
        batch = projector(sweeps)
        assert (
            batch.is_batched and batch.data.shape[:2] == (3, 5) and batch.lengths.tolist() == [len(s) for s in sweeps]
        )
        for b, (single_points, part) in enumerate(zip(sweeps, batch.unbind())):
            single = projector(single_points)
            assert torch.equal(part.data, single.data) and torch.equal(part.index, single.index)
            assert torch.equal(part.mask, single.mask) and torch.equal(part.pixel, single.pixel)
            assert (batch.pixel[b, len(single_points) :] == -1).all()

    def test_padded_batch_with_ring_ids(self, nuscenes, one_pass):
        projector = _projector(
            one_pass, 32, 1024, (-180.0, 180.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0
        )
        n = len(nuscenes.points)
        padded = np.zeros((2, n, 4), np.float32)
        padded[0] = nuscenes.points
        padded[1, : n // 2] = nuscenes.points[::2][: n // 2]
        rings = np.full((2, n), 99, np.int64)  # the padding is never read
        rings[0], rings[1, : n // 2] = nuscenes.ring, nuscenes.ring[::2][: n // 2]
        batch = projector(torch.from_numpy(padded), beam_ids=torch.from_numpy(rings), lengths=[n, n // 2])
        first, second = batch.unbind()
        single = projector(nuscenes.points, beam_ids=nuscenes.ring)
        assert torch.equal(first.data, single.data) and torch.equal(first.pixel, single.pixel)
        half = projector(nuscenes.points[::2][: n // 2], beam_ids=nuscenes.ring[::2][: n // 2])
        assert torch.equal(second.index, half.index) and torch.equal(second.pixel, half.pixel)

    def test_empty_sweep_in_a_batch(self, frames, one_pass):
        points = frames["000000"].points
        batch = _projector(one_pass)([np.zeros((0, 4), np.float32), points])
        assert not batch.mask[0].any() and (batch.index[0] == -1).all()
        assert torch.equal(batch.index[1], frames["000000"].range_image.index)

    def test_scan_order_error_names_the_sweep(self, frames, one_pass):
        points = frames["000000"].points
        shuffled = points[np.random.default_rng(5).permutation(len(points))]
        with pytest.raises(ValueError, match="sweep 1: points do not look like a sweep in scan order"):
            _projector(one_pass)([points, shuffled])

    def test_bad_batches(self, frames, one_pass):
        points = frames["000000"].points
        projector = _projector(one_pass)
        with pytest.raises(ValueError, match="lengths"):
            projector(torch.zeros(2, 10, 4), lengths=[11, 3])
        with pytest.raises(ValueError, match="one \\(N_b,\\) array per sweep"):
            projector([points, points], beam_ids=[np.zeros(len(points), np.int64)])
        with pytest.raises(ValueError, match="unbind"):
            projector([points, points]).pixels_to_points(torch.zeros(64, 512))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
class TestCuda:
    @pytest.mark.parametrize("mode", ["beam", "spherical"])
    def test_batch_on_the_device_equals_the_cpu(self, frames, mode):
        projector = RangeProjector(64, 2048, (-180.0, 180.0), mode=mode)
        sweeps = [torch.from_numpy(frames[name].points) for name in ("000000", "000001")]
        cpu = projector(sweeps)
        cuda = projector([s.cuda() for s in sweeps])
        assert cuda.data.is_cuda and torch.equal(cuda.index.cpu(), cpu.index)
        assert torch.equal(cuda.data.cpu(), cpu.data) and torch.equal(cuda.pixel.cpu(), cpu.pixel)
