"""Validation of the model inputs shared by every variant of :mod:`fuseseg.models`.

A wrong batch fails here, at the model boundary, with a message that names the argument, what was expected and
what was given (kornia style), instead of deep inside a convolution. Only static properties (shape, dtype,
device) are checked, so the checks cost nothing and trace away under ``torch.export``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["ModelInputs", "check_inputs", "unpack_batch"]

# Names of the keyword tensors of the model contract, in the order of the forward signature.
INPUT_KEYS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")


@dataclass(frozen=True)
class ModelInputs:
    """The checked tensors of one forward call (``None`` where a variant does not need them)."""

    range_image: Tensor  # (B, C, H, W) raw x, y, z, range, intensity (+ nothing else)
    mask: Tensor  # (B, H, W) bool validity mask
    image: Tensor | None  # (B, 3, Hi, Wi) RGB in [0, 1]
    corr_range_xy: Tensor | None  # (B, M, 2) range-frame positions (col + 0.5, row + 0.5)
    corr_image_xy: Tensor | None  # (B, M, 2) image-frame positions (u + 0.5, v + 0.5)
    corr_mask: Tensor | None  # (B, M) bool


def unpack_batch(range_image: Tensor | Mapping[str, Tensor], *args: Tensor | None) -> tuple[Tensor | None, ...]:
    """Accept either a batch mapping (as the data loaders return) or the keyword tensors of the contract.

    Returns:
        The six inputs in the order of :data:`INPUT_KEYS` (missing entries are ``None``).
    """
    if isinstance(range_image, Mapping):
        if any(a is not None for a in args):
            raise TypeError("Pass either a batch mapping or tensors, not both")
        if "range_image" not in range_image:
            raise KeyError(f"The batch mapping has no 'range_image' entry; it holds {sorted(range_image)}")
        return tuple(range_image.get(k) for k in INPUT_KEYS)
    return (range_image, *args)


def _shape_error(name: str, expected: str, tensor: Tensor) -> ValueError:
    return ValueError(f"Invalid shape for {name}, expected {expected}. Got {tuple(tensor.shape)}")


def _check_tensor(value: object, name: str) -> Tensor:
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    return value


def _check_like(tensor: Tensor, name: str, ref: Tensor, batch: int, floating: bool) -> None:
    if tensor.shape[0] != batch:
        raise ValueError(f"{name} has batch size {tensor.shape[0]}, expected {batch} (the batch size of range_image)")
    if tensor.device != ref.device:
        raise ValueError(f"{name} is on {tensor.device}, expected {ref.device} (the device of range_image)")
    if floating and tensor.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {tensor.dtype}, expected {ref.dtype} (the dtype of range_image)")
    if not floating and tensor.dtype != torch.bool:
        raise TypeError(f"{name} must have dtype torch.bool, got {tensor.dtype}")


def check_inputs(
    range_image: Tensor,
    mask: Tensor | None,
    image: Tensor | None = None,
    corr_range_xy: Tensor | None = None,
    corr_image_xy: Tensor | None = None,
    corr_mask: Tensor | None = None,
    *,
    in_channels: int = 5,
    width_multiple: int = 16,
    needs_image: bool = False,
    needs_correspondences: bool = False,
    min_image_size: int = 1,
) -> ModelInputs:
    """Check the inputs of a model against the contract of :mod:`fuseseg.models`.

    Args:
        range_image: ``(B, in_channels, H, W)`` floating point.
        mask: ``(B, H, W)`` bool; ``None`` means every pixel is valid.
        image: ``(B, 3, Hi, Wi)`` of the same dtype; required when ``needs_image``.
        corr_range_xy: ``(B, M, 2)`` of the same dtype; required when ``needs_correspondences``.
        corr_image_xy: ``(B, M, 2)`` of the same dtype, the same ``M``.
        corr_mask: ``(B, M)`` bool; ``None`` means every correspondence is valid.
        in_channels: expected channel count of ``range_image``.
        width_multiple: the range image width must be a multiple of this (the encoder's total width stride).
        needs_image: whether ``image`` is required (otherwise it is ignored and returned as ``None``).
        needs_correspondences: whether the correspondences are required (otherwise ignored).
        min_image_size: the smallest image height and width the RGB branch accepts.

    Returns:
        The checked inputs; ``mask`` and ``corr_mask`` filled in when they were ``None``.
    """
    range_image = _check_tensor(range_image, "range_image")
    if range_image.ndim != 4 or range_image.shape[1] != in_channels:
        raise _shape_error("range_image", f"Bx{in_channels}xHxW (x, y, z, range, intensity)", range_image)
    if not range_image.is_floating_point():
        raise TypeError(f"range_image must be a floating point tensor, got dtype {range_image.dtype}")
    B, _, H, W = range_image.shape
    if W % width_multiple != 0 or W == 0:
        raise ValueError(
            f"range_image width must be a positive multiple of {width_multiple} (the encoder halves it four times "
            f"and the decoder doubles it back). Got width {W}"
        )
    if mask is None:
        mask = torch.ones((B, H, W), dtype=torch.bool, device=range_image.device)
    mask = _check_tensor(mask, "mask")
    if mask.ndim != 3 or tuple(mask.shape[1:]) != (H, W):
        raise _shape_error("mask", f"Bx{H}x{W} (the size of range_image)", mask)
    _check_like(mask, "mask", range_image, B, floating=False)

    if not needs_image:
        image = None
    else:
        if image is None:
            raise ValueError("image is required by this model: pass the RGB image (B, 3, H, W) in [0, 1]")
        image = _check_tensor(image, "image")
        if image.ndim != 4 or image.shape[1] != 3:
            raise _shape_error("image", "Bx3xHxW (RGB)", image)
        _check_like(image, "image", range_image, B, floating=True)
        if min(image.shape[-2:]) < min_image_size:
            raise ValueError(
                f"image is too small for the RGB branch: expected height and width >= {min_image_size} (MobileNetV2 "
                f"halves them five times). Got {tuple(image.shape[-2:])}"
            )

    if not needs_correspondences:
        return ModelInputs(range_image, mask, image, None, None, None)
    if corr_range_xy is None or corr_image_xy is None:
        raise ValueError("corr_range_xy and corr_image_xy are required by this model (B, M, 2 each)")
    corr_range_xy = _check_tensor(corr_range_xy, "corr_range_xy")
    corr_image_xy = _check_tensor(corr_image_xy, "corr_image_xy")
    if corr_range_xy.ndim != 3 or corr_range_xy.shape[-1] != 2:
        raise _shape_error("corr_range_xy", "BxMx2", corr_range_xy)
    if corr_image_xy.ndim != 3 or corr_image_xy.shape[-1] != 2:
        raise _shape_error("corr_image_xy", "BxMx2", corr_image_xy)
    _check_like(corr_range_xy, "corr_range_xy", range_image, B, floating=True)
    _check_like(corr_image_xy, "corr_image_xy", range_image, B, floating=True)
    M = corr_range_xy.shape[1]
    if corr_image_xy.shape[1] != M:
        raise ValueError(
            f"corr_image_xy holds {corr_image_xy.shape[1]} correspondences per sample, expected {M} "
            f"(the length of corr_range_xy); pad both to a common length and mark padding in corr_mask"
        )
    if corr_mask is None:
        corr_mask = torch.ones((B, M), dtype=torch.bool, device=range_image.device)
    corr_mask = _check_tensor(corr_mask, "corr_mask")
    if corr_mask.ndim != 2 or corr_mask.shape[1] != M:
        raise _shape_error("corr_mask", f"Bx{M} (the length of corr_range_xy)", corr_mask)
    _check_like(corr_mask, "corr_mask", range_image, B, floating=False)
    return ModelInputs(range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask)
