"""MobileNetV2 (Sandler et al. 2018), FuseSeg's RGB branch (``docs/paper.md``, "FuseSeg (RGB branch and fusion)").

Written here without a torchvision dependency but with torchvision's exact module tree, so that torchvision's
ImageNet checkpoints (``mobilenet_v2-b0353104.pth``, ``mobilenet_v2-7ebf99e0.pth``: plain state dicts with keys
``features.0.0.weight`` ... ``classifier.1.bias``) load with ``strict=True``, and a state dict saved here loads into
torchvision. ``features`` holds 19 layers::

    0      Conv-BN-ReLU6 3x3 /2, 32          (stride 2)
    1      InvertedResidual t=1, 16
    2-3    InvertedResidual t=6, 24 (/2)     (stride 4)
    4-6    InvertedResidual t=6, 32 (/2)     (stride 8)   <- features[6], FuseSeg's "7th layer"
    7-10   InvertedResidual t=6, 64 (/2)     (stride 16)
    11-13  InvertedResidual t=6, 96          (stride 16)  <- features[13], the "14th layer"
    14-16  InvertedResidual t=6, 160 (/2)    (stride 32)
    17     InvertedResidual t=6, 320
    18     Conv-BN-ReLU6 1x1, 1280           (stride 32)  <- features[18], the "19th layer"

FuseSeg uses the outputs of layers 7, 14 and 19 ("the last layer before each stride change, and the last layer"):
``features[6]``, ``features[13]`` and ``features[18]``. A 375 x 1242 KITTI image gives 32 x 47 x 156,
96 x 24 x 78 and 1280 x 12 x 39 (each stride-2 layer maps a size n to ceil(n / 2)).

Convention:
    The input is RGB in [0, 1]; the ImageNet normalisation (mean 0.485, 0.456, 0.406, std 0.229, 0.224, 0.225)
    happens inside, in non-persistent buffers so that the state dict stays torchvision's.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable, Mapping, Sequence
from os import PathLike
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg.models.row_strips import conv_rows, hooked, input_rows, output_height, strips_apply

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "LAYER_CHANNELS",
    "ROW_STRIPS",
    "Conv2dNormActivation",
    "InvertedResidual",
    "MobileNetV2",
    "RandomInitWarning",
    "WeightsMismatchError",
    "conv_bn",
    "fold_conv_bn",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# (expansion t, output channels c, repeats n, first stride s) of torchvision's inverted_residual_setting.
_SETTING = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1))
# Indices of the five layers with stride 2 in torchvision's tree.
_STRIDED_LAYERS = (0, 2, 4, 7, 14)

#: ``(first, stop, rows)``: ``features[first:stop]`` run ``rows`` output rows at a time in eval mode on the CPU (see
#: :class:`MobileNetV2`). The first layers' maps are the widest (96 x 188 x 621 floats inside ``features[2]`` on a
#: KITTI image, 45 MB): written whole and read back they cost ~5x their arithmetic at batch 1 on one thread;
#: the rows per strip were measured best on KITTI-sized images (``benchmarks/test_bench_rgb_crop.py``).
ROW_STRIPS: tuple[tuple[int, int, int], ...] = ((0, 4, 16), (4, 7, 8))

#: Output channels of every ``features[i]``.
LAYER_CHANNELS: tuple[int, ...] = (32, *(c for _, c, n, _ in _SETTING for _ in range(n)), 1280)


class RandomInitWarning(UserWarning):
    """A MobileNetV2 was built without ImageNet weights (random initialisation, as torchvision's)."""


class WeightsMismatchError(ValueError):
    """A weights file does not hold a torchvision ``mobilenet_v2`` state dict."""


def _batch_statistics(bn: nn.BatchNorm2d) -> bool:
    """Whether ``bn`` normalises by the batch's statistics (training, or no running statistics): it cannot fold."""
    return bn.training or bn.running_mean is None or bn.running_var is None


def fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[Tensor, Tensor] | None:
    """``(weight, bias)`` of the one convolution that computes ``bn(conv(x))``, or ``None`` where ``bn`` normalises
    by the batch (training, or ``track_running_stats=False``).

    In eval mode BatchNorm is an affine map per channel, so it folds into the convolution before it:
    ``w' = w * gamma / sqrt(var + eps)``, ``b' = beta + (b - mean) * gamma / sqrt(var + eps)``, in float32 whatever
    the parameters' dtype (a half-precision model's BatchNorm also normalises in float32). A few small elementwise
    ops on the parameters, differentiable; nothing is cached that a weight update or ``load_state_dict`` could
    leave stale.
    """
    if _batch_statistics(bn):
        return None
    scale = torch.rsqrt(bn.running_var.float() + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight.float()
    mean = bn.running_mean.float()
    shift = -mean * scale if conv.bias is None else (conv.bias.float() - mean) * scale
    if bn.bias is not None:
        shift = shift + bn.bias.float()
    weight = (conv.weight.float() * scale.view(-1, 1, 1, 1)).to(conv.weight.dtype)
    return weight, shift.to(weight.dtype)


def fold_conv_bns(pairs: Sequence[tuple[nn.Conv2d, nn.BatchNorm2d]]) -> list[tuple[Tensor, Tensor]] | None:
    """:func:`fold_conv_bn` of every pair, or ``None`` if any BatchNorm normalises by the batch.

    Without gradients (inference) the float32 folds run as a handful of multi-tensor ``torch._foreach_*`` ops, the
    same arithmetic in the same order: one at a time they are ~400 tiny ops for MobileNetV2's 52 pairs, whose call
    overhead alone costs ~5 % of the branch at batch 1 on the CPU.
    """
    if any(_batch_statistics(bn) for _, bn in pairs):
        return None
    convs, bns = [c for c, _ in pairs], [b for _, b in pairs]
    fast = (
        not torch.is_grad_enabled()
        and not (torch.compiler.is_compiling() or torch.jit.is_tracing())
        and all(c.bias is None and c.weight.dtype == torch.float32 for c in convs)
        and all(b.weight is not None and b.bias is not None and b.weight.dtype == torch.float32 for b in bns)
        and all(b.running_var.dtype == torch.float32 and b.running_mean.dtype == torch.float32 for b in bns)  # type: ignore[union-attr]
    )
    if not fast:
        return [fold_conv_bn(conv, bn) for conv, bn in pairs]  # type: ignore[misc]
    scale = torch._foreach_add([b.running_var for b in bns], [b.eps for b in bns])  # type: ignore[misc]
    torch._foreach_rsqrt_(scale)
    torch._foreach_mul_(scale, [b.weight for b in bns])  # type: ignore[misc]
    shift = torch._foreach_mul(torch._foreach_neg([b.running_mean for b in bns]), scale)  # type: ignore[misc]
    torch._foreach_add_(shift, [b.bias for b in bns])  # type: ignore[misc]
    weights = torch._foreach_mul([c.weight for c in convs], [v.view(-1, 1, 1, 1) for v in scale])
    return list(zip(weights, shift))


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: Tensor) -> Tensor:
    """``bn(conv(x))``; one convolution with the folded weights (:func:`fold_conv_bn`) where ``bn`` uses its running
    statistics: on the CPU at batch 1 the separate BatchNorm pass over the NHWC map costs about as much as the
    convolutions. The same function up to float rounding; in training, and while a forward hook watches either
    module, it is ``bn(conv(x))``.
    """
    folded = None if hooked(conv, bn) else fold_conv_bn(conv, bn)
    if folded is None:
        return bn(conv(x))
    return F.conv2d(x, folded[0], folded[1], conv.stride, conv.padding, conv.dilation, conv.groups)


class Conv2dNormActivation(nn.Sequential):
    """Conv (no bias) - BatchNorm - ReLU6, torchvision's ``Conv2dNormActivation`` (children ``0``, ``1``, ``2``).

    In eval mode the convolution and the BatchNorm run as one convolution (:func:`conv_bn`).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int | tuple[int, int] = 1,
        groups: int = 1,
    ) -> None:
        padding = (kernel_size - 1) // 2
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding, groups=groups, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU6(inplace=True),
        )
        self.out_channels = out_channels

    def forward(self, x: Tensor, folded: list[tuple[Tensor, Tensor]] | None = None) -> Tensor:
        """``x`` through the layer; ``folded``: its :meth:`conv_bn_pairs` folded beforehand (:func:`fold_conv_bns`)."""
        if folded is None:
            return self[2](conv_bn(self[0], self[1], x))
        conv = self[0]
        return self[2](F.conv2d(x, *folded[0], conv.stride, conv.padding, conv.dilation, conv.groups))

    def conv_bn_pairs(self) -> list[tuple[nn.Conv2d, nn.BatchNorm2d]]:
        """The convolution and its BatchNorm."""
        return [(self[0], self[1])]

    def input_rows(self, start: int, stop: int, height: int) -> tuple[int, int, int, int]:
        """Input rows ``[lo, hi)`` and zero padding rows ``(top, bottom)`` that output rows ``[start, stop)`` read."""
        return input_rows(self[0], start, stop, height)

    def output_height(self, height: int) -> int:
        """Output rows for an input ``height`` rows high."""
        return output_height(self[0], height)

    def forward_rows(
        self, x: Tensor, rows: tuple[int, int, int, int], start: int, folded: list[tuple[Tensor, Tensor]]
    ) -> Tensor:
        """The layer's output rows ``[start, ...)`` from the strip ``x`` of input rows ``rows`` (see
        :meth:`input_rows`); ``folded``: its :meth:`conv_bn_pairs` folded (:func:`fold_conv_bns`)."""
        return F.relu6(conv_rows(self[0], folded[0], x, rows[2:]), inplace=True)


class InvertedResidual(nn.Module):
    """torchvision's ``InvertedResidual``: 1x1 expand (if t != 1), 3x3 depthwise, linear 1x1 projection.

    The residual connection is used where the stride is 1 and the channel count stays.
    """

    def __init__(self, inp: int, oup: int, stride: int | tuple[int, int], expand_ratio: int) -> None:
        super().__init__()
        hidden = round(inp * expand_ratio)  # torchvision: int(round(inp * expand_ratio))
        strides = (stride, stride) if isinstance(stride, int) else tuple(stride)
        self.stride = strides
        self.use_res_connect = strides == (1, 1) and inp == oup
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(Conv2dNormActivation(inp, hidden, kernel_size=1))
        layers += [
            Conv2dNormActivation(hidden, hidden, stride=strides, groups=hidden),
            nn.Conv2d(hidden, oup, 1, 1, 0, bias=False),
            nn.BatchNorm2d(oup),
        ]
        self.conv = nn.Sequential(*layers)
        self.out_channels = oup

    def forward(self, x: Tensor, folded: list[tuple[Tensor, Tensor]] | None = None) -> Tensor:
        """``x`` through the block; ``folded``: its :meth:`conv_bn_pairs` folded beforehand (:func:`fold_conv_bns`)."""
        *blocks, project, bn = self.conv  # the Conv2dNormActivation blocks, then the linear projection and its BN
        y = x
        for j, block in enumerate(blocks):
            y = block(y, None if folded is None else folded[j : j + 1])
        if folded is None:
            y = conv_bn(project, bn, y)
            return x + y if self.use_res_connect else y
        y = F.conv2d(y, *folded[-1])  # a fresh map that nothing else holds: the residual adds in place
        return y.add_(x) if self.use_res_connect else y

    def conv_bn_pairs(self) -> list[tuple[nn.Conv2d, nn.BatchNorm2d]]:
        """Each convolution and its BatchNorm: the expansion (if any), the depthwise one, the projection."""
        *blocks, project, bn = self.conv
        return [(block[0], block[1]) for block in blocks] + [(project, bn)]

    def input_rows(self, start: int, stop: int, height: int) -> tuple[int, int, int, int]:
        """Input rows ``[lo, hi)`` and zero padding rows ``(top, bottom)`` that output rows ``[start, stop)`` read
        (those of the depthwise convolution; the 1x1 convolutions and the residual read no other rows)."""
        return input_rows(self.conv[-3][0], start, stop, height)

    def output_height(self, height: int) -> int:
        """Output rows for an input ``height`` rows high."""
        return output_height(self.conv[-3][0], height)

    def forward_rows(
        self, x: Tensor, rows: tuple[int, int, int, int], start: int, folded: list[tuple[Tensor, Tensor]]
    ) -> Tensor:
        """The block's output rows ``[start, ...)`` from the strip ``x`` of input rows ``rows`` (see
        :meth:`input_rows`); ``folded``: its :meth:`conv_bn_pairs` folded (:func:`fold_conv_bns`). The zero
        padding rows are those of the depthwise convolution's input, the expanded map: the expansion runs on the
        strip's real rows only."""
        blocks = self.conv[:-2]
        y = x
        if len(blocks) == 2:  # the 1x1 expansion: row-wise, no padding
            y = F.relu6(F.conv2d(y, *folded[0]), inplace=True)
        y = F.relu6(conv_rows(blocks[-1][0], folded[-2], y, rows[2:]), inplace=True)
        y = F.conv2d(y, *folded[-1])
        if self.use_res_connect:  # stride 1: output row r is input row r
            skip = start - rows[0]
            y = y.add_(x[:, :, skip : skip + y.shape[-2]])
        return y


class MobileNetV2(nn.Module):
    """MobileNetV2 returning intermediate feature maps, with torchvision's state dict layout.

    Args:
        weights: path to a torchvision ``mobilenet_v2`` state dict (ImageNet checkpoint or one saved from this
            class). ``None`` initialises randomly exactly as torchvision does and warns (:class:`RandomInitWarning`);
            nothing is ever downloaded.
        return_layers: indices ``i`` of the ``features[i]`` outputs to return (FuseSeg: 6, 13, 18).
        include_classifier: keep torchvision's ``classifier`` (dropout 0.2, linear 1280 -> ``num_classes``) so that
            the state dict is torchvision's in full. FuseSeg drops it: its 1.28 M parameters are unused there
            (the classifier keys of a weights file are then ignored).
        num_classes: outputs of the classifier (ImageNet: 1000).
        strides: stride of each of the five stride-2 layers (``features[0, 2, 4, 7, 14]``), as ints or
            ``(height, width)`` pairs. Strides change no parameter: FuseSeg R-RGB uses ``(1, 2)``-style strides.

    Row strips: in eval mode on the CPU, the layers of each :data:`ROW_STRIPS` entry (attribute ``row_strips``;
    ``()`` runs every layer on the whole map) run a strip of output rows at a time, each strip on the input rows it
    reads, so that the 6x expanded maps of the first blocks are never materialised whole (standard for inverted
    residuals: the expansion, the depthwise convolution and the projection of one strip stay in cache; on the
    machine measured most of the gain is the page faults that whole maps cost, see :mod:`fuseseg.models.row_strips`).
    Only the halo rows of each strip's receptive field are computed twice. The result is the same function, and in
    practice the same floats (every output pixel is the same sum); gradients flow through it as usual. The layers
    of a strip chain run through their parameters, not as modules: a forward hook on any of them (or a global one)
    turns the strips off for the call, so that the hook sees the whole-map layers.

    Shape:
        - Input: ``(B, 3, H, W)`` RGB in [0, 1], ``H, W >= 32`` with the default strides
        - Output: list of ``(B, LAYER_CHANNELS[i], H_i, W_i)``, one per ``return_layers`` entry

    Example:
        >>> import warnings
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore")
        ...     net = MobileNetV2().eval()
        >>> [tuple(f.shape) for f in net(torch.rand(1, 3, 64, 96))]
        [(1, 32, 8, 12), (1, 96, 4, 6), (1, 1280, 2, 3)]
    """

    def __init__(
        self,
        *,
        weights: str | PathLike[str] | None = None,
        return_layers: Sequence[int] = (6, 13, 18),
        include_classifier: bool = True,
        num_classes: int = 1000,
        strides: Sequence[int | tuple[int, int]] = (2, 2, 2, 2, 2),
    ) -> None:
        super().__init__()
        layers_idx = tuple(int(i) for i in return_layers)
        if not layers_idx or any(not 0 <= i < len(LAYER_CHANNELS) for i in layers_idx):
            raise ValueError(
                f"return_layers must be indices in 0..{len(LAYER_CHANNELS) - 1}. Got {tuple(return_layers)}"
            )
        if len(strides) != len(_STRIDED_LAYERS):
            raise ValueError(f"strides needs one entry per stride-2 layer {_STRIDED_LAYERS}. Got {tuple(strides)}")
        self.return_layers = layers_idx
        self.row_strips = ROW_STRIPS
        self.strides = tuple((s, s) if isinstance(s, int) else tuple(s) for s in strides)
        stride_of = dict(zip(_STRIDED_LAYERS, self.strides))
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        features: list[nn.Module] = [Conv2dNormActivation(3, 32, stride=stride_of[0])]
        inp = 32
        for t, c, n, _ in _SETTING:
            for _ in range(n):
                features.append(InvertedResidual(inp, c, stride_of.get(len(features), (1, 1)), expand_ratio=t))
                inp = c
        features.append(Conv2dNormActivation(inp, 1280, kernel_size=1))
        self.features = nn.Sequential(*features)
        self.classifier = nn.Sequential(nn.Dropout(p=0.2), nn.Linear(1280, num_classes)) if include_classifier else None
        self.reset_parameters()
        if weights is None:
            warnings.warn(
                "MobileNetV2 is randomly initialised (no weights given); pass weights=<path to torchvision's "
                "mobilenet_v2 ImageNet state dict> for the pretrained RGB branch FuseSeg uses",
                RandomInitWarning,
                stacklevel=2,
            )
        else:
            self.load_weights(weights)

    @property
    def out_channels(self) -> tuple[int, ...]:
        """Channels of each returned feature map."""
        return tuple(LAYER_CHANNELS[i] for i in self.return_layers)

    @property
    def total_stride(self) -> tuple[int, int]:
        """``(height, width)`` stride of ``features[18]``: the smallest image size that keeps every stride real."""
        sh = sw = 1
        for h, w in self.strides:
            sh, sw = sh * h, sw * w
        return sh, sw

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """torchvision's initialisation: He (fan out) convolutions, unit BatchNorm, N(0, 0.01) linear."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0, 0.01)
                nn.init.zeros_(m.bias)

    def load_weights(self, path: str | PathLike[str]) -> None:
        """Load a torchvision-layout state dict from ``path`` (strictly; classifier keys ignored without one).

        Raises:
            FileNotFoundError: ``path`` does not exist.
            WeightsMismatchError: the file holds another architecture; the message names the missing,
                unexpected and mis-shaped keys.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"MobileNetV2 weights file not found: {path}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
            state = state["state_dict"]  # a training checkpoint that wraps the state dict
        if not isinstance(state, Mapping):
            raise WeightsMismatchError(f"{path} does not hold a state dict (got {type(state).__name__})")
        state = dict(state)
        if self.classifier is None:
            state = {k: v for k, v in state.items() if not k.startswith("classifier.")}
        self.check_state_dict(state, source=str(path))
        self.load_state_dict(state, strict=True)

    def check_state_dict(self, state: Mapping[str, Tensor], source: str = "state dict") -> None:
        """Raise :class:`WeightsMismatchError` naming every key that differs from this model's layout."""
        own = self.state_dict()
        missing = [k for k in own if k not in state]
        unexpected = [k for k in state if k not in own]
        shapes = [
            f"{k}: {tuple(state[k].shape)} (expected {tuple(own[k].shape)})"
            for k in own
            if k in state and tuple(state[k].shape) != tuple(own[k].shape)
        ]
        if missing or unexpected or shapes:

            def head(keys: list[str]) -> str:
                return ", ".join(keys[:8]) + (f", ... ({len(keys)} in all)" if len(keys) > 8 else "")

            parts = []
            if missing:
                parts.append(f"missing keys: {head(missing)}")
            if unexpected:
                parts.append(f"unexpected keys: {head(unexpected)}")
            if shapes:
                parts.append(f"shape mismatches: {head(shapes)}")
            raise WeightsMismatchError(
                f"{source} is not a torchvision mobilenet_v2 state dict (expected {len(own)} entries such as "
                f"features.0.0.weight (32, 3, 3, 3)): " + "; ".join(parts)
            )

    def normalize(self, image: Tensor) -> Tensor:
        """``(B, 3, H, W)`` RGB in [0, 1] -> ImageNet-normalised."""
        return (image - self.image_mean.to(image.dtype)) / self.image_std.to(image.dtype)

    def check_image(self, image: Tensor, name: str = "image") -> None:
        """Raise if ``image`` is not ``(B, 3, H, W)`` floating point, at least one total stride in size."""
        if not isinstance(image, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(image).__name__}")
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"Invalid shape for {name}, expected Bx3xHxW (RGB). Got {tuple(image.shape)}")
        if not image.is_floating_point():
            raise TypeError(f"{name} must be a floating point tensor in [0, 1], got dtype {image.dtype}")
        sh, sw = self.total_stride
        if image.shape[-2] < sh or image.shape[-1] < sw:
            raise ValueError(
                f"{name} is too small for MobileNetV2's strides: expected height >= {sh} and width >= {sw} "
                f"(the total stride). Got {tuple(image.shape[-2:])}"
            )

    def forward(self, image: Tensor) -> list[Tensor]:
        """Feature maps of ``features[i]`` for ``i`` in ``return_layers``.

        Args:
            image: ``(B, 3, H, W)`` RGB in [0, 1].

        Returns:
            ``[(B, LAYER_CHANNELS[i], H_i, W_i), ...]`` in the order of ``return_layers``.
        """
        self.check_image(image)
        wanted = set(self.return_layers)
        last = max(wanted)  # later layers would be computed for nothing
        layers = self.features[: last + 1]
        # Eval mode: every Conv-BN pair as one convolution, folded once per call (None: BatchNorm in training, or
        # a forward hook that must see the layers run as modules).
        pairs = [layer.conv_bn_pairs() for layer in layers]
        flat = None if hooked(layers) else fold_conv_bns([p for group in pairs for p in group])
        folded: list[list[tuple[Tensor, Tensor]] | None] = [None] * len(layers)
        if flat is not None:
            ends = [0, *itertools.accumulate(len(group) for group in pairs)]
            folded = [flat[a:b] for a, b in itertools.pairwise(ends)]
        # Strips run on the folded weights (so: eval mode, no hook on the layers), on the CPU and outside a compiled
        # or exported graph (strips_apply), where the wide maps staying in cache pays.
        use_strips = flat is not None and bool(self.row_strips) and strips_apply(image)
        strips = {first: (stop, rows) for first, stop, rows in self.row_strips} if use_strips else {}
        found: dict[int, Tensor] = {}
        x, i = image, 0
        while i <= last:
            stop, rows = strips.get(i, (i + 1, 0))
            prepare = self._prepare if i == 0 else None  # strips of the first layer normalise their own rows
            if rows and stop - 1 <= last and not wanted.intersection(range(i, stop - 1)):
                x = self._forward_strips(layers[i:stop], folded[i:stop], x, rows, prepare)  # type: ignore[arg-type]
            else:
                stop = i + 1
                x = layers[i](x if prepare is None else prepare(x), folded[i])
            if stop - 1 in wanted:
                found[stop - 1] = x
            i = stop
        return [found[i] for i in self.return_layers]

    def _prepare(self, image: Tensor) -> Tensor:
        # NHWC lets oneDNN pick its faster depthwise kernels (docs/models.md, "Latency"); same values.
        return self.normalize(image).contiguous(memory_format=torch.channels_last)

    @staticmethod
    def _forward_strips(
        layers: nn.Sequential,
        folded: list[list[tuple[Tensor, Tensor]]],
        x: Tensor,
        rows: int,
        prepare: Callable[[Tensor], Tensor] | None = None,
    ) -> Tensor:
        """``layers(prepare(x))``, computed ``rows`` output rows at a time: each strip runs the layers on the input
        rows it reads (its receptive field, padding rows only at the map's border), so no map wider than a strip
        is materialised. The same values as ``layers(prepare(x))`` (every output pixel is the same sum of the same
        terms). ``folded``: each layer's folded weights; ``prepare``: a row-wise map applied to each strip's input
        rows (the image's normalisation)."""
        heights = [int(x.shape[-2])]
        for layer in layers:
            heights.append(layer.output_height(heights[-1]))
        strips = []
        for start in range(0, heights[-1], rows):
            # The rows each layer's strip reads, from the last layer back to the input.
            plan, span = [], (start, min(start + rows, heights[-1]))
            for layer, height in zip(reversed(layers), reversed(heights[:-1])):
                needed = layer.input_rows(*span, height)
                plan.append((needed, span[0]))
                span = needed[:2]
            y = x[:, :, span[0] : span[1]]
            if prepare is not None:
                y = prepare(y)
            for layer, weights, (needed, first) in zip(layers, folded, reversed(plan)):
                y = layer.forward_rows(y, needed, first, weights)
            strips.append(y)
        return torch.cat(strips, dim=2) if len(strips) > 1 else strips[0]

    def classify(self, image: Tensor) -> Tensor:
        """torchvision's ``forward``: ImageNet logits ``(B, num_classes)`` (needs ``include_classifier``)."""
        if self.classifier is None:
            raise RuntimeError("This MobileNetV2 was built with include_classifier=False")
        self.check_image(image)
        x = self.features(self._prepare(image))
        x = torch.flatten(nn.functional.adaptive_avg_pool2d(x, (1, 1)), 1)
        return self.classifier(x)
