"""torch.compile (inductor, fullgraph, dynamic shapes) of fit + three-level warp against eager, on CPU, in one run.

    python -m pytest benchmarks/test_bench_compile.py --benchmark-enable --benchmark-only

The real KITTI frame 000000 replicated to B = 8, N = 48, the paper's warp: fit (farthest point sampling + spline
solve) and the three FuseSeg levels (64 x 128 / 64 / 32 from MobileNetV2 maps of 32 / 96 / 1280 channels).
``eager`` runs it as is, ``compiled`` through ``torch.compile(fullgraph=True)`` with the correspondence count
marked dynamic (``torch._dynamo.mark_dynamic`` on ``M``: one graph for any ``M``, as ``dynamic=True`` gives, while the
feature maps keep static shapes). The compilation happens in the warm-up round and is not timed. The ratio
compiled / eager is written to the compiled entries' ``extra_info["ratio_to_eager"]`` (eager runs first), and
``extra_info["ratio_to_eager_interleaved"]`` holds the same ratio from eager and compiled calls alternated after
the timed rounds (medians of :data:`INTERLEAVED_ROUNDS` each), which a shared machine's drift between the entries
does not move; ``compiled_dynamic`` compiles with ``dynamic=True`` (every size symbolic, the feature maps' too).
``grid_sample`` (80 % of the time, with the output mask multiplied in the same op), the level positions (the
spline on the level's pixel grid, separable squared distances) and farthest point sampling run as opaque ops in the
graph that call the eager kernels (ATen's ``grid_sample``, the tiled grid evaluation, the grid-accelerated numpy
FPS): inductor's CPU decomposition of ``grid_sample``, its fused mask multiply (the comparisons recomputed for
every channel), its fused ``(B, Q, N)`` spline evaluation and the traced dense FPS loop each ran slower than eager,
so on CPU the compiled function runs at eager speed (the rest of the graph is small at N = 48).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import alternated_medians
from fuseseg_geo import LidarCameraCalibration, RangeProjector, SplineWarp, samples

BATCH = 8
LEVELS = ((64, 128), (64, 64), (64, 32))
RGB_MAPS = ((32, (47, 156)), (96, (24, 78)), (1280, (12, 39)))
_MEDIANS: dict[str, float] = {}
INTERLEAVED_ROUNDS = 10


def _inputs() -> tuple[torch.Tensor, ...]:
    root = samples.kitti_object_root() / "training"
    points = np.fromfile(root / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / "000000.txt")
    corr = calibration.correspondences(RangeProjector()(points), (375, 1242))
    target = corr.range_xy[corr.valid][None].expand(BATCH, -1, -1).contiguous()
    source = corr.image_xy[corr.valid][None].expand(BATCH, -1, -1).contiguous()
    mask = torch.ones(target.shape[:2], dtype=torch.bool)
    gen = torch.Generator().manual_seed(0)
    features = tuple(torch.rand(BATCH, c, *size, generator=gen) for c, size in RGB_MAPS)
    return target, source, mask, *features


INPUTS = _inputs()
WARP = SplineWarp(48)

pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py: compiled and eager on one thread


def fit_and_warp(target, source, mask, *features):
    field = WARP.fit(target, source, mask)
    sizes = {"target_frame_size": (64, 512), "source_frame_size": (375, 1242)}
    return [WARP(f, field, target_size=level, **sizes) for f, level in zip(features, LEVELS)]


@pytest.mark.parametrize("entry", ["eager", "compiled", "compiled_dynamic"])
def test_compiled_against_eager(benchmark, entry):
    benchmark.group = "fit + 3-level warp, B = 8, N = 48, CPU"
    run, inputs = fit_and_warp, INPUTS
    if entry == "compiled":
        torch._dynamo.reset()
        inputs = tuple(t.clone() for t in INPUTS)
        for tensor in inputs[:3]:  # target_xy, source_xy, mask: (B, M, ...)
            torch._dynamo.mark_dynamic(tensor, 1)
        run = torch.compile(fit_and_warp, fullgraph=True)
    elif entry == "compiled_dynamic":  # every size symbolic, the feature maps' too
        torch._dynamo.reset()
        run = torch.compile(fit_and_warp, fullgraph=True, dynamic=True)
    with torch.no_grad():
        out = benchmark.pedantic(run, args=inputs, rounds=10, warmup_rounds=1)
    assert [o.shape[-2:] for o in out] == list(LEVELS)
    if benchmark.stats is None:  # --benchmark-disable: the body ran once, untimed
        return
    _MEDIANS[entry] = benchmark.stats.stats.median
    if entry != "eager" and "eager" in _MEDIANS:
        benchmark.extra_info["ratio_to_eager"] = round(_MEDIANS[entry] / _MEDIANS["eager"], 3)
    if entry != "eager":
        benchmark.extra_info["ratio_to_eager_interleaved"] = round(_interleaved_ratio(run, inputs), 3)


def _interleaved_ratio(compiled, inputs) -> float:
    """Median compiled / median eager over :data:`INTERLEAVED_ROUNDS` alternated calls of each."""
    with torch.no_grad():
        medians = alternated_medians(
            {"eager": lambda: fit_and_warp(*INPUTS), "compiled": lambda: compiled(*inputs)}, INTERLEAVED_ROUNDS
        )
    return medians["compiled"] / medians["eager"]
