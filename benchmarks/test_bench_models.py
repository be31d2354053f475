"""Batch-1 inference latency of the paper's variants on the real frame's sizes, in one run so the ratios compare.

Input: KITTI object frame 000001 as the data pipeline gives it (range image 64 x 512, image 375 x 1242, 17,312
correspondences). Groups:

- ``models-variants``: sqseg, sqseg_rgb, fuseseg_rrgb, fuseseg (N = 48) end to end (the fit included);
- ``models-control-points``: fuseseg with N in {4, 24, 48, 96, 192, 384}, end to end;
- ``models-warp-control-points``: the warp alone (fit + three samplings) at each N, the only part that changes;
- ``models-parts``: fuseseg (N = 48) beside its parts: the warp (fit + three samplings of the squeezed maps),
  the fit alone, MobileNetV2 on the image, SqueezeSeg without the CRF, the CRF alone;
- ``models-squeeze-before-warp``: fuseseg with the RGB squeeze before the warp (default) and after it (plain);
- ``models-interleaved``: sqseg, fuseseg (N = 4, 48, 384; N = 48 also with ``rgb_crop``), the warp and
  MobileNetV2 timed round-robin, and the ratios from them (in ``extra_info``): the robust comparison on a shared
  machine (``test_bench_rgb_crop.py`` compares the crop's variants on both bundled frames).

    .venv/bin/pytest benchmarks/test_bench_models.py --benchmark-enable --benchmark-only \\
        --benchmark-json=benchmarks/models.json

Every timed call runs under ``torch.inference_mode`` and synchronises when the device is CUDA
(``FUSESEG_BENCH_DEVICE=cuda``); the default is the CPU. ``FUSESEG_BENCH_THREADS=n`` sets torch's thread count
(default: torch's own). On a shared machine use 1: when other processes hold the cores, every OpenMP parallel
region of a 2-thread run waits for a descheduled thread, which inflates small element-wise ops 30-fold (measured
here: the 14k-query spline evaluation took 70 ms per level with 2 threads under load, 0.5-1.2 ms with 1).
"""

from __future__ import annotations

import os
import statistics
import time
import warnings
from collections.abc import Callable

import pytest
import torch
import torch.nn.functional as F

from fuseseg.models import MODEL_NAMES, RandomInitWarning, build_model

DEVICE = torch.device(os.environ.get("FUSESEG_BENCH_DEVICE", "cpu"))
if os.environ.get("FUSESEG_BENCH_THREADS"):
    torch.set_num_threads(int(os.environ["FUSESEG_BENCH_THREADS"]))
CONTROL_POINTS = (4, 24, 48, 96, 192, 384)
INPUTS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")
ROUNDS = int(os.environ.get("FUSESEG_BENCH_ROUNDS", "10"))
WARMUP = 2


def _frame() -> dict[str, torch.Tensor]:
    from fuseseg.data import KittiObjectDataset, collate
    from fuseseg_geo import samples

    batch = collate([KittiObjectDataset(samples.kitti_object_root(), frames=["000001"])[0]])
    return {k: batch[k].to(DEVICE) for k in INPUTS}


FRAME = _frame()
_MODELS: dict[tuple, torch.nn.Module] = {}


def model(name: str, **kwargs) -> torch.nn.Module:
    key = (name, *sorted(kwargs.items()))
    if key not in _MODELS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomInitWarning)  # latency does not depend on the weights
            torch.manual_seed(0)
            _MODELS[key] = build_model(name, **kwargs).to(DEVICE).eval()
    return _MODELS[key]


def run(benchmark, fn: Callable[[], object]) -> None:
    def timed() -> None:
        with torch.inference_mode():
            fn()
        if DEVICE.type == "cuda":
            torch.cuda.synchronize()

    benchmark.extra_info["device"] = str(DEVICE)
    benchmark.extra_info["torch_threads"] = torch.get_num_threads()
    benchmark.pedantic(timed, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)


@pytest.mark.benchmark(group="models-variants")
@pytest.mark.parametrize("name", MODEL_NAMES)
def test_variant(benchmark, name: str) -> None:
    net = model(name)
    benchmark.extra_info["parameters"] = sum(p.numel() for p in net.parameters())
    run(benchmark, lambda: net(**FRAME))


@pytest.mark.benchmark(group="models-control-points")
@pytest.mark.parametrize("num_control_points", CONTROL_POINTS)
def test_fuseseg_control_points(benchmark, num_control_points: int) -> None:
    net = model("fuseseg", num_control_points=num_control_points)
    run(benchmark, lambda: net(**FRAME))


@pytest.mark.benchmark(group="models-warp-control-points")
@pytest.mark.parametrize("num_control_points", CONTROL_POINTS)
def test_warp_control_points(benchmark, num_control_points: int) -> None:
    # Only the warp changes with N, so this group isolates the difference the end-to-end group measures
    # (whose rounds of 0.5 s each are more exposed to a shared machine's load drifting between tests).
    run(benchmark, _warp(model("fuseseg", num_control_points=num_control_points)))


@pytest.mark.benchmark(group="models-squeeze-before-warp")
@pytest.mark.parametrize("squeeze_before_warp", [True, False])
def test_squeeze_before_warp(benchmark, squeeze_before_warp: bool) -> None:
    net = model("fuseseg", squeeze_before_warp=squeeze_before_warp)
    run(benchmark, lambda: net(**FRAME))


def _squeezed_rgb_maps(net) -> list[tuple[torch.Tensor, tuple[int, int]]]:
    """The three RGB maps FuseSeg warps (after the squeeze's RGB slice) and their target sizes."""
    with torch.inference_mode():
        feats = dict(zip(net._rgb_layers, net.rgb_branch(FRAME["image"])))
    rb = net.range_branch
    maps = []
    for layer, (fire, c_range, size) in {
        "fire2": (rb.fire3, 128, (64, 128)),
        "fire4": (rb.fire5, 256, (64, 64)),
        "fire7": (rb.fire8, 384, (64, 32)),
    }.items():
        with torch.inference_mode():
            maps.append((F.conv2d(feats[net.fused_layers[layer]], fire.squeeze.weight[:, c_range:]), size))
    return maps


def _warp(net) -> Callable[[], object]:
    """What FuseSeg's forward spends on the warp: one fit, three samplings of the squeezed RGB maps."""
    corr = (FRAME["corr_range_xy"], FRAME["corr_image_xy"], FRAME["corr_mask"])
    range_frame, image_frame = tuple(FRAME["range_image"].shape[-2:]), tuple(FRAME["image"].shape[-2:])
    maps = _squeezed_rgb_maps(net)

    def warp() -> None:
        field = net.fit(*corr)
        for source, size in maps:
            net.warp(source, field, target_size=size, target_frame_size=range_frame, source_frame_size=image_frame)

    return warp


def _part(part: str) -> Callable[[], object]:
    net = model("fuseseg")
    corr = (FRAME["corr_range_xy"], FRAME["corr_image_xy"], FRAME["corr_mask"])
    sq = model("sqseg")
    sq_plain = model("sqseg", crf=False)
    with torch.inference_mode():
        xyz = sq.normalize(FRAME["range_image"])[:, :3]
        logits = torch.randn(1, 4, *FRAME["range_image"].shape[-2:], device=DEVICE)
    parts: dict[str, Callable[[], object]] = {
        "fuseseg": lambda: net(**FRAME),
        "warp": _warp(net),
        "fit": lambda: net.fit(*corr),
        "mobilenetv2": lambda: net.rgb_branch(FRAME["image"]),
        "squeezeseg_without_crf": lambda: sq_plain(FRAME["range_image"], FRAME["mask"]),
        "crf": lambda: sq.crf(logits, xyz, FRAME["mask"]),
    }
    return parts[part]


@pytest.mark.benchmark(group="models-parts")
@pytest.mark.parametrize("part", ["fuseseg", "warp", "fit", "mobilenetv2", "squeezeseg_without_crf", "crf"])
def test_fuseseg_parts(benchmark, part: str) -> None:
    run(benchmark, _part(part))


@pytest.mark.benchmark(group="models-interleaved")
def test_interleaved_ratios(benchmark) -> None:
    """Every round times each case once, so a shared machine's drifting load hits all cases alike.

    The timed quantity is one round of all cases; ``extra_info`` holds each case's min and median (ms) and the
    ratios computed from the mins.
    """
    cases: dict[str, Callable[[], object]] = {
        "sqseg": lambda: model("sqseg")(**FRAME),
        "fuseseg": lambda: model("fuseseg")(**FRAME),
        "fuseseg_crop": lambda: model("fuseseg", rgb_crop=True)(**FRAME),
        "fuseseg_n4": lambda: model("fuseseg", num_control_points=4)(**FRAME),
        "fuseseg_n384": lambda: model("fuseseg", num_control_points=384)(**FRAME),
        "warp_n48": _warp(model("fuseseg")),
        "mobilenetv2": lambda: model("fuseseg").rgb_branch(FRAME["image"]),
    }
    times: dict[str, list[float]] = {name: [] for name in cases}

    def one_round() -> None:
        for name, fn in cases.items():
            start = time.perf_counter()
            fn()
            if DEVICE.type == "cuda":
                torch.cuda.synchronize()
            times[name].append(time.perf_counter() - start)

    run(benchmark, one_round)
    if benchmark.stats is None:  # --benchmark-disable: one untimed round, nothing to report
        return
    times = {name: t[WARMUP:] for name, t in times.items()}  # drop the warm-up rounds
    best = {name: min(t) for name, t in times.items()}
    for name, t in times.items():
        benchmark.extra_info[f"{name}_min_ms"] = round(best[name] * 1000, 2)
        benchmark.extra_info[f"{name}_median_ms"] = round(statistics.median(t) * 1000, 2)
    benchmark.extra_info["fuseseg_over_sqseg"] = round(best["fuseseg"] / best["sqseg"], 3)
    benchmark.extra_info["fuseseg_crop_over_sqseg"] = round(best["fuseseg_crop"] / best["sqseg"], 3)
    benchmark.extra_info["warp_share_of_fuseseg"] = round(best["warp_n48"] / best["fuseseg"], 4)
    benchmark.extra_info["n384_over_n4"] = round(best["fuseseg_n384"] / best["fuseseg_n4"], 3)
