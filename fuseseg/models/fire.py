"""SqueezeNet's Fire module and SqueezeSeg's FireDeconv (``docs/paper.md``, section "SqueezeSeg (range branch)").

A Fire module squeezes its input with a 1x1 convolution and expands it with parallel 1x1 and 3x3 convolutions
whose outputs are concatenated (1x1 first, as in the SqueezeSeg release). FireDeconv puts a transposed convolution
between squeeze and expand that doubles the width only (kernel 1x4, stride (1, 2)), initialised to bilinear
upsampling. Every convolution is followed by a ReLU.

The squeeze and the expand are separate methods so that a fusion network can compute the squeeze's
pre-activation itself (FuseSeg's "squeeze before warp", see :mod:`fuseseg.models.fuseseg`) and hand it to
:meth:`Fire.expand`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg.models.row_strips import conv_rows, input_rows

__all__ = ["Fire", "FireDeconv", "bilinear_upsampling_kernel"]


def _init_conv(conv: nn.Conv2d) -> None:
    # The release initialises the encoder from ImageNet SqueezeNet, which fuseseg does not ship; He
    # initialisation keeps the activations of this BN-free network at a stable scale from scratch instead.
    nn.init.kaiming_normal_(conv.weight, mode="fan_in", nonlinearity="relu")
    if conv.bias is not None:
        nn.init.zeros_(conv.bias)


class Fire(nn.Module):
    """Fire module: ``squeeze`` 1x1, then ``expand1x1`` and ``expand3x3`` concatenated.

    Args:
        in_channels: channels of the input.
        squeeze: channels of the 1x1 squeeze convolution.
        expand1x1: channels of the 1x1 expand convolution.
        expand3x3: channels of the 3x3 expand convolution (padding 1).

    Shape:
        - Input: ``(B, in_channels, H, W)``
        - Output: ``(B, expand1x1 + expand3x3, H, W)``

    Example:
        >>> fire = Fire(64, 16, 64, 64)
        >>> fire(torch.rand(1, 64, 64, 128)).shape
        torch.Size([1, 128, 64, 128])
    """

    def __init__(self, in_channels: int, squeeze: int, expand1x1: int, expand3x3: int) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = expand1x1 + expand3x3
        self.squeeze = nn.Conv2d(in_channels, squeeze, kernel_size=1)
        self.expand1x1 = nn.Conv2d(squeeze, expand1x1, kernel_size=1)
        self.expand3x3 = nn.Conv2d(squeeze, expand3x3, kernel_size=3, padding=1)
        for conv in (self.squeeze, self.expand1x1, self.expand3x3):
            _init_conv(conv)

    def expand(self, squeezed: Tensor) -> Tensor:
        """Apply the squeeze's ReLU and the two expand branches.

        Args:
            squeezed: the squeeze convolution's output before its ReLU, ``(B, squeeze, H, W)``.

        Returns:
            ``(B, expand1x1 + expand3x3, H, W)``.
        """
        s = F.relu(squeezed)
        return torch.cat([F.relu(self.expand1x1(s)), F.relu(self.expand3x3(s))], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.expand(self.squeeze(x))


def bilinear_upsampling_kernel(factor: int = 2, dtype: torch.dtype = torch.float32) -> Tensor:
    """The 1-D bilinear interpolation kernel of a transposed convolution upsampling by ``factor``.

    For ``factor = 2`` this is ``[0.25, 0.75, 0.75, 0.25]``: with padding ``factor // 2`` an input pixel ``i``
    contributes 0.75 to output pixels ``2i`` and ``2i + 1`` and 0.25 to ``2i - 1`` and ``2i + 2``, i.e. bilinear
    interpolation with pixel centres at ``+0.5`` (``align_corners=False``).

    Returns:
        ``(2 * factor,)``.
    """
    size = 2 * factor - factor % 2
    center = factor - 1 if size % 2 == 1 else factor - 0.5
    og = torch.arange(size, dtype=dtype)
    return 1 - torch.abs(og - center) / factor


class FireDeconv(nn.Module):
    """SqueezeSeg's FireDeconv: squeeze 1x1, width x2 transposed convolution, then a Fire expand.

    The transposed convolution (kernel 1x4, stride (1, 2), padding (0, 1)) maps each squeezed channel onto itself
    and starts as bilinear upsampling (docs/paper.md "SqueezeSeg (range branch)"); it is trainable.

    Args:
        in_channels: channels of the input.
        squeeze: channels of the squeeze convolution and of the upsampling.
        expand1x1: channels of the 1x1 expand convolution.
        expand3x3: channels of the 3x3 expand convolution.

    Shape:
        - Input: ``(B, in_channels, H, W)``
        - Output: ``(B, expand1x1 + expand3x3, H, 2 * W)``

    Example:
        >>> up = FireDeconv(512, 64, 128, 128)
        >>> up(torch.rand(1, 512, 64, 32)).shape
        torch.Size([1, 256, 64, 64])
    """

    def __init__(self, in_channels: int, squeeze: int, expand1x1: int, expand3x3: int) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = expand1x1 + expand3x3
        self.squeeze = nn.Conv2d(in_channels, squeeze, kernel_size=1)
        self.deconv = nn.ConvTranspose2d(squeeze, squeeze, kernel_size=(1, 4), stride=(1, 2), padding=(0, 1))
        self.expand1x1 = nn.Conv2d(squeeze, expand1x1, kernel_size=1)
        self.expand3x3 = nn.Conv2d(squeeze, expand3x3, kernel_size=3, padding=1)
        for conv in (self.squeeze, self.expand1x1, self.expand3x3):
            _init_conv(conv)
        self.reset_deconv()

    @torch.no_grad()
    def reset_deconv(self) -> None:
        """Set the transposed convolution to channel-wise bilinear upsampling (zero bias)."""
        kernel = bilinear_upsampling_kernel(2, dtype=self.deconv.weight.dtype)
        self.deconv.weight.zero_()
        channels = torch.arange(self.deconv.in_channels)
        # ConvTranspose2d weights are (in, out, kH, kW): channel c feeds only channel c.
        self.deconv.weight[channels, channels, 0, :] = kernel.to(self.deconv.weight.device)
        nn.init.zeros_(self.deconv.bias)

    def forward(self, x: Tensor) -> Tensor:
        s = F.relu(self.deconv(F.relu(self.squeeze(x))))
        return torch.cat([F.relu(self.expand1x1(s)), F.relu(self.expand3x3(s))], dim=1)

    def input_rows(self, start: int, stop: int, height: int) -> tuple[int, int, int, int]:
        """Input rows ``[lo, hi)`` and zero padding rows ``(top, bottom)`` that output rows ``[start, stop)`` read
        (:mod:`fuseseg.models.row_strips`): those of the 3x3 expansion, the other layers being row-wise."""
        return input_rows(self.expand3x3, start, stop, height)

    def forward_rows(self, x: Tensor, rows: tuple[int, int, int, int], start: int) -> Tensor:
        """The module's output rows ``[start, ...)`` from the strip ``x`` of input rows ``rows`` (see
        :meth:`input_rows`), through the parameters: the same values as those rows of :meth:`forward`."""
        s = F.relu(self.deconv(F.relu(self.squeeze(x))))
        e3 = F.relu(conv_rows(self.expand3x3, (self.expand3x3.weight, self.expand3x3.bias), s, rows[2:]))
        skip = start - rows[0]  # the 1x1 expansion reads only the output rows themselves
        e1 = F.relu(self.expand1x1(s[:, :, skip : skip + e3.shape[-2]]))
        return torch.cat([e1, e3], dim=1)
