"""RigWarp against six single-camera SplineWarp calls on the real nuScenes frame, in one run.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/test_bench_rig_warp.py --benchmark-enable --benchmark-only

Both entries fit the warps of the six cameras (N = 48) and warp three levels of image features into the
32 x 1024 range view (32 x 256 / 128 / 64 from feature maps of 32 / 96 / 1280 channels at strides 16 / 32 / 64 of
the 900 x 1600 images): ``six single-camera calls`` loops over the cameras, ``rig`` is one
:class:`~fuseseg_geo.RigWarp` fit and one call per level (plus its merge). The budget: rig <= 1.5x the loop; the
ratio is written to the rig entry's ``extra_info["ratio_to_six_single_calls"]`` (the baseline runs first).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fuseseg_geo import CameraRig, RangeProjector, RigWarp, SensorSpec, SplineWarp, read_point_cloud, samples

FRAME = (32, 1024)
IMAGE = (900, 1600)
LEVELS = ((32, 256), (32, 128), (32, 64))
RGB_MAPS = ((32, (57, 100)), (96, (29, 50)), (1280, (15, 25)))
_MEDIANS: dict[str, float] = {}


def _inputs():
    cloud = read_point_cloud(samples.nuscenes_lidar_path())
    points = torch.from_numpy(np.stack([cloud[k] for k in ("x", "y", "z", "intensity")], 1).astype(np.float32))
    projector = RangeProjector(*FRAME, (-180.0, 180.0), sensor=SensorSpec.nuscenes(), azimuth_origin_deg=90.0)
    rig = CameraRig.from_nuscenes_info(samples.nuscenes_info_path())
    corr = rig.correspondences(projector(points, beam_ids=torch.from_numpy(cloud["ring"].astype(np.int64))))
    gen = torch.Generator().manual_seed(0)
    features = [torch.rand(1, len(rig), c, *size, generator=gen) for c, size in RGB_MAPS]
    return corr, features


CORR, FEATURES = _inputs()


def _single_calls():
    warp = SplineWarp(48)
    out = []
    for k in range(CORR.target_xy.shape[1]):
        used = int(CORR.counts[0, k])
        field = warp.fit(CORR.target_xy[:, k, :used], CORR.source_xy[:, k, :used])
        out.append(
            [
                warp(f[:, k], field, target_size=level, target_frame_size=FRAME, source_frame_size=IMAGE)
                for f, level in zip(FEATURES, LEVELS)
            ]
        )
    return out


def _rig():
    rig_warp = RigWarp(num_control_points=48)
    field = rig_warp.fit(CORR.target_xy, CORR.source_xy, CORR.mask)
    return [
        rig_warp(f, field, target_size=level, target_frame_size=FRAME, source_frame_size=IMAGE)
        for f, level in zip(FEATURES, LEVELS)
    ]


@pytest.mark.parametrize("entry", ["six single-camera calls", "rig"])
def test_rig_against_single_cameras(benchmark, entry):
    benchmark.group = "rig warp: 6 nuScenes cameras, N = 48, 3 levels"
    out = benchmark.pedantic(_rig if entry == "rig" else _single_calls, rounds=20, warmup_rounds=2)
    assert len(out) == (3 if entry == "rig" else 6)
    if benchmark.stats is None:  # --benchmark-disable: the body ran once, untimed
        return
    _MEDIANS[entry] = benchmark.stats.stats.median
    if entry == "rig" and "six single-camera calls" in _MEDIANS:
        ratio = _MEDIANS["rig"] / _MEDIANS["six single-camera calls"]
        benchmark.extra_info["ratio_to_six_single_calls"] = round(ratio, 3)
