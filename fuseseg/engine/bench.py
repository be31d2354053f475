"""``fuseseg bench``: inference latency per variant and per control-point count, like the paper's runtime column.

The input is a real frame: the bundled KITTI object frame 000000 (its range image, camera image and the ~19k
correspondences), replicated to the batch size. Each configuration runs ``warmup`` forward passes, then
``repeats`` timed ones, interleaved over the configurations (round by round); on CUDA every timing is bracketed
by ``torch.cuda.synchronize()`` so that it measures the kernels, not their launch. The time covers the whole
forward pass of the model, FuseSeg's per-frame spline fit (control point selection and the linear solve)
included; data loading and the projection are not included.
"""

from __future__ import annotations

import platform
import statistics
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from fuseseg.config import ModelConfig
from fuseseg.contract import PAPER_VARIANTS
from fuseseg.engine.modeling import amp_context, build_from_config, model_inputs, seed_everything

__all__ = ["PAPER_CONTROL_POINTS", "bench_input", "benchmark", "cpu_name", "time_model"]

#: The control-point counts of the paper's Table 3.
PAPER_CONTROL_POINTS = (4, 24, 48, 96, 192, 384)


def bench_input(range_width: int = 512, image_scale: float = 1.0, batch_size: int = 1) -> dict[str, Any]:
    """A collated batch of the bundled KITTI frame 000000 at the given range width and image scale."""
    from fuseseg.data import KittiObjectDataset, collate
    from fuseseg.engine.data import drop_points, scale_sample_image
    from fuseseg_geo import RangeProjector, samples

    data = KittiObjectDataset(
        samples.kitti_object_root(), ["000000"], projector=RangeProjector(64, range_width, (-45.0, 45.0), mode="beam")
    )
    sample = drop_points(scale_sample_image(data[0], image_scale))
    return collate([sample] * batch_size)  # type: ignore[list-item]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _stats(times: list[float]) -> dict[str, float]:
    times = sorted(times)
    return {
        "median_ms": statistics.median(times),
        "p90_ms": times[min(len(times) - 1, round(0.9 * (len(times) - 1)))],
        "mean_ms": statistics.fmean(times),
        "min_ms": times[0],
        "repeats": len(times),
    }


@torch.no_grad()
def _time_once(model: torch.nn.Module, inputs: dict[str, Any], device: torch.device, amp: torch.dtype | None) -> float:
    _sync(device)
    start = time.perf_counter()
    with amp_context(amp, device):
        model(**inputs)
    _sync(device)
    return 1000.0 * (time.perf_counter() - start)


@torch.no_grad()
def time_model(
    model: torch.nn.Module,
    batch: dict[str, Any],
    device: torch.device,
    repeats: int = 20,
    warmup: int = 3,
    amp: torch.dtype | None = None,
) -> dict[str, float]:
    """Median, p90, mean and minimum latency in milliseconds of ``model`` on ``batch``."""
    model = model.to(device).eval()
    inputs = model_inputs(batch, device, model)
    for _ in range(warmup):
        _time_once(model, inputs, device, amp)
    return _stats([_time_once(model, inputs, device, amp) for _ in range(repeats)])


def benchmark(
    variants: Sequence[str] = PAPER_VARIANTS,
    control_points: Sequence[int] = PAPER_CONTROL_POINTS,
    *,
    device: torch.device,
    repeats: int = 20,
    warmup: int = 3,
    batch_size: int = 1,
    range_width: int = 512,
    image_scale: float = 1.0,
    crf: bool = True,
    amp: torch.dtype | None = None,
    progress: bool = True,
    sweep_variant: str = "fuseseg",
) -> list[dict[str, Any]]:
    """Time every variant (those with a warp at 48 control points), then ``sweep_variant`` per control-point count.

    The timed repeats are interleaved: each round times every configuration once, so that a slow spell of a
    shared machine (another job starting) slows every configuration alike instead of one of them.

    Args:
        variants: registered names or import paths (``fuseseg.models.list_models()``; your own model too).
        control_points: the counts of the sweep (empty: none).
        crf: the CRF of the models that have one (ignored by the others).

    Returns:
        One row per configuration: ``method``, ``variant``, ``num_control_points`` and the latency figures.
    """
    from fuseseg.models import get_model

    def has_warp(variant: str) -> bool:
        return "num_control_points" in get_model(variant).arguments

    batch = bench_input(range_width, image_scale, batch_size)
    runs: list[tuple[str, str, int | None]] = [(v, v, 48 if has_warp(v) else None) for v in variants]
    runs += [(f"{sweep_variant}, {k} control points", sweep_variant, k) for k in control_points]
    models, inputs = [], []
    for _, variant, k in runs:
        seed_everything(0)
        takes_crf = "crf" in get_model(variant).arguments
        settings = ModelConfig(variant=variant, crf=crf or not takes_crf, num_control_points=k or 48)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = build_from_config(settings)
        models.append(model.to(device).eval())
        inputs.append(model_inputs(batch, device, model))
        for _ in range(warmup):
            _time_once(models[-1], inputs[-1], device, amp)
    times: list[list[float]] = [[] for _ in runs]
    for _ in range(repeats):
        for i, model in enumerate(models):
            times[i].append(_time_once(model, inputs[i], device, amp))
    rows = []
    for (method, variant, k), t in zip(runs, times):
        timing = _stats(t)
        rows.append({"method": method, "variant": variant, "num_control_points": k, **timing})
        if progress:
            print(f"{method:32s} median {timing['median_ms']:8.1f} ms   p90 {timing['p90_ms']:8.1f} ms", flush=True)
    return rows


def format_bench(rows: Sequence[dict[str, Any]], device: str, batch: dict[str, Any] | None = None) -> str:
    """Markdown table of :func:`benchmark` rows."""
    lines = [
        f"Latency per forward pass on {device} (median and p90 over the timed repeats, after warm-up)",
        "",
        "| method | control points | median ms | p90 ms |",
        "|---|---|---|---|",
    ]
    for r in rows:
        k = "-" if r["num_control_points"] is None else str(r["num_control_points"])
        lines.append(f"| {r['method']} | {k} | {r['median_ms']:.1f} | {r['p90_ms']:.1f} |")
    return "\n".join(lines) + "\n"


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows (often just the architecture)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_name(device: torch.device) -> str:
    """A readable name of the device (GPU model or CPU with its thread count)."""
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA)"
    return f"CPU {cpu_name()} with {torch.get_num_threads()} torch threads"
