"""FuseSeg with and without ``rgb_crop`` beside SqueezeSeg, batch 1, on the real KITTI frames, in one run.

Input: the bundled KITTI object frames 000000 and 000001 (range image 64 x 512, images 370 x 1224 and 375 x 1242),
as the data pipeline gives them. The variants are timed round-robin (one call of each per round, so that a shared
machine's load falls on all of them alike): SqueezeSeg; FuseSeg without and with the crop (the default margin,
64 pixels); the crop with margin 0 (tighter than the features' documented bound allows, to show what the margin
costs); and FuseSeg with and without the crop with MobileNetV2's layers run on the whole map instead of in row
strips (``row_strips=()``, see :class:`fuseseg.models.MobileNetV2`). SqueezeSeg and FuseSeg's range branch run
their own row strips in every variant (the decoder's full-resolution tail and the CRF, see
:mod:`fuseseg.models.row_strips`), so that both models are timed at their best. ``extra_info`` holds each
variant's median and minimum (ms), its ratio to SqueezeSeg (medians), the same from the thread's CPU time, and the
crop boxes.

    FUSESEG_BENCH_THREADS=1 .venv/bin/python -m pytest benchmarks/test_bench_rgb_crop.py \\
        --benchmark-enable --benchmark-only -q
"""

from __future__ import annotations

import os
import statistics
import time
import warnings
from collections.abc import Callable

import pytest
import torch

from fuseseg.models import RandomInitWarning, build_model

torch.set_num_threads(int(os.environ.get("FUSESEG_BENCH_THREADS", "1")))
INPUTS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")
ROUNDS = int(os.environ.get("FUSESEG_BENCH_ROUNDS", "10"))
FRAMES = ("000000", "000001")
# name -> (model, options, MobileNetV2 in row strips)
VARIANTS: dict[str, tuple[str, dict, bool]] = {
    "sqseg": ("sqseg", {}, True),
    "fuseseg": ("fuseseg", {}, True),
    "fuseseg_crop": ("fuseseg", {"rgb_crop": True}, True),
    "fuseseg_crop_margin0": ("fuseseg", {"rgb_crop": True, "rgb_crop_margin": 0}, True),
    "fuseseg_no_strips": ("fuseseg", {}, False),
    "fuseseg_crop_no_strips": ("fuseseg", {"rgb_crop": True}, False),
}


def _frames() -> dict[str, dict[str, torch.Tensor]]:
    from fuseseg.data import KittiObjectDataset, collate
    from fuseseg_geo import samples

    data = KittiObjectDataset(samples.kitti_object_root(), frames=list(FRAMES))
    return {name: {k: v for k, v in collate([data[i]]).items() if k in INPUTS} for i, name in enumerate(FRAMES)}


FRAME_INPUTS = _frames()


def _models() -> dict[str, Callable[[dict[str, torch.Tensor]], object]]:
    built: dict[str, Callable[[dict[str, torch.Tensor]], object]] = {}
    for key, (name, options, strips) in VARIANTS.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomInitWarning)  # latency does not depend on the weights
            torch.manual_seed(0)  # every FuseSeg variant holds the same weights
            net = build_model(name, **options).eval()
        if not strips:
            net.rgb_branch.row_strips = ()

        def call(inputs: dict[str, torch.Tensor], net: torch.nn.Module = net) -> object:
            return net(**inputs)

        built[key] = call
    return built


MODELS = _models()


def _crop_box(frame: dict[str, torch.Tensor], **options: object) -> tuple[int, int, int, int] | None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        net = build_model("fuseseg", rgb_crop=True, **options).eval()
    field = net.fit(frame)
    range_size = tuple(frame["range_image"].shape[-2:])
    net._visible = net.visibility(frame["corr_range_xy"], frame["corr_mask"], range_size)
    return net.rgb_crop_box(field, range_size, tuple(frame["image"].shape[-2:]))


@pytest.mark.benchmark(group="rgb-crop")
@pytest.mark.parametrize("frame", FRAMES)
def test_fuseseg_with_and_without_the_crop(benchmark, frame: str) -> None:
    inputs = FRAME_INPUTS[frame]
    times: dict[str, list[float]] = {k: [] for k in MODELS}
    cpu: dict[str, list[float]] = {k: [] for k in MODELS}
    rounds = 1 if benchmark.disabled else ROUNDS  # --benchmark-disable: one untimed pass of every variant
    with torch.inference_mode():
        for call in MODELS.values():  # warm-up
            call(inputs)
        for _ in range(rounds):
            for key, call in MODELS.items():
                start, start_cpu = time.perf_counter(), time.thread_time()
                call(inputs)
                times[key].append(time.perf_counter() - start)
                cpu[key].append(time.thread_time() - start_cpu)
    median = {k: statistics.median(v) for k, v in times.items()}
    benchmark.extra_info["torch_threads"] = torch.get_num_threads()
    benchmark.extra_info["image"] = list(inputs["image"].shape[-2:])
    benchmark.extra_info["median_ms"] = {k: round(1e3 * v, 1) for k, v in median.items()}
    benchmark.extra_info["min_ms"] = {k: round(1e3 * min(v), 1) for k, v in times.items()}
    benchmark.extra_info["over_sqseg"] = {k: round(v / median["sqseg"], 3) for k, v in median.items() if k != "sqseg"}
    benchmark.extra_info["crop_over_full"] = round(median["fuseseg_crop"] / median["fuseseg"], 3)
    # The calling thread's CPU time (with one torch thread every op runs on it): on a machine shared with other
    # jobs it leaves out the time the scheduler gave to them, which wall-clock medians do not.
    cpu_median = {k: statistics.median(v) for k, v in cpu.items()}
    benchmark.extra_info["cpu_median_ms"] = {k: round(1e3 * v, 1) for k, v in cpu_median.items()}
    benchmark.extra_info["cpu_over_sqseg"] = {
        k: round(v / cpu_median["sqseg"], 3) for k, v in cpu_median.items() if k != "sqseg"
    }
    with torch.inference_mode():
        benchmark.extra_info["crop_box_top_left_bottom_right"] = _crop_box(inputs)
        benchmark.extra_info["crop_box_margin0"] = _crop_box(inputs, rgb_crop_margin=0)

    def crop() -> None:
        with torch.inference_mode():
            MODELS["fuseseg_crop"](inputs)

    benchmark.pedantic(crop, rounds=rounds, warmup_rounds=1, iterations=1)
