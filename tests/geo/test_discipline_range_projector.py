"""RangeProjector and RangeImage: smoke, exceptions, shapes, values against numpy re-derivations, gradients, compile.

References:
    - ``mode="spherical"``, full turn, ``winner="range"``: semantic-kitti-api's ``LaserScan.do_range_projection``
      written out in numpy below (``yaw = -arctan2(y, x)``, ``pitch = arcsin(z / depth)``,
      ``proj_x = 0.5 (yaw / pi + 1) W``, ``proj_y = (1 - (pitch + |fov_down|) / fov) H``, floor, then the points
      written in order of decreasing depth so the nearest one wins). Two documented differences: semantic-kitti-api
      clamps points outside the vertical field of view onto the border rows, the projector gives them no pixel (the
      reference is run on the points inside, and the others are checked to have no pixel); and its depth sort
      leaves equal depths to the sort, where the projector takes the lower index (the reference writes equal
      depths in decreasing index order).
    - ``mode="beam"``: the module docstring's rule in numpy: column ``floor((fov_max - phi) / (fov_max - fov_min) W)``
      with ``phi`` the azimuth from the forward direction wrapped to ``[-180, 180)`` deg, the row from the beam ids
      (through the sensor's ``rings``, or a table's ``argmin |incl_b - atan2(z - h_b, rho)|``), and per pixel the
      point nearest the column's centre azimuth, the lower index on ties.

Gradients: ``pixel`` / ``index`` / ``mask`` are integer maps, piecewise constant in the coordinates. ``data`` is
float32 whatever the input, so there is no float64 gradcheck of the image; its gradient w.r.t. the points is the
selection of the shown points, checked against that closed form.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fuseseg_geo import RangeImage, RangeProjector, SensorSpec, beam_ids_from_scan_order

_CHANNELS = 5  # x, y, z, range, intensity


class _Image:
    """A reference image: ``index (H, W)`` (-1 empty), ``data (5, H, W)``, ``pixel (N, 2)`` (-1 outside)."""

    def __init__(self, points: np.ndarray, index: np.ndarray, pixel: np.ndarray) -> None:
        xyz = points[:, :3].astype(np.float64)
        table = np.concatenate([xyz, np.linalg.norm(xyz, axis=1, keepdims=True), points[:, 3:4]], 1)
        shown = index >= 0
        self.index, self.pixel = index, pixel
        self.data = np.zeros((_CHANNELS, *index.shape), dtype=np.float32)
        self.data[:, shown] = table[index[shown]].T.astype(np.float32)

    def assert_equal(self, image: RangeImage) -> None:
        np.testing.assert_array_equal(image.index.cpu().numpy(), self.index)
        np.testing.assert_array_equal(image.mask.cpu().numpy(), self.index >= 0)
        np.testing.assert_array_equal(image.pixel.cpu().numpy(), self.pixel)
        np.testing.assert_allclose(image.data.cpu().numpy(), self.data, rtol=1e-6, atol=1e-6)


def _semantic_kitti(points: np.ndarray, height: int, width: int, fov_up: float, fov_down: float) -> _Image:
    """semantic-kitti-api's do_range_projection on ``points (N, 4)`` (all inside the vertical field of view)."""
    fov_up_rad, fov_down_rad = fov_up / 180.0 * np.pi, fov_down / 180.0 * np.pi
    fov = abs(fov_down_rad) + abs(fov_up_rad)
    xyz = points[:, :3].astype(np.float64)
    depth = np.linalg.norm(xyz, 2, axis=1)
    yaw = -np.arctan2(xyz[:, 1], xyz[:, 0])
    pitch = np.arcsin(xyz[:, 2] / depth)
    proj_x = np.floor(0.5 * (yaw / np.pi + 1.0) * width)
    proj_y = np.floor((1.0 - (pitch + abs(fov_down_rad)) / fov) * height)
    proj_x = np.maximum(0, np.minimum(width - 1, proj_x)).astype(np.int64)
    proj_y = np.maximum(0, np.minimum(height - 1, proj_y)).astype(np.int64)
    indices = np.arange(len(points))
    order = np.lexsort((-indices, -depth))  # decreasing depth; equal depths: the lower index is written last
    index = np.full((height, width), -1, dtype=np.int64)
    index[proj_y[order], proj_x[order]] = indices[order]  # the last write wins: the nearest point
    return _Image(points, index, np.stack([proj_y, proj_x], 1))


def _beam_reference(
    points: np.ndarray,
    rows: np.ndarray,
    height: int,
    width: int,
    fov_deg: tuple[float, float] = (-45.0, 45.0),
    origin_deg: float = 0.0,
) -> _Image:
    """The beam-mode rule on ``points (N, 4)`` with ``rows (N,)`` (-1: no beam)."""
    xyz = points[:, :3].astype(np.float64)
    rng = np.linalg.norm(xyz, axis=1)
    phi = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) - origin_deg
    phi = (phi + 180.0) % 360.0 - 180.0
    low, high = fov_deg
    bins = (high - phi) / (high - low) * width
    with np.errstate(invalid="ignore"):
        col = np.floor(bins)
        if fov_deg == (-180.0, 180.0):
            col = np.minimum(col, width - 1)  # phi == -180 is the right edge of a full turn
        inside = np.isfinite(rng) & (rng > 0) & (col >= 0) & (col < width) & (rows >= 0) & (rows < height)
    pixel = np.where(inside[:, None], np.stack([rows, np.nan_to_num(col)], 1), -1).astype(np.int64)
    index = np.full((height, width), -1, dtype=np.int64)
    candidates = np.flatnonzero(inside)
    key = np.abs(bins - col - 0.5)[candidates]  # distance to the column's centre azimuth, in columns
    linear = pixel[candidates, 0] * width + pixel[candidates, 1]
    order = np.lexsort((candidates, key, linear))  # per pixel: smallest key, then the lowest index
    first = np.ones(len(order), dtype=bool)
    first[1:] = linear[order][1:] != linear[order][:-1]
    winners = candidates[order][first]
    index.reshape(-1)[linear[order][first]] = winners
    return _Image(points, index, pixel)


def _table_rows(points: np.ndarray, sensor: SensorSpec) -> np.ndarray:
    """Beam of every point from a sensor table: ``argmin_b |incl_b - atan2(z - h_b, rho)|`` (degrees)."""
    xyz = points[:, :3].astype(np.float64)
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    elevation = np.degrees(np.arctan2(xyz[:, 2:3] - np.asarray(sensor.heights_m)[None], rho[:, None]))
    return np.abs(elevation - np.asarray(sensor.inclinations_deg)[None]).argmin(1)


def _sweep(num: int, seed: int, elevation_deg: tuple[float, float] = (-24.0, 2.0)) -> np.ndarray:
    """``(N, 4)`` float32 points all around the sensor, elevations in a range, intensities in [0, 1)."""
    rng = np.random.default_rng(seed)
    azimuth = rng.uniform(-np.pi, np.pi, num)
    elevation = np.radians(rng.uniform(*elevation_deg, num))
    distance = rng.uniform(2.0, 60.0, num)
    xyz = np.stack(
        [distance * np.cos(elevation) * np.cos(azimuth), distance * np.cos(elevation) * np.sin(azimuth),
         distance * np.sin(elevation)], 1
    )  # fmt: skip
    return np.concatenate([xyz, rng.uniform(0.0, 1.0, (num, 1))], 1).astype(np.float32)


class TestRangeProjector:
    @pytest.mark.parametrize("mode", ["beam", "spherical"])
    def test_smoke(self, mode: str, device: torch.device, dtype: torch.dtype) -> None:
        points = torch.tensor(
            [[10.0, 0.0, -1.0, 0.5], [10.0, 5.0, -1.0, 0.2], [0.0, 0.0, 0.0, 0.0]], device=device, dtype=dtype
        )
        image = RangeProjector(64, 512, mode=mode)(points, beam_ids=torch.tensor([40, 41, 42], device=device))
        assert image.data.shape == (5, 64, 512) and image.data.dtype == torch.float32
        assert image.mask.dtype == torch.bool and image.index.dtype == image.pixel.dtype == torch.int64
        assert image.data.device.type == image.pixel.device.type == device.type
        assert not image.is_batched and image.num_points == 3 and (image.height, image.width) == (64, 512)
        moved = image.to(device)
        assert torch.equal(moved.index, image.index) and torch.equal(moved.data, image.data)
        assert image.pixel[:, 1].tolist() == [256, 104, -1]  # the docstring's columns; (0, 0, 0) has no pixel
        if mode == "beam":
            assert image.pixel[:, 0].tolist() == [40, 41, -1]
        row, col = image.pixel[1].tolist()
        assert image.index[row, col] == 1 and image.data[:, row, col].cpu().tolist() == pytest.approx(
            [10.0, 5.0, -1.0, math.sqrt(126.0), 0.2], rel=1e-2
        )

    @pytest.mark.parametrize(
        ("kwargs", "error", "match"),
        [
            ({"mode": "zenith"}, ValueError, "mode must be"),
            ({"beam_source": "ring"}, ValueError, "beam_source must be"),
            ({"winner": "first"}, ValueError, "winner must be"),
            ({"height": 0}, ValueError, "height and width"),
            ({"width": 2.5}, ValueError, "height and width"),
            ({"fov_deg": (45.0, -45.0)}, ValueError, "fov_deg"),
            ({"fov_deg": (-190.0, 45.0)}, ValueError, "fov_deg"),
            ({"vertical_fov_deg": (5.0, 1.0)}, ValueError, "vertical_fov_deg"),
            ({"vertical_fov_deg": (-95.0, 1.0)}, ValueError, "vertical_fov_deg"),
            ({"azimuth_origin_deg": math.inf}, ValueError, "azimuth_origin_deg"),
            ({"azimuth_origin_deg": 400.0}, ValueError, "azimuth_origin_deg"),
            ({"sensor": "hdl64e"}, TypeError, "sensor must be a SensorSpec"),
            ({"height": 64, "sensor": SensorSpec.vlp16()}, ValueError, "has 16 beams but height=64"),
            ({"beam_source": "table"}, ValueError, "beam_source='table' needs sensor="),
        ],
    )
    def test_exception_constructor(self, kwargs: dict, error: type[Exception], match: str) -> None:
        with pytest.raises(error, match=match):
            RangeProjector(**kwargs)

    @pytest.mark.parametrize(
        ("points", "kwargs", "error", "match"),
        [
            (torch.zeros(10), {}, ValueError, "points"),
            (torch.zeros(10, 5), {}, ValueError, "points"),
            (torch.zeros(2, 10, 2), {}, ValueError, "points"),
            (torch.zeros(0, 10, 4), {}, ValueError, "points must hold at least one sweep"),
            ([], {}, ValueError, "points must hold at least one sweep"),
            ([[1.0, 2.0, 3.0]], {}, TypeError, r"points\[0\]"),
            ([torch.zeros(3, 4), torch.zeros(3, 2)], {}, ValueError, r"points\[1\]"),
            (torch.zeros(3, 4, dtype=torch.int32), {"beam_ids": torch.zeros(3, dtype=torch.int64)}, TypeError,
             "points must be floating"),
            (torch.zeros(3, 4), {"beam_ids": torch.zeros(2, dtype=torch.int64)}, ValueError, "beam_ids"),
            (torch.zeros(3, 4), {"beam_ids": torch.zeros(3)}, TypeError, "beam_ids must be an integer"),
            (torch.ones(2, 4), {"beam_ids": torch.tensor([0, 64])}, ValueError, "beam_ids hold values 0..64"),
            (torch.ones(2, 4), {"beam_ids": torch.tensor([-2, 0])}, ValueError, "beam_ids hold values -2..0"),
            (torch.zeros(2, 10, 4), {"lengths": [11, 3]}, ValueError, "lengths"),
            (torch.zeros(2, 10, 4), {"lengths": [3]}, ValueError, "lengths"),
            ([torch.zeros(3, 4)], {"lengths": [3]}, ValueError, "lengths is for a padded"),
            ([torch.zeros(3, 4)] * 2, {"beam_ids": [torch.zeros(3, dtype=torch.int64)]}, ValueError,
             r"beam_ids must be a list of one \(N_b,\) array per sweep \(2\)"),
            (torch.zeros(2, 3, 4), {"beam_ids": torch.zeros(2, 2, dtype=torch.int64)}, ValueError,
             r"Invalid shape for beam_ids, expected \(2, N\)"),
        ],
    )  # fmt: skip
    def test_exception_call(self, points: object, kwargs: dict, error: type[Exception], match: str) -> None:
        with pytest.raises(error, match=match):
            RangeProjector()(points, **kwargs)  # type: ignore[arg-type]

    def test_exception_scan_order(self, frames: dict) -> None:
        points = frames["000000"].points
        shuffled = points[np.random.default_rng(0).permutation(len(points))]
        with pytest.raises(ValueError, match="points do not look like a sweep in scan order"):
            RangeProjector()(shuffled)
        with pytest.raises(ValueError, match="sweep 1: points do not look like a sweep in scan order"):
            RangeProjector()([points, shuffled])

    def test_exception_range_image(self) -> None:
        image = RangeProjector(4, 8, mode="spherical")(torch.from_numpy(_sweep(20, seed=0)))
        with pytest.raises(ValueError, match="values"):
            image.pixels_to_points(torch.zeros(4, 7))
        with pytest.raises(ValueError, match="values must have one row per point"):
            image.points_to_pixels(torch.zeros(19))
        batch = RangeProjector(4, 8, mode="spherical")([torch.from_numpy(_sweep(5, seed=1))] * 2)
        with pytest.raises(ValueError, match="unbind"):
            batch.pixels_to_points(torch.zeros(4, 8))
        with pytest.raises(ValueError, match="unbind"):
            batch.points_to_pixels(torch.zeros(5))

    @pytest.mark.parametrize("mode", ["beam", "spherical"])
    @pytest.mark.parametrize(("num", "height", "width"), [(0, 64, 512), (1, 1, 1), (50, 4, 16), (300, 64, 2048)])
    def test_cardinality_single(self, mode: str, num: int, height: int, width: int, device: torch.device) -> None:
        points = torch.from_numpy(_sweep(num, seed=num)).to(device)
        ids = torch.randint(0, height, (num,), generator=torch.Generator().manual_seed(0)).to(device)
        image = RangeProjector(height, width, (-180.0, 180.0), mode=mode)(points, beam_ids=ids)
        assert image.data.shape == (5, height, width) and image.mask.shape == image.index.shape == (height, width)
        assert image.pixel.shape == (num, 2) and image.lengths is None and image.unbind()[0] is image
        assert int(image.mask.sum()) == len({tuple(p) for p in image.pixel.tolist() if p[0] >= 0})

    @pytest.mark.parametrize("mode", ["beam", "spherical"])
    @pytest.mark.parametrize("counts", [[7], [0, 0], [5, 0, 17], [30, 30, 1, 12]])
    @pytest.mark.parametrize("layout", ["list", "padded"])
    def test_cardinality_batch(self, mode: str, counts: list[int], layout: str, device: torch.device) -> None:
        sweeps = [torch.from_numpy(_sweep(n, seed=i)).to(device) for i, n in enumerate(counts)]
        ids = [torch.randint(0, 8, (n,), generator=torch.Generator().manual_seed(i)).to(device) for i, n in
               enumerate(counts)]  # fmt: skip
        projector = RangeProjector(8, 32, (-180.0, 180.0), mode=mode)
        longest = max(counts)
        if layout == "list":
            image = projector(sweeps, beam_ids=ids)
        else:
            padded = torch.full((len(counts), longest, 4), math.nan, device=device)  # never read
            padded_ids = torch.full((len(counts), longest), 99, dtype=torch.int64, device=device)
            for b, (s, i) in enumerate(zip(sweeps, ids)):
                padded[b, : len(s)], padded_ids[b, : len(s)] = s, i
            image = projector(padded, beam_ids=padded_ids, lengths=torch.tensor(counts))
        assert image.is_batched and image.lengths.tolist() == counts
        assert image.data.shape == (len(counts), 5, 8, 32) and image.mask.shape == (len(counts), 8, 32)
        assert image.index.shape == (len(counts), 8, 32) and image.pixel.shape == (len(counts), longest, 2)
        parts = image.unbind()
        assert [p.pixel.shape[0] for p in parts] == counts and not any(p.is_batched for p in parts)
        for b, n in enumerate(counts):
            assert (image.pixel[b, n:] == -1).all() and (image.index[b] < max(n, 1)).all()

    @pytest.mark.parametrize("mode", ["beam", "spherical"])
    def test_cardinality_no_returns(self, mode: str, device: torch.device) -> None:
        # NaN returns, (0, 0, 0) "no return" points and points behind a 90-degree field of view: no pixel, no data.
        points = torch.tensor(
            [[math.nan] * 3 + [0.5], [0.0, 0.0, 0.0, 0.5], [-10.0, 0.1, -1.0, 0.5], [math.inf, 0.0, 0.0, 0.0]],
            device=device,
        )
        image = RangeProjector(64, 512, mode=mode)(points, beam_ids=torch.tensor([1, 2, 3, 4], device=device))
        assert (image.pixel == -1).all() and not image.mask.any() and (image.index == -1).all()
        assert (image.data == 0).all()
        # beam id -1: no beam, no pixel, in beam mode only (spherical mode ignores beam ids)
        one = torch.tensor([[10.0, 0.0, -1.0, 0.5]], device=device)
        none = RangeProjector(64, 512, mode=mode)(one, beam_ids=torch.tensor([-1], device=device))
        if mode == "beam":
            assert none.pixel.tolist() == [[-1, -1]] and not none.mask.any()
        else:
            assert none.pixel.tolist() == [[18, 256]] and int(none.mask.sum()) == 1  # floor((2 + 5.71) / 27 * 64)

    def test_feature_points_on_the_z_axis(self) -> None:
        # Not finite or zero range are the only points without a pixel (module docstring): whatever the field of
        # view, as long as it holds azimuth 0.
        points = torch.tensor([[0.0, 0.0, 5.0, 0.1], [0.0, 0.0, -2.0, 0.1]])
        ids = torch.tensor([3, 4])
        for fov_deg in ((-180.0, 180.0), (-90.0, 90.0), (-45.0, 45.0), (-10.0, 30.0)):
            col = math.floor(fov_deg[1] / (fov_deg[1] - fov_deg[0]) * 512)
            image = RangeProjector(64, 512, fov_deg)(points, beam_ids=ids)
            assert image.pixel.tolist() == [[3, col], [4, col]], fov_deg

    @pytest.mark.parametrize(("height", "width"), [(64, 2048), (16, 64)])
    @pytest.mark.parametrize("seed", range(2))
    def test_feature_spherical_against_semantic_kitti(self, height: int, width: int, seed: int) -> None:
        inside = _sweep(3000, seed, elevation_deg=(-24.9, 2.9))
        inside[::50, :3] = inside[1::50, :3]  # exact duplicates: equal depths, the lower index wins
        inside[7] = [-10.0, -0.0, -1.0, 0.3]  # azimuth exactly -180 deg: the last column (semantic-kitti-api clamps)
        inside[8] = [-10.0, 0.0, -1.0, 0.3]  # +180 deg: the first column
        outside = _sweep(300, seed + 10, elevation_deg=(3.1, 40.0))
        points = np.concatenate([inside, outside])
        projector = RangeProjector(height, width, (-180.0, 180.0), "spherical", (-25.0, 3.0), winner="range")
        image = projector(points)
        reference = _semantic_kitti(inside, height, width, 3.0, -25.0)
        pixel = np.concatenate([reference.pixel, np.full((len(outside), 2), -1)])  # no pixel outside
        _Image(points, reference.index, pixel).assert_equal(image)
        assert image.pixel[7, 1] == width - 1 and image.pixel[8, 1] == 0

    def test_feature_spherical_real_frame(self, frame: object) -> None:
        points = frame.points  # type: ignore[attr-defined]
        image = RangeProjector(64, 2048, (-180.0, 180.0), "spherical", (-25.0, 3.0), winner="range")(points)
        xyz = points[:, :3].astype(np.float64)
        pitch = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
        keep = np.flatnonzero((pitch > -25.0) & (pitch < 3.0))  # semantic-kitti-api would clamp the others
        assert 0.97 < len(keep) / len(points) < 1.0  # close returns of the top beams (origins 0.2 m up) exceed 3 deg
        expected = _semantic_kitti(points[keep], 64, 2048, 3.0, -25.0)
        shown = expected.index >= 0
        np.testing.assert_array_equal(image.index.numpy()[shown], keep[expected.index[shown]])
        np.testing.assert_array_equal(image.mask.numpy(), shown)
        np.testing.assert_array_equal(image.pixel.numpy()[keep], expected.pixel)
        assert (image.pixel.numpy()[np.setdiff1d(np.arange(len(points)), keep)] == -1).all()

    @pytest.mark.parametrize(("fov_deg", "width"), [((-45.0, 45.0), 512), ((-180.0, 180.0), 1024), ((-60.0, 10.0), 33)])
    @pytest.mark.parametrize("seed", range(2))
    def test_feature_beam_against_loop(self, fov_deg: tuple[float, float], width: int, seed: int) -> None:
        points = _sweep(4000, seed)
        points[::97, :3] = math.nan  # no return
        points[1::97, :3] = 0.0
        points[::61, :3] = points[1::61, :3]  # exact duplicates: the same key, the lower index wins
        rows = np.random.default_rng(seed).integers(-1, 16, len(points))  # -1: no beam
        image = RangeProjector(16, width, fov_deg)(points, beam_ids=rows)
        _beam_reference(points, rows, 16, width, fov_deg).assert_equal(image)

    def test_feature_beam_real_frame_scan_order(self, frame: object) -> None:
        # The default projector: rows from the KITTI scan order, the nearest azimuth to the column centre wins.
        points = frame.points  # type: ignore[attr-defined]
        rows = beam_ids_from_scan_order(points)
        _beam_reference(points, rows, 64, 512).assert_equal(frame.range_image)  # type: ignore[attr-defined]

    def test_feature_sensor_table(self, frames: dict) -> None:
        # Shuffled points (no scan order) with rows from the HDL-64E table.
        points = frames["000001"].points[::8]
        points = points[np.random.default_rng(1).permutation(len(points))]
        sensor = SensorSpec.hdl64e()
        image = RangeProjector(64, 1024, (-180.0, 180.0), sensor=sensor, beam_source="table")(points)
        _beam_reference(points, _table_rows(points, sensor), 64, 1024, (-180.0, 180.0)).assert_equal(image)

    def test_feature_sensor_rings_and_origin(self, nuscenes: object) -> None:
        # nuScenes: y forward (origin 90 deg), ring 0 the lowest beam; the sensor's rings map rings to rows.
        points, ring = nuscenes.points[::3], nuscenes.ring[::3]  # type: ignore[attr-defined]
        sensor = SensorSpec.nuscenes()
        image = RangeProjector(32, 1024, (-180.0, 180.0), sensor=sensor, azimuth_origin_deg=90.0)(points, ring)
        ring_to_row = np.empty(32, dtype=np.int64)
        ring_to_row[np.asarray(sensor.rings)] = np.arange(32)
        np.testing.assert_array_equal(ring_to_row, 31 - np.arange(32))
        expected = _beam_reference(points, ring_to_row[ring], 32, 1024, (-180.0, 180.0), origin_deg=90.0)
        expected.assert_equal(image)

    @pytest.mark.parametrize("mode", ["beam", "spherical"])
    @pytest.mark.parametrize("layout", ["list", "padded"])
    @pytest.mark.parametrize("fov_deg", [(-180.0, 180.0), (-45.0, 45.0)], ids=["full-turn", "front"])
    def test_feature_batch_equals_references(self, mode: str, layout: str, fov_deg: tuple[float, float]) -> None:
        counts = [900, 0, 2500]
        sweeps = [_sweep(n, seed=20 + i) for i, n in enumerate(counts)]
        rows = [np.random.default_rng(i).integers(0, 16, n) for i, n in enumerate(counts)]
        projector = RangeProjector(16, 128, fov_deg, mode=mode, vertical_fov_deg=(-25.0, 3.0))
        if layout == "list":
            image = projector(sweeps, beam_ids=rows)
        else:
            padded = np.zeros((3, max(counts), 4), np.float32)
            padded_rows = np.zeros((3, max(counts)), np.int64)
            for b, (s, r) in enumerate(zip(sweeps, rows)):
                padded[b, : len(s)], padded_rows[b, : len(s)] = s, r
            image = projector(torch.from_numpy(padded), torch.from_numpy(padded_rows), lengths=counts)
        for sweep, row, part in zip(sweeps, rows, image.unbind(), strict=True):
            if mode == "spherical":  # the azimuth winner on spherical rows: the beam rule, rows from elevation bins
                xyz = sweep[:, :3].astype(np.float64)
                elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
                row = np.floor((3.0 - elevation) / 28.0 * 16).astype(np.int64)
            _beam_reference(sweep, row, 16, 128, fov_deg).assert_equal(part)

    def test_feature_value_maps(self) -> None:
        # Per-point labels onto the image and back: the shown points keep theirs, a point that lost its pixel
        # takes the winner's, points without a pixel take the fill.
        points = torch.tensor([[10.0, 0.0, -1.0, 0.0], [12.0, 0.0, -1.2, 0.0], [-5.0, 0.0, 0.0, 0.0]])
        image = RangeProjector(64, 512)(points, beam_ids=torch.tensor([3, 3, 3]))  # 0 and 1 share a pixel
        labels = torch.tensor([7, 8, 9])
        on_image = image.points_to_pixels(labels, fill=-1)
        assert on_image[3, 256] == 7 and int((on_image >= 0).sum()) == 1
        assert image.pixels_to_points(on_image, fill=-5).tolist() == [7, 7, -5]
        two = image.points_to_pixels(torch.stack([labels, -labels], 1))
        assert two.shape == (2, 64, 512) and two[:, 3, 256].tolist() == [7, -7]
        assert image.pixels_to_points(two).tolist() == [[7, -7], [7, -7], [-1, -1]]

    def test_gradcheck_integer_maps(self) -> None:
        # Integer maps and a float32 image: nothing to gradcheck in float64 (module docstring).
        points = torch.from_numpy(_sweep(200, seed=3)).double()
        image = RangeProjector(16, 64, (-180.0, 180.0), mode="spherical")(points)
        assert image.data.dtype == torch.float32
        assert not any(t.is_floating_point() for t in (image.mask, image.index, image.pixel))

    @pytest.mark.parametrize("layout", ["single", "list"])
    def test_gradient_points_that_require_grad(self, layout: str) -> None:
        # e.g. points moved by a learnable extrinsic: the same image, with a graph
        points = torch.from_numpy(_sweep(100, seed=4))
        projector = RangeProjector(8, 32, (-180.0, 180.0), mode="spherical")
        expected = projector(points)
        leaf = points.clone().requires_grad_()
        image = projector(leaf) if layout == "single" else projector([leaf]).unbind()[0]
        assert torch.equal(image.index, expected.index) and torch.equal(image.data.detach(), expected.data)

    def test_gradient_flows_to_the_shown_points(self) -> None:
        # The channels are copies of the shown points' x, y, z, intensity and their range: the gradient of the image
        # w.r.t. the points is that selection (1, and x / r for the range), zero for the points not shown.
        points = torch.from_numpy(_sweep(100, seed=5)).requires_grad_()
        image = RangeProjector(8, 32, (-180.0, 180.0), mode="spherical")(points)
        image.data.sum().backward()
        shown = torch.zeros(100, dtype=torch.bool)
        shown[image.index[image.mask]] = True
        xyz = points.detach()[:, :3]
        expected = torch.cat([1.0 + xyz / xyz.norm(dim=1, keepdim=True), torch.ones(100, 1)], 1) * shown[:, None]
        torch.testing.assert_close(points.grad, expected)

    @pytest.mark.parametrize("mode", ["beam", "spherical"])
    def test_dynamo(self, mode: str, device: torch.device) -> None:
        # Data-dependent sizes (point counts, the scan-order check) read host values: graph breaks, same image.
        torch._dynamo.reset()
        projector = RangeProjector(16, 64, (-180.0, 180.0), mode=mode)
        compiled = torch.compile(projector.__call__, backend="aot_eager")
        points = torch.from_numpy(_sweep(300, seed=6)).to(device)
        ids = torch.randint(0, 16, (300,), generator=torch.Generator().manual_seed(6)).to(device)
        got, expected = compiled(points, beam_ids=ids), projector(points, beam_ids=ids)
        for name in ("data", "mask", "index", "pixel"):
            assert torch.equal(getattr(got, name), getattr(expected, name))
