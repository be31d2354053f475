"""Row strips: a network's widest maps computed a band of rows at a time, so that they never exist whole.

On the CPU at batch 1 the widest maps of a network (MobileNetV2's expanded first blocks, SqueezeSeg's
full-resolution decoder tail) cost more in memory traffic than in arithmetic: written whole and read back, they
leave the caches. Computing the output a strip of rows at a time, each strip from the input rows it reads (its
receptive field), keeps each layer's strip in cache; only the halo rows are computed twice. A convolution on a
strip takes the zero padding rows of the map's border explicitly (:func:`conv_rows`), the strip's other rows
being real neighbours, so every output pixel is the same sum of the same terms as on the whole map.

Measured on a 2-vCPU AMD EPYC (512 KiB L2 per core, 32 MiB L3), what strips save there is the allocator's cost
more than the caches': a whole map of tens of MB is, under glibc's default ``malloc``, a fresh mapping that every
forward pass faults in page by page, where a strip's few MB are reused from the heap. With freed memory kept in
the process (:func:`fuseseg.engine.allocator.retain_freed_memory`, which the command line applies) whole maps and
strips ran alike: MobileNetV2 on a KITTI crop 113 against 113 ms (117 against 143 without it), SqueezeSeg 132
against 134 ms (148 against 176). The strips stay for the processes that keep glibc's defaults: a user's script.

Example:
    >>> conv = torch.nn.Conv2d(2, 3, 3, padding=1)
    >>> x = torch.rand(1, 2, 10, 7)
    >>> lo, hi, top, bottom = input_rows(conv, 0, 4, 10)  # output rows 0-3 read input rows 0-4, one zero row on top
    >>> (lo, hi, top, bottom)
    (0, 5, 1, 0)
    >>> strip = conv_rows(conv, (conv.weight, conv.bias), x[:, :, lo:hi], (top, bottom))
    >>> torch.allclose(strip, conv(x)[:, :, 0:4], atol=1e-6)
    True
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["conv_rows", "hooked", "input_rows", "output_height", "strips_apply"]


def input_rows(conv: nn.Conv2d | nn.MaxPool2d, start: int, stop: int, height: int) -> tuple[int, int, int, int]:
    """Input rows ``[lo, hi)`` that output rows ``[start, stop)`` of ``conv`` read on an input ``height`` rows
    high, and the zero padding rows ``(top, bottom)`` they also read."""
    k, s, p, d = (_pair(getattr(conv, name))[0] for name in ("kernel_size", "stride", "padding", "dilation"))
    first, end = start * s - p, (stop - 1) * s - p + d * (k - 1) + 1
    lo, hi = max(0, first), min(height, end)
    return lo, hi, lo - first, end - hi


def output_height(conv: nn.Conv2d, height: int) -> int:
    """Output rows of ``conv`` on an input ``height`` rows high."""
    k, s, p, d = conv.kernel_size[0], conv.stride[0], conv.padding[0], conv.dilation[0]
    return (height + 2 * p - d * (k - 1) - 1) // s + 1


def conv_rows(conv: nn.Conv2d, weights: tuple[Tensor, Tensor | None], x: Tensor, pad: tuple[int, int]) -> Tensor:
    """``conv`` with ``weights = (weight, bias)`` on a strip ``x`` of input rows, its row padding ``pad`` given
    explicitly (zero rows at the map's border only, see :func:`input_rows`).

    A strip at one border lets the convolution pad both ends itself (no padded copy of the strip) and drops the
    output rows that the padding added at the other end; that lines up unless the stride skips the padding row
    (a bottom strip of a stride-2 layer: padded explicitly).
    """
    top, bottom = pad
    p, s = conv.padding[0], conv.stride[0]
    rows = (x.shape[-2] + top + bottom - conv.dilation[0] * (conv.kernel_size[0] - 1) - 1) // s + 1
    first = None
    if (top, bottom) == (0, 0):
        padding = (0, conv.padding[1])
    elif top == p and bottom <= p:
        padding, first = conv.padding, 0
    elif top == 0 and bottom == p and p % s == 0:
        padding, first = conv.padding, p // s
    else:
        x, padding = F.pad(x, (0, 0, top, bottom)), (0, conv.padding[1])
    y = F.conv2d(x, weights[0], weights[1], conv.stride, padding, conv.dilation, conv.groups)
    return y if first is None or y.shape[-2] == rows else y[:, :, first : first + rows]


def strips_apply(x: Tensor, *modules: nn.Module) -> bool:
    """Whether strips pay for ``x``: on the CPU, outside a compiled or exported graph (which gets the whole-map
    layers: the same function, without a Python loop), and while no forward hook watches ``modules`` (strips run
    their layers through the parameters, so a hook would see no call: a hooked call takes the whole-map layers)."""
    compiling = torch.compiler.is_compiling() or torch.jit.is_tracing()
    return x.device.type == "cpu" and not compiling and not hooked(*modules)


def hooked(*modules: nn.Module) -> bool:
    """Whether a forward hook (or pre-hook) watches any of ``modules`` or their submodules, or a global one is set:
    code that runs layers through their parameters (strips, folded BatchNorm) then runs them as modules."""
    # torch keeps hooks in these private dicts (stable since torch 1.x); reading them costs microseconds a call.
    if nn.modules.module._global_forward_hooks or nn.modules.module._global_forward_pre_hooks:
        return True
    return any(m._forward_hooks or m._forward_pre_hooks for root in modules for m in root.modules())


def _pair(value: int | tuple[int, ...]) -> tuple[int, ...]:
    return (value, value) if isinstance(value, int) else tuple(value)
