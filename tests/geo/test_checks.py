"""The shared argument checks: what they accept and that their errors name the argument."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fuseseg_geo import LidarCameraCalibration, camera_occlusion_mask, feature_pixel_centres
from fuseseg_geo._checks import check_size, numpy_xyz


def test_check_size_accepts_integer_scalars_of_every_library():
    assert check_size((np.int64(375), torch.tensor(1242)), "image_size") == (375, 1242)
    assert check_size(torch.Size([64, 512]), "frame_size") == (64, 512)


@pytest.mark.parametrize("bad", [(375.0, 1242), (True, 4), (0, 4), (-1, 4), (3,), (1, 2, 3), "ab", None])
def test_check_size_rejects(bad):
    with pytest.raises(ValueError, match=r"image_size must be \(H, W\) with positive ints"):
        check_size(bad, "image_size")


def test_every_size_argument_uses_it():
    # one rule for the image, frame and feature sizes of the library
    with pytest.raises(ValueError, match="frame_size"):
        feature_pixel_centres((64, 128), (64, 512.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="image_size"):
        camera_occlusion_mask(torch.rand(1, 3, 2), torch.rand(1, 3), (4.0, 4))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="image_size"):
        LidarCameraCalibration(torch.eye(3, 4), torch.eye(3), torch.eye(3, 4), image_size=(375, 0))


def test_numpy_xyz():
    points = torch.arange(12.0).reshape(3, 4)
    out = numpy_xyz(points)
    assert out.dtype == np.float64 and out.shape == (3, 3) and np.array_equal(out, points[:, :3].numpy())
    with pytest.raises(ValueError, match=r"Invalid shape for points, expected Nx3"):
        numpy_xyz(np.zeros((3, 2)))
    with pytest.raises(TypeError, match="points must be a torch.Tensor or numpy.ndarray"):
        numpy_xyz([[1.0, 2.0, 3.0]])  # type: ignore[arg-type]


def test_value_checks_switch():
    import subprocess
    import sys

    from fuseseg_geo import PolyharmonicSpline, checks_enabled, set_checks_enabled

    bad = torch.rand(1, 4, 2)
    bad[0, 1, 0] = float("nan")
    assert checks_enabled()
    with pytest.raises(ValueError, match="centers holds 1 non-finite"):
        PolyharmonicSpline.fit(bad, torch.rand(1, 4, 1))
    with set_checks_enabled(False):  # no host synchronisation: the NaN goes through, to a degenerate sample
        assert not checks_enabled()
        assert not PolyharmonicSpline.fit(bad, torch.rand(1, 4, 1)).valid.any()
    assert checks_enabled()  # restored
    with pytest.raises(TypeError, match="enabled must be a bool"):
        set_checks_enabled(0)  # type: ignore[arg-type]
    code = "import fuseseg_geo; print(fuseseg_geo.checks_enabled())"
    for value, expected in (("0", "False"), ("off", "False"), ("1", "True")):
        env = {"FUSESEG_GEO_CHECKS": value, "PATH": ""}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == expected


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_check_finite(dtype):
    from fuseseg_geo._checks import check_finite

    big = torch.finfo(dtype).max
    check_finite(torch.full((4, 3), big, dtype=dtype), "x")  # finite entries whose sum overflows
    padded = torch.tensor([[1.0, float("nan")], [2.0, 3.0]], dtype=dtype)
    check_finite(padded, "x", torch.tensor([[True, False], [True, True]]))  # NaN where masked out
    for bad in (float("nan"), float("inf"), -float("inf")):
        values = torch.ones(5, 2, dtype=dtype)
        values[3, 1] = bad
        with pytest.raises(ValueError, match="x holds 1 non-finite values"):
            check_finite(values, "x")
        with pytest.raises(ValueError, match="x holds 1 non-finite values"):
            check_finite(values, "x", torch.ones(5, dtype=torch.bool))
    check_finite(values, "x", torch.tensor([True, True, True, False, True]))
    check_finite(torch.arange(6), "x")  # integers are finite
