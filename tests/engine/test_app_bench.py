"""The latency benchmark: figures are ordered, every requested configuration is timed, the table is complete."""

from __future__ import annotations

import torch

from fuseseg.engine.bench import benchmark, format_bench, time_model


def test_time_model_figures() -> None:
    model = torch.nn.Conv2d(5, 4, 1)

    class Wrapped(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = model

        def forward(self, range_image: torch.Tensor, **_: torch.Tensor) -> torch.Tensor:
            return self.conv(range_image)

    batch = {k: torch.zeros(1, 5, 64, 32) if k == "range_image" else torch.zeros(1) for k in
             ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")}  # fmt: skip
    t = time_model(Wrapped(), batch, torch.device("cpu"), repeats=5, warmup=1)
    assert 0 < t["min_ms"] <= t["median_ms"] <= t["p90_ms"] and t["repeats"] == 5


def test_benchmark_rows_per_variant_and_control_points() -> None:
    rows = benchmark(["sqseg", "fuseseg"], [4, 24], device=torch.device("cpu"), repeats=1, warmup=0,
                     range_width=32, image_scale=0.125, crf=False, progress=False)  # fmt: skip
    assert [(r["method"], r["num_control_points"]) for r in rows] == [
        ("sqseg", None), ("fuseseg", 48), ("fuseseg, 4 control points", 4), ("fuseseg, 24 control points", 24)
    ]  # fmt: skip
    table = format_bench(rows, "cpu")
    assert table.count("\n| ") == 4 + 1 and "| fuseseg, 24 control points | 24 |" in table
