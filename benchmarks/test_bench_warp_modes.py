"""SplineWarp's options against the paper's configuration, in one group per measurement and one run.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/test_bench_warp_modes.py --benchmark-enable --benchmark-only \
        --benchmark-json=benchmarks/warp_modes.json

Two groups on the real KITTI frame 000000 replicated to B = 8, N = 48:

- ``warp modes fit+positions``: the fit and the source positions of the three FuseSeg levels (64 x 128, 64 x 64,
  64 x 32), i.e. everything an option changes;
- ``warp modes end-to-end``: the same plus ``grid_sample`` of the three MobileNetV2 maps at their full widths
  (32, 96, 1280 channels, as ``test_bench_geo.py``'s end-to-end warp).

The budget: the hybrid / edge-aware warp adds at most 20% to the paper configuration's time. The ratios are
read from the JSON (each group's medians over the ``paper`` entry); the tests assert only the output shapes. The
fit + positions group takes ~40 ms a call, so it runs 40 rounds: on a shared machine fewer let a neighbour's burst
decide a ratio.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fuseseg_geo import LidarCameraCalibration, RangeProjector, SplineWarp, samples

BATCH = 8
LEVELS = ((64, 128), (64, 64), (64, 32))
RGB_MAPS = ((32, (47, 156)), (96, (24, 78)), (1280, (12, 39)))
CONFIGS = {
    "paper": {},
    "hybrid": {"mode": "hybrid"},
    "edge_aware": {"sampler": "edge_aware"},
    "edge_aware+hybrid": {"sampler": "edge_aware", "mode": "hybrid"},
    "drop": {"occlusion": "drop"},
    "drop+hybrid": {"occlusion": "drop", "mode": "hybrid"},
    "edge_aware+drop+hybrid": {"sampler": "edge_aware", "occlusion": "drop", "mode": "hybrid"},
}


def _inputs() -> dict[str, torch.Tensor]:
    root = samples.kitti_object_root() / "training"
    points = np.fromfile(root / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / "000000.txt")
    image = RangeProjector()(points)
    corr = calibration.correspondences(image, (375, 1242))
    rows, cols = torch.nonzero(image.mask, as_tuple=True)
    v = corr.valid

    def batch(t: torch.Tensor) -> torch.Tensor:
        return t[v][None].expand(BATCH, *t[v].shape).contiguous()

    return {
        "target_xy": batch(corr.range_xy),
        "source_xy": batch(corr.image_xy),
        "depth": batch(corr.depth),
        "target_range": batch(image.data[3, rows, cols]),
    }


INPUTS = _inputs()


@pytest.mark.parametrize("config", list(CONFIGS))
def test_fit_and_positions(benchmark, config):
    benchmark.group = "warp modes fit+positions B=8 N=48"
    warp = SplineWarp(48, **CONFIGS[config])

    def run():
        field = warp.fit(**INPUTS)
        return [warp.feature_positions(field, level, (64, 512)) for level in LEVELS]

    out = benchmark.pedantic(run, rounds=40, warmup_rounds=3)
    assert [o.shape for o in out] == [(BATCH, h * w, 2) for h, w in LEVELS]


@pytest.mark.parametrize("config", list(CONFIGS))
def test_end_to_end(benchmark, config):
    benchmark.group = "warp modes end-to-end B=8 N=48"
    warp = SplineWarp(48, **CONFIGS[config])
    features = [torch.rand(BATCH, c, *size) for c, size in RGB_MAPS]

    def run():
        field = warp.fit(**INPUTS)
        sizes = {"target_frame_size": (64, 512), "source_frame_size": (375, 1242)}
        return [warp(f, field, target_size=level, **sizes) for f, level in zip(features, LEVELS)]

    out = benchmark.pedantic(run, rounds=12, warmup_rounds=2)
    assert [tuple(o.shape[-2:]) for o in out] == list(LEVELS)
