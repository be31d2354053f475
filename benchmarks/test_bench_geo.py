"""fuseseg_geo benchmarks, each beside kornia's thin-plate-spline path on the same input in the same run.

    make bench                      # all suites, JSON in benchmarks/latest.json
    python benchmarks/report.py     # ratios to kornia and the memory table from that JSON

kornia's `get_tps_transform` calls batched `torch.linalg.solve`, which hangs on 2 threads past ~150 x 150 in
torch 2.13 (pytorch issues 142815 / 141358): the kornia side fits per sample there.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from kornia.geometry.transform import get_tps_transform, warp_points_tps

from conftest import peak_memory_mib
from fuseseg_geo import (
    LidarCameraCalibration,
    PolyharmonicSpline,
    RangeProjector,
    SplineWarp,
    feature_pixel_centres,
    frame_to_grid,
    samples,
)

CONTROL_POINTS = (4, 24, 48, 96, 192, 384)
LEVELS = ((64, 128), (64, 64), (64, 32))  # the three FuseSeg levels: 8192 + 4096 + 2048 = 14336 queries
RGB_MAPS = ((32, (47, 156), (64, 128)), (96, (24, 78), (64, 64)), (1280, (12, 39), (64, 32)))


def _frame():
    root = samples.kitti_object_root() / "training"
    points = np.fromfile(root / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / "000000.txt")
    image = RangeProjector()(points)
    corr = calibration.correspondences(image, (375, 1242))
    return points, corr.range_xy[corr.valid], corr.image_xy[corr.valid]


POINTS, RANGE_XY, IMAGE_XY = _frame()
QUERIES = torch.cat([feature_pixel_centres(size, (64, 512)) for size in LEVELS])  # (14336, 2)


def _control_points(batch: int, num: int) -> tuple[torch.Tensor, torch.Tensor]:
    index, _ = SplineWarp(num).select_control_points(RANGE_XY[None])
    centres, values = RANGE_XY[index[0]], IMAGE_XY[index[0]]
    return centres.expand(batch, -1, -1).contiguous(), values.expand(batch, -1, -1).contiguous()


def kornia_tps(centres: torch.Tensor, values: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """kornia's TPS path (0.9.2: kernels centred on get_tps_transform's first argument); the fit goes per sample
    past 150 centres (batched linalg.solve hangs there), the evaluation stays batched as kornia does it (its
    (B, Q, N, 2) product included)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # 0.9.2's notice on which centres to pass
        if centres.shape[1] > 150 and centres.shape[0] > 1:
            fits = [get_tps_transform(c[None], v[None]) for c, v in zip(centres, values)]
            kernel_weights = torch.cat([f[0] for f in fits])
            affine_weights = torch.cat([f[1] for f in fits])
        else:
            kernel_weights, affine_weights = get_tps_transform(centres, values)
    return warp_points_tps(queries, centres, kernel_weights, affine_weights)


@pytest.mark.benchmark(group="range-projection")
def test_range_projection_real_sweep(benchmark):
    image = benchmark(RangeProjector(), POINTS)
    assert image.mask.float().mean() > 0.85


@pytest.mark.parametrize("num", CONTROL_POINTS)
@pytest.mark.parametrize("batch", [1, 8])
@pytest.mark.parametrize("method", ["order1", "order2", "kornia_tps"])
def test_spline_fit_and_evaluate(benchmark, method, batch, num):
    benchmark.group = f"spline B={batch} N={num:03d}"
    centres, values = _control_points(batch, num)
    queries = QUERIES.expand(batch, -1, -1).contiguous()
    if method == "kornia_tps":
        run = lambda: kornia_tps(centres, values, queries)  # noqa: E731
    else:
        order = int(method[-1])
        run = lambda: PolyharmonicSpline.fit(centres, values, order=order)(queries)  # noqa: E731
    out = benchmark.pedantic(run, rounds=3 if method == "kornia_tps" and num >= 192 else 10, warmup_rounds=1)
    assert out.shape == (batch, QUERIES.shape[0], 2)
    if batch == 8 and num == 384:
        benchmark.extra_info["peak_mib"] = peak_memory_mib(run)


def _kornia_warp(features: list[torch.Tensor], centres, values) -> list[torch.Tensor]:
    out = []
    for feature, (_, _, level) in zip(features, RGB_MAPS):
        queries = feature_pixel_centres(level, (64, 512))[None].expand(feature.shape[0], -1, -1)
        positions = kornia_tps(centres, values, queries)
        grid = frame_to_grid(positions, (375, 1242)).reshape(feature.shape[0], *level, 2)
        out.append(F.grid_sample(feature, grid, align_corners=False))
    return out


@pytest.mark.parametrize("method", ["spline_warp", "kornia_tps"])
@pytest.mark.parametrize("backward", [False, True], ids=["forward", "forward+backward"])
def test_spline_warp_end_to_end(benchmark, method, backward):
    """Fit on a real frame's correspondences (B = 8, N = 48) and warp the three MobileNetV2 maps."""
    benchmark.group = f"warp B=8 N=48 {'fwd+bwd' if backward else 'fwd'}"
    batch = 8
    target = RANGE_XY[None].expand(batch, -1, -1).contiguous()
    source = IMAGE_XY[None].expand(batch, -1, -1).contiguous()
    features = [torch.rand(batch, c, *size, requires_grad=backward) for c, size, _ in RGB_MAPS]
    warp = SplineWarp(48)

    def run():
        if method == "spline_warp":
            field = warp.fit(target, source)
            sizes = {"target_frame_size": (64, 512), "source_frame_size": (375, 1242)}
            outs = [warp(f, field, target_size=level, **sizes) for f, (_, _, level) in zip(features, RGB_MAPS)]
        else:
            centres, values = _control_points(batch, 48)
            outs = _kornia_warp(features, centres, values)
        if backward:
            sum(o.sum() for o in outs).backward()
        return outs

    outs = benchmark.pedantic(run, rounds=5, warmup_rounds=1)
    assert [o.shape[-2:] for o in outs] == [level for _, _, level in RGB_MAPS]
