"""FuseSeg with and without ``rgb_crop`` beside SqueezeSeg, batch 1, on a real KITTI frame, in one run.

Input: KITTI object frame 000001 (range image 64 x 512, image 375 x 1242), as the data pipeline gives it. The
variants are timed round-robin (one call of each per round, so that a shared machine's load falls on all of them
alike) and the ratios fuseseg / sqseg with and without the crop go in ``extra_info``, with the crop's box.

    FUSESEG_BENCH_THREADS=1 .venv/bin/python -m pytest benchmarks/test_bench_rgb_crop.py \\
        --benchmark-enable --benchmark-only -q
"""

from __future__ import annotations

import os
import statistics
import time
import warnings

import pytest
import torch

from fuseseg.models import RandomInitWarning, build_model

torch.set_num_threads(int(os.environ.get("FUSESEG_BENCH_THREADS", "1")))
INPUTS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")
ROUNDS = int(os.environ.get("FUSESEG_BENCH_ROUNDS", "10"))
VARIANTS = {"sqseg": ("sqseg", {}), "fuseseg": ("fuseseg", {}), "fuseseg_crop": ("fuseseg", {"rgb_crop": True})}


def _frame() -> dict[str, torch.Tensor]:
    from fuseseg.data import KittiObjectDataset, collate
    from fuseseg_geo import samples

    batch = collate([KittiObjectDataset(samples.kitti_object_root(), frames=["000001"])[0]])
    return {k: batch[k] for k in INPUTS}


FRAME = _frame()


def _models() -> dict[str, torch.nn.Module]:
    built = {}
    for key, (name, options) in VARIANTS.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomInitWarning)  # latency does not depend on the weights
            torch.manual_seed(0)
            built[key] = build_model(name, **options).eval()
    return built


MODELS = _models()


def _crop_box() -> tuple[int, int, int, int] | None:
    net = MODELS["fuseseg_crop"]
    field = net.fit(FRAME)
    visible = net.visibility(FRAME["corr_range_xy"], FRAME["corr_mask"], tuple(FRAME["range_image"].shape[-2:]))
    net._visible = visible
    try:
        return net.rgb_crop_box(field, tuple(FRAME["range_image"].shape[-2:]), tuple(FRAME["image"].shape[-2:]))
    finally:
        net._visible = None


@pytest.mark.benchmark(group="rgb-crop")
def test_fuseseg_with_and_without_the_crop(benchmark) -> None:
    times: dict[str, list[float]] = {k: [] for k in MODELS}
    with torch.inference_mode():
        for net in MODELS.values():  # warm-up
            net(**FRAME)
        for _ in range(ROUNDS):
            for key, net in MODELS.items():
                start = time.perf_counter()
                net(**FRAME)
                times[key].append(time.perf_counter() - start)
    median = {k: statistics.median(v) for k, v in times.items()}
    benchmark.extra_info["torch_threads"] = torch.get_num_threads()
    benchmark.extra_info["median_ms"] = {k: round(1e3 * v, 2) for k, v in median.items()}
    benchmark.extra_info["fuseseg_over_sqseg"] = round(median["fuseseg"] / median["sqseg"], 3)
    benchmark.extra_info["fuseseg_crop_over_sqseg"] = round(median["fuseseg_crop"] / median["sqseg"], 3)
    benchmark.extra_info["crop_over_full"] = round(median["fuseseg_crop"] / median["fuseseg"], 3)
    benchmark.extra_info["crop_box_top_left_bottom_right"] = _crop_box()

    def crop() -> None:
        with torch.inference_mode():
            MODELS["fuseseg_crop"](**FRAME)

    benchmark.pedantic(crop, rounds=ROUNDS, warmup_rounds=1, iterations=1)
