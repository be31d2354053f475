"""Device and graph-capture checks: CUDA (skipped without one), torch.export and torch.jit.trace of the warp."""

import pytest
import torch

from fuseseg_geo import PolyharmonicSpline, RangeProjector, SplineWarp, farthest_point_sampling

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


class _WarpFromTensors(torch.nn.Module):
    """What an exported model does: the fit happens outside, the graph gets the fitted spline's tensors."""

    def __init__(self) -> None:
        super().__init__()
        self.warp = SplineWarp(16)

    def forward(self, features, centers, weights, affine, offset, scale):
        field = PolyharmonicSpline(centers, weights, affine, offset, scale, order=1)
        return self.warp(
            features, field, target_size=(64, 32), target_frame_size=(64, 512), source_frame_size=(375, 1242)
        )


def _fitted(frame):
    field = SplineWarp(16).fit(frame.target_xy, frame.source_xy)
    return (torch.rand(1, 8, 12, 39), field.centers, field.weights, field.affine, field.offset, field.scale)


def test_torch_export_matches_eager(frames):
    args = _fitted(frames["000001"])
    module = _WarpFromTensors()
    with torch.no_grad():
        exported = torch.export.export(module, args)
        torch.testing.assert_close(exported.module()(*args), module(*args))


def test_jit_trace_matches_eager(frames):
    args = _fitted(frames["000001"])
    module = _WarpFromTensors()
    with torch.no_grad(), pytest.warns(torch.jit.TracerWarning):
        traced = torch.jit.trace(module, args)
    torch.testing.assert_close(traced(*args), module(*args))


@cuda
def test_cuda_matches_cpu(frames):
    frame = frames["000001"]
    image = RangeProjector()(torch.from_numpy(frame.points).cuda())
    assert torch.equal(image.index.cpu(), frame.range_image.index)
    target, source = frame.target_xy, frame.source_xy
    idx_cpu = farthest_point_sampling(target, 48)
    idx_gpu = farthest_point_sampling(target.cuda(), 48)
    assert torch.equal(idx_gpu.cpu(), idx_cpu)
    warp = SplineWarp(48)
    features = torch.rand(1, 32, 47, 156)
    cpu = warp(
        features,
        warp.fit(target, source),
        target_size=(64, 128),
        target_frame_size=(64, 512),
        source_frame_size=(375, 1242),
    )
    gpu = warp(
        features.cuda(),
        warp.fit(target.cuda(), source.cuda()),
        target_size=(64, 128),
        target_frame_size=(64, 512),
        source_frame_size=(375, 1242),
    )
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-4, rtol=1e-4)
    for num in (48, 384):
        spline = PolyharmonicSpline.fit(target[:, :num].cuda(), source[:, :num].cuda())
        ref = PolyharmonicSpline.fit(target[:, :num], source[:, :num])
        torch.testing.assert_close(spline(target.cuda()).cpu(), ref(target), atol=2e-2, rtol=1e-4)
