import cv2
import pytest

from fuseseg.engine import geometry_demo


def test_geometry_demo_writes_pictures_and_real_figures(tmp_path):
    figures = geometry_demo.run(tmp_path)
    for name, expected_fill in (("000000", 0.895), ("000001", 0.857)):
        picture = cv2.imread(str(tmp_path / f"{name}_geometry.png"))
        assert picture is not None and picture.shape[1] == 512 and picture.shape[0] > 2 * 64 * 4
        assert figures[name]["fill_fraction"] == pytest.approx(expected_fill, abs=0.01)
        # paper: 48 control points give a median image error of about 3.4 px (measured at 1242 x 375; frame
        # 000000's image is really 1224 x 370, which moves it a little)
        assert 2.5 < figures[name]["warp_median_px"] < 4.0


def test_the_pictured_control_points_are_the_fits():
    """The picture marks field.centers; they are the farthest-point picks of SplineWarp on the same frame."""
    import torch

    from fuseseg.data.kitti_io import read_velodyne
    from fuseseg_geo import LidarCameraCalibration, RangeProjector, SplineWarp, samples

    root = samples.kitti_object_root() / "training"
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / "000001.txt")
    corr = calibration.correspondences(RangeProjector()(read_velodyne(root / "velodyne" / "000001.bin")), (375, 1242))
    target, source = corr.range_xy[corr.valid][None], corr.image_xy[corr.valid][None]
    warp = SplineWarp(48)
    picks, _ = warp.select_control_points(target)
    assert torch.equal(warp.fit(target, source).centers[0], target[0, picks[0]])
