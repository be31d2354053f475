"""The spline fit at explicit thread counts, each in a subprocess with a timeout (a hang fails, it does not block).

The test process itself runs with the suite's thread settings; users call ``torch.set_num_threads(n)`` first, and
torch's batched CPU LU misbehaves from n = 2 on past ~150 x 150 (it printed MKL's "DLASWP" error and hung, or
returned pivots that ``lu_solve`` refused). Each child fits B = 8 samples at sizes on both sides of that limit,
for orders 1 and 2, with gradients, and checks that the spline interpolates its values.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

CHILD = textwrap.dedent(
    """
    import json, sys, torch
    torch.set_num_threads(int(sys.argv[1]))
    from fuseseg_geo import PolyharmonicSpline
    worst = {}
    for num in (48, 150, 151, 192, 384, 512):
        g = torch.Generator().manual_seed(num)
        centers = (torch.rand(8, num, 2, generator=g, dtype=torch.float64) * 500).requires_grad_()
        values = torch.rand(8, num, 2, generator=g, dtype=torch.float64) * 500
        for order in (1, 2):
            spline = PolyharmonicSpline.fit(centers, values, order=order)
            fitted = spline(centers.detach())
            spline(centers.detach() + 0.5).sum().backward()
            assert torch.isfinite(centers.grad).all() and bool(spline.valid.all())
            worst[f"{num}/{order}"] = float((fitted - values).abs().max())
    print(json.dumps({"threads": torch.get_num_threads(), "worst": worst}))
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("threads", [1, 2, 4])
def test_fit_returns_and_interpolates_at_any_thread_count(threads: int) -> None:
    try:
        run = subprocess.run(
            [sys.executable, "-c", CHILD, str(threads)], capture_output=True, text=True, timeout=240, check=False
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"PolyharmonicSpline.fit hung with torch.set_num_threads({threads})")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "DLASWP" not in run.stderr  # MKL's complaint came before the wrong pivots and the hangs
    report = json.loads(run.stdout.strip().splitlines()[-1])
    assert report["threads"] == threads
    # interpolation on values of size ~500 px, solved in float64
    assert max(report["worst"].values()) < 1e-6, report["worst"]
