"""Range projection beside the numpy spherical projection that lidar-bonnetal / semantic-kitti-api users run.

    pytest benchmarks/test_bench_range.py --benchmark-enable --benchmark-only

The reference, :func:`do_range_projection`, is the rule of lidar-bonnetal's ``LaserScan.do_range_projection``
written out here: ``arctan2`` / ``arcsin``, ``floor`` and clamp, one depth-descending ``argsort``, fancy
assignment (the closest point lands last and wins). Each test times the reference and fuseseg_geo interleaved in
the same run (best of ``3 * REPEATS`` alternating calls) and stores ``ratio = fuseseg_geo / reference`` in
``extra_info``; the ``benchmark`` fixture records the fuseseg_geo call. On CUDA (when one is present) the batched
test also runs on the device, synchronised inside the timed call.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
import torch

from fuseseg_geo import RangeProjector, samples

REPEATS = 15
FOV_UP, FOV_DOWN = 3.0, -25.0  # lidar-bonnetal's KITTI (HDL-64E) configuration


def _sweep(name: str) -> np.ndarray:
    path = samples.kitti_object_root() / "training" / "velodyne" / f"{name}.bin"
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


SWEEP = _sweep("000000")
SWEEPS = [_sweep(name) for name in samples.KITTI_OBJECT_FRAMES] * 4  # 8 sweeps


def do_range_projection(points: np.ndarray, height: int = 64, width: int = 2048) -> dict[str, np.ndarray]:
    """lidar-bonnetal's spherical projection (``laserscan.py``), with its mask bug (``proj_idx > 0``) fixed."""
    fov_up, fov_down = np.radians(FOV_UP), np.radians(FOV_DOWN)
    fov = abs(fov_down) + abs(fov_up)
    depth = np.linalg.norm(points[:, :3], 2, axis=1)
    yaw = -np.arctan2(points[:, 1], points[:, 0])
    pitch = np.arcsin(points[:, 2] / depth)
    proj_x = 0.5 * (yaw / np.pi + 1.0) * width
    proj_y = (1.0 - (pitch + abs(fov_down)) / fov) * height
    proj_x = np.maximum(0, np.minimum(width - 1, np.floor(proj_x))).astype(np.int32)
    proj_y = np.maximum(0, np.minimum(height - 1, np.floor(proj_y))).astype(np.int32)
    order = np.argsort(depth)[::-1]
    indices = np.arange(depth.shape[0])[order]
    proj_range = np.full((height, width), -1, dtype=np.float32)
    proj_xyz = np.full((height, width, 3), -1, dtype=np.float32)
    proj_remission = np.full((height, width), -1, dtype=np.float32)
    proj_idx = np.full((height, width), -1, dtype=np.int32)
    py, px = proj_y[order], proj_x[order]
    proj_range[py, px] = depth[order]
    proj_xyz[py, px] = points[order, :3]
    proj_remission[py, px] = points[order, 3]
    proj_idx[py, px] = indices
    return {"range": proj_range, "xyz": proj_xyz, "remission": proj_remission, "idx": proj_idx, "mask": proj_idx >= 0}


def _timed(fn: Callable[[], object], sync: bool) -> float:
    start = time.perf_counter()
    fn()
    if sync:
        torch.cuda.synchronize()
    return time.perf_counter() - start


def _interleaved(
    benchmark, ours: Callable[[], object], reference: Callable[[], object], sync: bool = False
) -> tuple[float, float]:
    """Best times of both over ``3 * REPEATS`` alternating calls, so that the load of a shared machine hits both
    alike (one call each when benchmarks are disabled: the tests then only check results)."""
    ours(), reference()  # warm up
    a, b = float("inf"), float("inf")
    for _ in range(1 if benchmark.disabled else 3 * REPEATS):
        a = min(a, _timed(ours, sync))
        b = min(b, _timed(reference, sync))
    return a, b


def _record(benchmark, ours: float, reference: float, baseline: str) -> None:
    benchmark.extra_info["ours_ms"] = round(ours * 1e3, 3)
    benchmark.extra_info[f"{baseline}_ms"] = round(reference * 1e3, 3)
    benchmark.extra_info["ratio"] = round(ours / reference, 3)


@pytest.mark.benchmark(group="range-projection 64x2048 spherical")
@pytest.mark.parametrize("winner", ["range", "azimuth"])
def test_spherical_vs_numpy_reference(benchmark, winner):
    projector = RangeProjector(64, 2048, fov_deg=(-180.0, 180.0), mode="spherical",
                               vertical_fov_deg=(FOV_DOWN, FOV_UP), winner=winner)  # fmt: skip
    points = torch.from_numpy(SWEEP)
    reference = do_range_projection(SWEEP)
    image = projector(points)
    if winner == "range":
        # the same rule picks the same point, except in the border rows, where the reference clamps the points
        # outside the vertical field of view that fuseseg_geo leaves out (and float32 / float64 bin edges)
        agree = (image.index.numpy() == reference["idx"])[1:-1].mean()
        benchmark.extra_info["same_pixel_share"] = round(float(agree), 5)
        assert agree > 0.999
    ours, ref = _interleaved(benchmark, lambda: projector(points), lambda: do_range_projection(SWEEP))
    _record(benchmark, ours, ref, "numpy_reference")
    benchmark(projector, points)


@pytest.mark.benchmark(group="range-projection beam 64x512")
def test_beam_vs_numpy_reference(benchmark):
    projector = RangeProjector(64, 512)  # rows from the scan order, checked
    points = torch.from_numpy(SWEEP)
    ours, ref = _interleaved(benchmark, lambda: projector(points), lambda: do_range_projection(SWEEP))
    _record(benchmark, ours, ref, "numpy_spherical_64x2048")
    image = benchmark(projector, points)
    assert image.mask.float().mean() > 0.85


@pytest.mark.benchmark(group="range-projection batch of 8")
@pytest.mark.parametrize("mode", ["beam", "spherical"])
def test_batched_vs_single_calls(benchmark, mode):
    projector = RangeProjector(64, 2048, fov_deg=(-180.0, 180.0), mode=mode)
    sweeps = [torch.from_numpy(s) for s in SWEEPS]
    batch = projector(sweeps)
    for single, part in zip(sweeps[:2], batch.unbind()[:2]):
        assert torch.equal(projector(single).index, part.index)
    ours, ref = _interleaved(benchmark, lambda: projector(sweeps), lambda: [projector(s) for s in sweeps])
    _record(benchmark, ours, ref, "eight_single_calls")
    benchmark(projector, sweeps)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.benchmark(group="range-projection batch of 8 (CUDA)")
def test_batched_on_cuda(benchmark):
    projector = RangeProjector(64, 2048, fov_deg=(-180.0, 180.0), mode="spherical")
    sweeps = [torch.from_numpy(s).cuda() for s in SWEEPS]
    batch = projector(sweeps)
    cpu = projector([s.cpu() for s in sweeps])
    assert torch.equal(batch.index.cpu(), cpu.index) and torch.equal(batch.data.cpu(), cpu.data)

    def batched() -> None:
        projector(sweeps)
        torch.cuda.synchronize()

    ours, ref = _interleaved(benchmark, batched, lambda: [projector(s) for s in sweeps], sync=True)
    benchmark.extra_info["device"] = torch.cuda.get_device_name()
    _record(benchmark, ours, ref, "eight_single_calls")
    benchmark(batched)
