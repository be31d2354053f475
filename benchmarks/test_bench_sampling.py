"""Control points at scale: ``SplineWarp.fit`` + the three FuseSeg level positions, and farthest point sampling alone.

    .venv/bin/pytest benchmarks/test_bench_sampling.py --benchmark-enable --benchmark-only \
        --benchmark-json=benchmarks/sampling.json

Input: the real KITTI object frame 000000 (bundled), its ~19k correspondences replicated to B = 8, one torch thread
(set here for the module, restored after it). Two groups:

- ``fit+positions B=8``: the fit (control points + spline solve) and the source positions of the three levels
  (64 x 128, 64 x 64, 64 x 32) for N = 4, 24, 48, 96, 192, 384. Each entry's ``extra_info["ratio_to_n48"]`` is its
  median over the N = 48 median of the same run, ``ratio_to_n48_interleaved`` the same from ten calls of each
  alternated after the timed rounds (a shared machine's drift between the entries does not move it).
- ``fps B=8 N=...``: ``farthest_point_sampling`` as the library runs it (``auto``: the grid form on CPU from
  k = 40) beside the dense loop (``dense``: k full passes) on the same input; the auto entry's
  ``extra_info["ratio_to_dense"]`` is the ratio of the medians.

Run the parameters in file order (the default): the ratios read the medians measured before them.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import alternated_medians
from fuseseg_geo import LidarCameraCalibration, RangeProjector, SplineWarp, samples
from fuseseg_geo.sampling import _farthest_point_sampling

BATCH = 8
CONTROL_POINTS = (4, 24, 48, 96, 192, 384)
LEVELS = ((64, 128), (64, 64), (64, 32))
MEDIANS: dict[tuple[str, int], float] = {}


def _inputs() -> tuple[torch.Tensor, torch.Tensor]:
    root = samples.kitti_object_root() / "training"
    points = np.fromfile(root / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / "000000.txt")
    corr = calibration.correspondences(RangeProjector()(points), (375, 1242))
    target, source = corr.range_xy[corr.valid], corr.image_xy[corr.valid]
    return target[None].expand(BATCH, -1, -1).contiguous(), source[None].expand(BATCH, -1, -1).contiguous()


TARGET, SOURCE = _inputs()


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def _record(benchmark, key: tuple[str, int], baseline: tuple[str, int], name: str) -> None:
    if benchmark.stats is None:  # --benchmark-disable: the body ran once, untimed
        return
    MEDIANS[key] = benchmark.stats.stats.median
    if baseline in MEDIANS and key != baseline:
        benchmark.extra_info[name] = round(MEDIANS[key] / MEDIANS[baseline], 3)


@pytest.mark.parametrize("num", CONTROL_POINTS)
def test_fit_and_positions(benchmark, num):
    benchmark.group = f"fit+positions B={BATCH}"
    out = benchmark.pedantic(_fit_and_positions, args=(num,), rounds=10, warmup_rounds=1)
    assert [o.shape for o in out] == [(BATCH, h * w, 2) for h, w in LEVELS]
    _record(benchmark, ("fit", num), ("fit", 48), "ratio_to_n48")
    if benchmark.stats is not None and num != 48:
        benchmark.extra_info["ratio_to_n48_interleaved"] = round(_interleaved_ratio(num), 3)


def _fit_and_positions(num: int) -> list[torch.Tensor]:
    warp = SplineWarp(num)
    field = warp.fit(TARGET, SOURCE)
    return [warp.feature_positions(field, level, (64, 512)) for level in LEVELS]


def _interleaved_ratio(num: int) -> float:
    """Median of ``num`` over median of N = 48 from alternated calls: immune to the machine's drift between the
    parametrised entries, which the medians of ``ratio_to_n48`` come from."""
    medians = alternated_medians({"n48": lambda: _fit_and_positions(48), "n": lambda: _fit_and_positions(num)})
    return medians["n"] / medians["n48"]


@pytest.mark.parametrize("num", CONTROL_POINTS)
@pytest.mark.parametrize("method", ["dense", "auto"])
def test_farthest_point_sampling(benchmark, method, num):
    benchmark.group = f"fps B={BATCH} N={num:03d}"
    valid = torch.ones(TARGET.shape[:2], dtype=torch.bool)
    picks, _ = benchmark.pedantic(
        lambda: _farthest_point_sampling(TARGET, num, valid, method), rounds=10, warmup_rounds=1
    )
    assert torch.equal(picks, _farthest_point_sampling(TARGET[:1], num, valid[:1], "dense")[0].expand(BATCH, -1))
    _record(benchmark, (method, num), ("dense", num), "ratio_to_dense")
