"""Batching correspondences of different counts: pad to the longest and say which entries are real."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["pad_correspondences"]


def pad_correspondences(samples: Sequence[Sequence[Tensor]], padding_value: float = float("nan")) -> tuple[Tensor, ...]:
    r"""Stack per-sample correspondences of different counts into padded batches and their mask.

    Every fitting function of :mod:`fuseseg_geo` takes ``(B, M, ...)`` tensors and a ``(B, M)`` mask; this builds
    them from a list of samples. The padding is NaN by default, so that padded entries used without their mask fail
    the library's finiteness checks instead of entering a fit silently as correspondences at the origin.

    Args:
        samples: one tuple per sample, e.g. ``(target_xy (M_b, 2), source_xy (M_b, 2))``, optionally with more
            per-correspondence tensors (``depth (M_b,)``, ...). Within a sample all share ``M_b``; across samples
            the trailing shapes, dtypes and devices of each position must agree.
        padding_value: the value of padded floating entries (integer tensors are padded with 0, bool with False).

    Returns:
        ``(target_xy (B, M, 2), source_xy (B, M, 2), ..., mask (B, M))`` with ``M = max M_b``: the padded tensors
        in the order of each sample's tuple, then the bool mask, true for real entries. An empty list is an error
        (no batch size); samples without correspondences give all-false mask rows.

    Example:
        >>> a = (torch.rand(3, 2), torch.rand(3, 2))
        >>> b = (torch.rand(1, 2), torch.rand(1, 2))
        >>> target, source, mask = pad_correspondences([a, b])
        >>> target.shape, mask.tolist()
        (torch.Size([2, 3, 2]), [[True, True, True], [True, False, False]])
    """
    if isinstance(samples, Tensor) or not isinstance(samples, Sequence) or len(samples) == 0:
        raise ValueError("samples must be a non-empty list of per-sample tuples, e.g. [(target_xy, source_xy), ...]")
    width = None
    for index, sample in enumerate(samples):
        if isinstance(sample, Tensor) or not isinstance(sample, Sequence) or len(sample) == 0:
            raise ValueError(f"samples[{index}] must be a tuple of tensors, e.g. (target_xy, source_xy)")
        if width is None:
            width = len(sample)
        elif len(sample) != width:
            raise ValueError(f"samples[{index}] has {len(sample)} tensors, samples[0] has {width}")
        for position, tensor in enumerate(sample):
            if not isinstance(tensor, Tensor) or tensor.ndim == 0:
                raise TypeError(f"samples[{index}][{position}] must be a tensor of shape (M, ...), got {tensor!r}")
            if tensor.shape[0] != sample[0].shape[0]:
                raise ValueError(
                    f"samples[{index}] holds {sample[0].shape[0]} and {tensor.shape[0]} entries (positions 0 and "
                    f"{position}): the tensors of one sample must have the same length"
                )
    assert width is not None
    first = samples[0]
    counts = [int(sample[0].shape[0]) for sample in samples]
    longest = max(counts)
    out: list[Tensor] = []
    for position in range(width):
        like = first[position]
        for index, sample in enumerate(samples):
            tensor = sample[position]
            if tensor.shape[1:] != like.shape[1:] or tensor.dtype != like.dtype or tensor.device != like.device:
                raise ValueError(
                    f"samples[{index}][{position}] is {tuple(tensor.shape)} {tensor.dtype} on {tensor.device}, "
                    f"samples[0][{position}] is {tuple(like.shape)} {like.dtype} on {like.device}: trailing shapes, "
                    "dtypes and devices must agree"
                )
        fill = padding_value if like.is_floating_point() else (False if like.dtype == torch.bool else 0)
        padded = like.new_full((len(samples), longest, *like.shape[1:]), fill)
        for index, sample in enumerate(samples):
            padded[index, : counts[index]] = sample[position]
        out.append(padded)
    lengths = torch.tensor(counts, device=first[0].device)
    mask = torch.arange(longest, device=first[0].device)[None] < lengths[:, None]
    return (*out, mask)
