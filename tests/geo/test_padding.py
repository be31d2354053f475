"""pad_correspondences: the padded batch fits like its samples, padding without the mask is refused."""

from __future__ import annotations

import pytest
import torch

from fuseseg_geo import SplineWarp, pad_correspondences


def test_padded_batch_fits_like_each_sample(frames):
    samples = [(f.target_xy[0], f.source_xy[0]) for f in frames.values()]
    target, source, mask = pad_correspondences(samples)
    assert target.shape == (len(samples), max(len(t) for t, _ in samples), 2)
    assert mask.sum(1).tolist() == [len(t) for t, _ in samples]
    warp = SplineWarp(48)
    together = warp.fit(target, source, mask)
    query = frames["000000"].target_xy[:, ::11]
    for b, (t, s) in enumerate(samples):
        alone = warp.fit(t[None], s[None])
        torch.testing.assert_close(together(query.expand(len(samples), -1, -1))[b], alone(query)[0])


def test_padding_without_the_mask_is_refused(frames):
    samples = [(f.target_xy[0], f.source_xy[0]) for f in frames.values()]
    target, source, _ = pad_correspondences(samples)
    with pytest.raises(ValueError, match="target_xy holds .* non-finite"):
        SplineWarp(48).fit(target, source)


def test_extra_tensors_dtypes_and_gradients():
    depth = torch.rand(3, requires_grad=True)
    a = (torch.rand(3, 2), torch.rand(3, 2), depth, torch.tensor([1, 2, 3]), torch.ones(3, dtype=torch.bool))
    b = (torch.rand(1, 2), torch.rand(1, 2), torch.rand(1), torch.tensor([4]), torch.ones(1, dtype=torch.bool))
    *padded, mask = pad_correspondences([a, b], padding_value=0.0)
    assert mask.tolist() == [[True, True, True], [True, False, False]]
    assert padded[2].shape == (2, 3) and padded[3][1].tolist() == [4, 0, 0] and padded[4][1].tolist() == [1, 0, 0]
    assert torch.equal(padded[0][0], a[0]) and (padded[0][1, 1:] == 0).all()
    padded[2].sum().backward()
    assert torch.equal(depth.grad, torch.ones(3))


def test_empty_samples_get_false_rows():
    target, _, mask = pad_correspondences([(torch.zeros(0, 2), torch.zeros(0, 2)), (torch.ones(2, 2),) * 2])
    assert mask.tolist() == [[False, False], [True, True]] and target[0].isnan().all()


@pytest.mark.parametrize(
    ("samples", "match"),
    [
        ([], "non-empty list"),
        (torch.zeros(2, 3, 2), "non-empty list"),
        ([torch.zeros(3, 2)], r"samples\[0\] must be a tuple"),
        ([(torch.zeros(3, 2), torch.zeros(2, 2))], "same length"),
        ([(torch.zeros(3, 2), torch.zeros(3, 2)), (torch.zeros(3, 2),)], r"samples\[1\] has 1 tensors"),
        ([(torch.zeros(3, 2),), (torch.zeros(3, 3),)], "trailing shapes"),
        ([(torch.zeros(3, 2),), (torch.zeros(3, 2, dtype=torch.float64),)], "dtypes"),
    ],
)
def test_bad_input(samples, match):
    with pytest.raises((ValueError, TypeError), match=match):
        pad_correspondences(samples)
