import warnings

import numpy as np
import pytest
import torch

from fuseseg_geo import RangeProjector, SensorSpec, beam_ids_from_scan_order, samples


class TestPresets:
    @pytest.mark.parametrize(
        ("preset", "beams", "top", "bottom"),
        [
            ("hdl64e", 64, 1.94, -25.0),
            ("vlp32c", 32, 15.0, -25.0),
            ("vlp16", 16, 15.0, -15.0),
            ("os1_64", 64, 16.611, -16.611),
        ],
    )
    def test_tables(self, preset, beams, top, bottom):
        spec = getattr(SensorSpec, preset)()
        assert spec.num_beams == beams and len(spec.heights_m) == beams
        assert spec.inclinations_deg[0] == pytest.approx(top, abs=0.01)
        assert spec.inclinations_deg[-1] == pytest.approx(bottom, abs=0.01)
        assert np.all(np.diff(spec.inclinations_deg) < 0)

    def test_hdl64e_heights_as_facts(self):
        heights = np.array(SensorSpec.hdl64e().heights_m)
        # paper: upper 32 beams at 0.209-0.198 m, lower 32 at 0.126-0.116 m
        assert heights[:32].max() == pytest.approx(0.209, abs=1e-3) and heights[:32].min() == pytest.approx(
            0.198, abs=1e-3
        )
        assert heights[32:].max() == pytest.approx(0.126, abs=1e-3) and heights[32:].min() == pytest.approx(
            0.116, abs=1e-3
        )

    def test_vlp16_manual_offsets(self):
        spec = SensorSpec.vlp16()
        assert spec.heights_m[0] == pytest.approx(-0.0112) and spec.heights_m[-1] == pytest.approx(0.0112)
        assert spec.heights_m[7] == pytest.approx(-0.0007)  # +1 deg

    def test_invalid_tables(self):
        with pytest.raises(ValueError, match="decreasing"):
            SensorSpec("x", (1.0, 2.0), (0.0, 0.0))
        with pytest.raises(ValueError, match="heights_m"):
            SensorSpec("x", (1.0, 0.0), (0.0,))
        with pytest.raises(ValueError, match="finite"):
            SensorSpec("x", (1.0, float("nan")), (0.0, 0.0))


class TestFitAndAssign:
    def test_fit_on_one_frame_matches_the_preset(self, frames):
        points = frames["000001"].points
        fitted = SensorSpec.fit(points, beam_ids_from_scan_order(points), name="kitti")
        preset = SensorSpec.hdl64e()
        np.testing.assert_allclose(fitted.inclinations_deg, preset.inclinations_deg, atol=0.03)
        np.testing.assert_allclose(fitted.heights_m, preset.heights_m, atol=3e-3)
        assert fitted.name == "kitti"

    def test_table_ids_agree_with_scan_order(self, frame):
        scan = beam_ids_from_scan_order(frame.points)
        table = SensorSpec.hdl64e().assign_beams(frame.points)
        assert (table == scan).mean() >= 0.999

    def test_inclination_alone_does_not_separate_beams(self, frame):
        # paper: without the beam heights, 27-59% of points lie nearer another beam's median elevation
        scan = beam_ids_from_scan_order(frame.points)
        no_height = SensorSpec("no height", SensorSpec.hdl64e().inclinations_deg, (0.0,) * 64)
        assert (no_height.assign_beams(frame.points) == scan).mean() < 0.9

    def test_tensor_and_nan(self):
        points = torch.tensor([[10.0, 0.0, 0.209 + 10 * np.tan(np.radians(1.9367))], [np.nan, 0.0, 0.0]])
        ids = SensorSpec.hdl64e().assign_beams(points)
        assert isinstance(ids, torch.Tensor) and ids.tolist() == [0, -1]

    def test_fit_errors(self):
        points = np.random.default_rng(0).normal(size=(10, 3))
        with pytest.raises(ValueError, match="beam 1"):
            SensorSpec.fit(points, np.array([0] * 9 + [2]))
        with pytest.raises(ValueError, match="beam_ids"):
            SensorSpec.fit(points, np.zeros(3, dtype=np.int64))


class TestSqueezeSegNpyFrames:
    """SqueezeSeg's .npy frames are beam-id images (samples/README.md): the table must put their points back."""

    @pytest.mark.parametrize("path", samples.squeezeseg_npy_files(), ids=lambda p: p.stem)
    def test_reprojection_puts_pixels_back(self, path):
        frame = np.load(path)  # (64, 512, 6): x, y, z, intensity, range, label
        assert frame.shape == (64, 512, 6)
        rows, cols = np.nonzero(frame[..., 4] > 0)
        points = frame[rows, cols][:, [0, 1, 2, 3]]
        image = RangeProjector(64, 512, sensor=SensorSpec.hdl64e(), beam_source="table")(points)
        back_in_place = (image.pixel == torch.from_numpy(np.stack([rows, cols], 1))).all(1)
        assert back_in_place.float().mean() >= 0.999
        # and the projected channels equal the file's own (x, y, z, range, intensity) where the pixel is kept
        kept = image.index[torch.from_numpy(rows), torch.from_numpy(cols)] == torch.arange(len(rows))
        expected = torch.from_numpy(frame[rows, cols][:, [0, 1, 2, 4, 3]]).T
        got = image.data[:, torch.from_numpy(rows), torch.from_numpy(cols)]
        torch.testing.assert_close(got[:, kept], expected[:, kept], atol=2e-3, rtol=1e-4)


class TestRings:
    def test_nuscenes_preset(self, nuscenes):
        spec = SensorSpec.nuscenes()
        assert spec.num_beams == 32 and spec.inclinations_deg[0] == pytest.approx(10.67, abs=0.01)
        assert spec.inclinations_deg[-1] == pytest.approx(-30.67, abs=0.01)
        assert spec.rings == tuple(range(31, -1, -1)) and spec.ring_to_row().tolist() == list(range(31, -1, -1))
        # each ring's median elevation sits on its table row
        elevation = np.degrees(
            np.arctan2(nuscenes.points[:, 2], np.hypot(nuscenes.points[:, 0], nuscenes.points[:, 1]))
        )
        medians = np.array([np.median(elevation[nuscenes.ring == spec.rings[row]]) for row in range(32)])
        np.testing.assert_allclose(medians, spec.inclinations_deg, atol=0.1)

    def test_fit_from_a_ring_column_orders_rows_top_down(self, nuscenes, opencalib):
        fitted = SensorSpec.fit(nuscenes.points, nuscenes.ring, name="nuscenes", fit_heights=False)
        assert fitted.rings == tuple(range(31, -1, -1)) and set(fitted.heights_m) == {0.0}
        np.testing.assert_allclose(fitted.inclinations_deg, SensorSpec.nuscenes().inclinations_deg, atol=0.1)
        cloud = opencalib.cloud
        points = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1)
        table = SensorSpec.fit(points, cloud["ring"].astype(np.int64))
        assert np.all(np.diff(table.inclinations_deg) < 0) and sorted(table.rings) == list(range(64))
        elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
        medians = np.array([np.median(elevation[cloud["ring"] == r]) for r in table.rings])
        assert np.all(np.diff(medians) < 0)  # the rows' rings go top to bottom

    def test_fit_with_heights_falls_back_where_they_reorder_the_beams(self, nuscenes, opencalib):
        # nuScenes' rings 11-13 see flat ground at 5-9 m: their fitted heights (-0.46 / -0.37 m) swap their order
        # against the median elevations, so the table is fitted without heights, and says so.
        with pytest.warns(UserWarning, match=r"beams \[11, 12, 13\]"):
            fitted = SensorSpec.fit(nuscenes.points, nuscenes.ring, name="nuscenes")
        shared = SensorSpec.fit(nuscenes.points, nuscenes.ring, name="nuscenes", fit_heights=False)
        assert fitted == shared and fitted.rings == tuple(range(31, -1, -1))
        # the OpenCalib sensor's heights keep the median order: they are kept
        cloud = opencalib.cloud
        points = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            table = SensorSpec.fit(points, cloud["ring"].astype(np.int64))
        assert any(h != 0.0 for h in table.heights_m)

    def test_invalid_rings(self):
        with pytest.raises(ValueError, match="permutation"):
            SensorSpec("x", (1.0, 0.0), (0.0, 0.0), (0, 0))
        assert SensorSpec("x", (1.0, 0.0), (0.0, 0.0), (0, 1)).rings is None  # identity is no mapping
        points = np.random.default_rng(0).normal(size=(10, 3))
        with pytest.raises(ValueError, match=r"beam_ids must lie in \[0, 2\)"):
            SensorSpec.fit(points, np.array([0] * 5 + [1] * 4 + [-1]), num_beams=2)
        with pytest.raises(TypeError, match="integers"):
            SensorSpec.fit(points, np.zeros(10))
