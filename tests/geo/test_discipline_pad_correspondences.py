"""pad_correspondences: smoke, exceptions, shapes, values against torch's pad_sequence, gradients, torch.compile.

Reference: :func:`torch.nn.utils.rnn.pad_sequence` (``batch_first=True``) pads each position of the samples' tuples
the same way, and the mask is ``arange(M) < lengths``. The padded tensors are copies of the samples, so the
gradient of a padded entry goes to its sample entry and the padding gets none (gradcheck in float64).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn.utils.rnn import pad_sequence

from fuseseg_geo import pad_correspondences


def _samples(counts: list[int], device: torch.device, dtype: torch.dtype, seed: int = 0) -> list[tuple]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for m in counts:
        target = torch.rand(m, 2, generator=gen) * torch.tensor([512.0, 64.0])
        source = torch.rand(m, 2, generator=gen) * torch.tensor([1242.0, 375.0])
        out.append((target.to(device, dtype), source.to(device, dtype)))
    return out


def _assert_equal_with_nan(actual: torch.Tensor, expected: torch.Tensor) -> None:
    assert actual.shape == expected.shape and actual.dtype == expected.dtype
    assert torch.equal(actual.isnan(), expected.isnan())
    assert torch.equal(actual.nan_to_num(), expected.nan_to_num())


class TestPadCorrespondences:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        samples = _samples([3, 1], device, dtype)
        target, source, mask = pad_correspondences(samples)
        assert target.shape == source.shape == (2, 3, 2) and mask.shape == (2, 3)
        assert target.dtype == source.dtype == dtype and mask.dtype == torch.bool
        assert target.device.type == source.device.type == mask.device.type == device.type
        assert mask.tolist() == [[True, True, True], [True, False, False]]
        assert torch.equal(target[1, 0], samples[1][0][0]) and target[1, 1:].isnan().all()

    @pytest.mark.parametrize(
        ("samples", "error", "match"),
        [
            ([], ValueError, "samples must be a non-empty list"),
            ((), ValueError, "samples must be a non-empty list"),
            (torch.zeros(2, 3, 2), ValueError, "samples must be a non-empty list"),
            (["ab"], TypeError, r"samples\[0\]\[0\] must be a tensor"),
            ([torch.zeros(3, 2)], ValueError, r"samples\[0\] must be a tuple of tensors"),
            ([()], ValueError, r"samples\[0\] must be a tuple of tensors"),
            ([(torch.zeros(3, 2),), (torch.zeros(3, 2), torch.zeros(3, 2))], ValueError, r"samples\[1\] has 2"),
            ([(torch.zeros(3, 2), [1.0, 2.0, 3.0])], TypeError, r"samples\[0\]\[1\] must be a tensor"),
            ([(torch.zeros(3, 2), torch.tensor(1.0))], TypeError, r"samples\[0\]\[1\] must be a tensor"),
            ([(torch.zeros(3, 2), torch.zeros(4))], ValueError, r"samples\[0\] holds 3 and 4 entries"),
            ([(torch.zeros(3, 2),), (torch.zeros(2, 3),)], ValueError, r"samples\[1\]\[0\] is \(2, 3\)"),
            ([(torch.zeros(3, 2),), (torch.zeros(2, 2, dtype=torch.float64),)], ValueError, r"samples\[1\]\[0\]"),
        ],
    )
    def test_exception(self, samples: object, error: type[Exception], match: str) -> None:
        with pytest.raises(error, match=match):
            pad_correspondences(samples)  # type: ignore[arg-type]

    @pytest.mark.parametrize("counts", [[0], [5], [0, 0], [2, 0, 7], [1, 1, 1, 1], [64, 3]])
    def test_cardinality(self, counts: list[int], device: torch.device) -> None:
        samples = [
            (t, s, torch.zeros(len(t), 3, 3, device=device), torch.zeros(len(t), dtype=torch.int32, device=device))
            for t, s in _samples(counts, device, torch.float32)
        ]
        *padded, mask = pad_correspondences(samples)
        longest = max(counts)
        assert [tuple(p.shape) for p in padded] == [
            (len(counts), longest, 2),
            (len(counts), longest, 2),
            (len(counts), longest, 3, 3),
            (len(counts), longest),
        ]
        assert padded[3].dtype == torch.int32
        assert mask.shape == (len(counts), longest) and mask.sum(1).tolist() == counts
        # samples without correspondences: all-false rows, all-padding entries
        for b, m in enumerate(counts):
            if m == 0:
                assert not mask[b].any() and padded[0][b].isnan().all()

    @pytest.mark.parametrize("padding_value", [math.nan, 0.0, -1.5])
    def test_feature_against_pad_sequence(self, padding_value: float, device: torch.device, dtype: torch.dtype) -> None:
        counts = [4, 0, 9, 1]
        gen = torch.Generator().manual_seed(1)
        samples = [
            (
                *pair,
                torch.rand(m, generator=gen).to(device, dtype),  # e.g. depths
                torch.randint(0, 20, (m,), generator=gen).to(device),  # integer ids: padded with 0
                (torch.rand(m, generator=gen) > 0.5).to(device),  # flags: padded with False
            )
            for m, pair in zip(counts, _samples(counts, device, dtype, seed=2))
        ]
        *padded, mask = pad_correspondences(samples, padding_value=padding_value)
        assert len(padded) == 5
        for position, tensor in enumerate(padded):
            column = [sample[position] for sample in samples]
            fill = padding_value if column[0].is_floating_point() else 0
            expected = pad_sequence(column, batch_first=True, padding_value=fill)
            _assert_equal_with_nan(tensor, expected.to(column[0].dtype))
        lengths = torch.tensor(counts, device=device)
        assert torch.equal(mask, torch.arange(max(counts), device=device)[None] < lengths[:, None])

    def test_feature_real_frames_round_trip(self, frames: dict) -> None:
        # The bundled KITTI correspondences (two counts): each sample comes back from its row and mask unchanged.
        samples = [(frame.target_xy[0], frame.source_xy[0]) for frame in frames.values()]
        target, source, mask = pad_correspondences(samples)
        assert len({len(t) for t, _ in samples}) == len(samples)  # the frames really have different counts
        for b, (t, s) in enumerate(samples):
            assert torch.equal(target[b][mask[b]], t) and torch.equal(source[b][mask[b]], s)
            assert target[b][~mask[b]].isnan().all() and source[b][~mask[b]].isnan().all()

    def test_gradcheck(self) -> None:
        gen = torch.Generator().manual_seed(3)
        leaves = [torch.rand(m, 2, generator=gen, dtype=torch.float64, requires_grad=True) for m in (3, 1, 2)]

        def padded(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            target, source, _ = pad_correspondences([(a, 2 * a), (b, b.flip(-1)), (c, c**2)], padding_value=0.0)
            return target, source

        assert torch.autograd.gradcheck(padded, leaves)

        def real_entries(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
            target, mask = pad_correspondences([(a,), (b,), (c,)])  # NaN padding: its entries stay out
            return target[mask]

        assert torch.autograd.gradcheck(real_entries, leaves)

    def test_dynamo(self, device: torch.device) -> None:
        torch._dynamo.reset()
        compiled = torch.compile(pad_correspondences, fullgraph=True, backend="aot_eager")
        samples = _samples([5, 2, 0], device, torch.float32, seed=4)
        for got, expected in zip(compiled(samples), pad_correspondences(samples)):
            _assert_equal_with_nan(got, expected)
