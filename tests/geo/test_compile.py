"""torch.compile of the hot path (fit + three-level warp): one graph, no graph break, no recompilation for
another correspondence count; torch.func.vmap over the fit is refused as documented."""

from __future__ import annotations

import pytest
import torch
from torch._dynamo.testing import CompileCounter

from fuseseg_geo import PolyharmonicSpline, SplineWarp, checks_enabled, set_checks_enabled

LEVELS = ((64, 128), (64, 64), (64, 32))
MAPS = ((8, (47, 156)), (8, (24, 78)), (8, (12, 39)))


def fit_and_warp(warp: SplineWarp, target, source, mask, *features):
    field = warp.fit(target, source, mask)
    sizes = {"target_frame_size": (64, 512), "source_frame_size": (375, 1242)}
    return [warp(f, field, target_size=level, **sizes) for f, level in zip(features, LEVELS)]


def batch(frame, num: int, size: int = 2):
    target = frame.target_xy[:, :num].expand(size, -1, -1).contiguous()
    source = frame.source_xy[:, :num].expand(size, -1, -1).contiguous()
    mask = torch.ones(size, num, dtype=torch.bool)
    mask[1, num // 2 :] = False  # ragged
    gen = torch.Generator().manual_seed(0)
    features = [torch.rand(size, c, *s, generator=gen) for c, s in MAPS]
    return target, source, mask, *features


@pytest.mark.parametrize("mode", ["spline", "hybrid"])
@pytest.mark.parametrize("dynamic", ["all sizes", "M only"])
def test_one_graph_for_any_correspondence_count(frames, mode, dynamic):
    frame = frames["000000"]
    warp = SplineWarp(48, mode=mode)
    counter = CompileCounter()
    torch._dynamo.reset()
    # fullgraph: a graph break is an error. "M only": the feature maps keep static shapes (inductor's CPU
    # grid_sample is much faster so), the correspondence count is marked dynamic.
    compiled = torch.compile(
        fit_and_warp, backend=counter, fullgraph=True, dynamic=True if dynamic == "all sizes" else None
    )
    with torch.no_grad():
        for num in (16000, 17000, 18000, 19000):
            inputs = batch(frame, num)
            if dynamic == "M only":
                for tensor in inputs[:3]:
                    torch._dynamo.mark_dynamic(tensor, 1)
            got = compiled(warp, *inputs)
            expected = fit_and_warp(warp, *inputs)
            for g, e in zip(got, expected):
                torch.testing.assert_close(g, e, atol=1e-4, rtol=1e-4)
    assert counter.frame_count == 1  # one graph, never recompiled


def test_value_checks_are_off_while_tracing():
    seen = []

    def probe(x):
        seen.append(checks_enabled())
        return x + 1

    torch._dynamo.reset()
    torch.compile(probe, backend="eager", fullgraph=True)(torch.zeros(2))
    assert seen == [False] and checks_enabled()


def test_vmap_over_the_fit_is_unsupported_as_documented():
    # the fit is batched itself (pass (B, N, C) and a mask): vmap trips on its value checks, then on its in-place
    # assembly of the system (out= writes into one buffer)
    centers, values = torch.rand(3, 6, 2), torch.rand(3, 6, 2)

    def fit_one(c, v):
        return PolyharmonicSpline.fit(c[None], v[None])(c[None])[0]

    with pytest.raises(RuntimeError, match="data-dependent control flow"):
        torch.func.vmap(fit_one)(centers, values)
    with set_checks_enabled(False), pytest.raises(RuntimeError, match="inplace|out="):
        torch.func.vmap(fit_one)(centers, values)


def test_compiled_gradients_equal_eager(frames):
    # the compiled graph calls grid_sample and farthest point sampling as opaque ops: the gradients with respect
    # to the features and the image positions pass through them as in eager mode
    frame = frames["000001"]
    warp = SplineWarp(24)
    target, source, mask, *features = batch(frame, 3000)
    grads = []
    for fn in (fit_and_warp, torch.compile(fit_and_warp, backend="aot_eager", fullgraph=True)):
        src = source.clone().requires_grad_()
        feats = [f.clone().requires_grad_() for f in features]
        sum(o.square().sum() for o in fn(warp, target, src, mask, *feats)).backward()
        grads.append([src.grad, *(f.grad for f in feats)])
    for compiled, eager in zip(grads[1], grads[0]):
        torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-4)
