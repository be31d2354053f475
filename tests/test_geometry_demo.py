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
