"""Functional warps: sample an image or feature map at the positions a fitted field gives each output pixel.

:func:`warp_image_polyharmonic` is the functional form of :class:`~fuseseg_geo.SplineWarp`'s forward, in the spirit
of kornia's ``warp_image_tps``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from fuseseg_geo._checks import check_floating, check_shape, check_size, opaque_ops
from fuseseg_geo.frames import frame_to_grid
from fuseseg_geo.spline import PolyharmonicSpline

__all__ = ["warp_image_polyharmonic"]


def warp_image_polyharmonic(
    image: Tensor,
    field: PolyharmonicSpline,
    output_size: tuple[int, int],
    *,
    target_frame_size: tuple[int, int] | None = None,
    source_frame_size: tuple[int, int] | None = None,
) -> Tensor:
    r"""Sample ``image`` at the source position that ``field`` gives each pixel of an output map.

    Convention, and how it differs from kornia's ``warp_image_tps``: kornia's spline maps the *normalised*
    ``[-1, 1]`` coordinates of the output image to those of the input. Here ``field`` (a fitted
    :class:`~fuseseg_geo.PolyharmonicSpline`, any order, or a :class:`~fuseseg_geo.HybridField`) maps positions of
    the *target frame* to positions of the *source frame*, both in pixels (corner convention: pixel ``(r, c)`` has
    its centre at ``(c + 0.5, r + 0.5)``, :mod:`fuseseg_geo.frames`). The output is a map of ``output_size`` over
    the target frame, and ``image`` covers the source frame, at any resolution of either: FuseSeg samples a
    ``(C, 47, 156)`` RGB feature map (source frame: the ``375 x 1242`` image) at the pixels of a ``(64, 128)``
    range feature map (target frame: the ``64 x 512`` range image). A kornia fit becomes a field with
    :meth:`~fuseseg_geo.PolyharmonicSpline.from_kornia` (in pixel units, not normalised ones).

    Outside the source frame the output is zero (kornia's ``padding_mode="zeros"`` at the frame's edge; within its
    half-pixel rim the border value), and zero for samples whose field is not valid. The sampling grid is built and
    used in the field's dtype (float32 or better): float16 / bfloat16 images are sampled in it, and the output takes
    the image's dtype.

    Args:
        image: :math:`(B, C, h, w)` features covering the source frame.
        field: the fitted field, batch ``B``, on the image's device.
        output_size: ``(H', W')`` of the output map.
        target_frame_size: ``(H_t, W_t)`` of the target frame; ``output_size`` when omitted.
        source_frame_size: ``(H_s, W_s)`` of the source frame; the image's ``(h, w)`` when omitted.

    Returns:
        :math:`(B, C, H', W')` bilinear samples.

    Example:
        >>> from fuseseg_geo import SplineWarp
        >>> target = torch.tensor([[[0.0, 0.0], [8.0, 0.0], [0.0, 8.0], [8.0, 8.0], [4.0, 4.0]]])
        >>> field = SplineWarp(num_control_points=5).fit(target, 2 * target)  # source: the target frame x 2
        >>> image = torch.rand(1, 3, 16, 16)
        >>> out = warp_image_polyharmonic(image, field, (8, 8))  # frames (8, 8) -> (16, 16)
        >>> torch.allclose(out, torch.nn.functional.avg_pool2d(image, 2), atol=1e-5)
        True
    """
    return _warp_image(image, field, output_size, target_frame_size, source_frame_size, "image")


def _warp_image(
    image: Tensor,
    field: PolyharmonicSpline,
    output_size: tuple[int, int],
    target_frame_size: tuple[int, int] | None,
    source_frame_size: tuple[int, int] | None,
    image_name: str,
) -> Tensor:
    """:func:`warp_image_polyharmonic`, its errors naming the image ``image_name`` (the caller's argument)."""
    if not isinstance(field, PolyharmonicSpline):
        raise TypeError(
            f"field must be a PolyharmonicSpline (or a HybridField), got {type(field).__name__}; for kornia's "
            "(kernel_centers, kernel_weights, affine_weights) pass PolyharmonicSpline.from_kornia(...)"
        )
    check_shape(image, image_name, (field.centers.shape[0], None, None, None))
    check_floating(image, image_name)
    if image.device != field.device:
        raise ValueError(
            f"{image_name} is on {image.device} but the field on {field.device}: move one (field.to(device)) first"
        )
    output_size = check_size(output_size, "output_size")
    target_frame = output_size if target_frame_size is None else check_size(target_frame_size, "target_frame_size")
    source_frame = (
        check_size(tuple(image.shape[-2:]), f"{image_name} size")
        if source_frame_size is None
        else check_size(source_frame_size, "source_frame_size")
    )
    positions = field.level_positions(output_size, target_frame)  # (B, H' W', 2) in the source frame
    return _sample_at_positions(image, positions, output_size, source_frame, field.valid)


def _sample_scaled(image: Tensor, grid: Tensor, scale: Tensor) -> Tensor:
    """``grid_sample`` (bilinear, border, ``align_corners=False``) times ``scale`` ``(B, 1, H', W')``.

    In place on the samples: ``grid_sample``'s backward does not need its output, and a fresh ``(B, C, H', W')``
    product costs a full pass of memory traffic on CPU.
    """
    sampled = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return sampled.mul_(scale)


@torch.library.custom_op("fuseseg_geo::grid_sample_bilinear_border", mutates_args=())
def _grid_sample_op(image: Tensor, grid: Tensor, scale: Tensor) -> Tensor:
    """:func:`_sample_scaled` as an opaque op for ``torch.compile``: inductor decomposes ``grid_sample`` on CPU into
    gathers that run several times slower than ATen's kernel on wide feature maps (1280 channels), and it fuses the
    scaling with the comparisons that build ``scale``, recomputing them for every channel (1.4x the eager pass),
    so a compiled graph calls the eager kernels instead. Exported graphs keep the plain ops."""
    return _sample_scaled(image, grid, scale)


@_grid_sample_op.register_fake
def _(image: Tensor, grid: Tensor, scale: Tensor) -> Tensor:
    return image.new_empty(image.shape[0], image.shape[1], grid.shape[1], grid.shape[2])


def _grid_sample_setup(ctx: object, inputs: tuple[Tensor, Tensor, Tensor], output: Tensor) -> None:
    ctx.save_for_backward(*inputs)  # type: ignore[attr-defined]


def _grid_sample_backward(ctx: object, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    image, grid, scale = ctx.saved_tensors  # type: ignore[attr-defined]
    needs = ctx.needs_input_grad  # type: ignore[attr-defined]
    grad_image = grad_grid = grad_scale = None
    if needs[0] or needs[1]:
        # interpolation 0 = bilinear, padding 1 = border, as the forward
        grad_image, grad_grid = torch.ops.aten.grid_sampler_2d_backward(
            (grad * scale).contiguous(), image, grid, 0, 1, False, [bool(needs[0]), bool(needs[1])]
        )
    if needs[2]:
        sampled = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)
        grad_scale = (grad * sampled).sum(1, keepdim=True)
    return (grad_image if needs[0] else None), (grad_grid if needs[1] else None), grad_scale


_grid_sample_op.register_autograd(_grid_sample_backward, setup_context=_grid_sample_setup)


def _sample_at_positions(
    image: Tensor,
    positions: Tensor,
    output_size: tuple[int, int],
    source_frame_size: tuple[int, int] | Tensor,
    valid: Tensor | None = None,
    weight: Tensor | None = None,
) -> Tensor:
    """Bilinear samples ``(B, C, H', W')`` of ``image`` ``(B, C, h, w)`` at source-frame ``positions``
    ``(B, H' W', 2)`` (row-major); zero outside the source frame and for samples with ``valid == False``, and
    scaled by ``weight`` ``(B, H' W')`` when given (in the same pass as the mask).

    ``source_frame_size`` is one ``(H, W)`` or a ``(B, 2)`` tensor of one per sample (cameras of several sizes). The
    grid is built in ``positions``' dtype, promoted with the image's (so never below float32 for a float32 field).
    """
    height, width = output_size
    batch = image.shape[0]
    work = torch.promote_types(image.dtype, positions.dtype)
    positions = positions.to(work)
    if isinstance(source_frame_size, Tensor):
        sizes = source_frame_size.to(device=positions.device, dtype=work)  # (B, 2) as (H, W)
        src_w, src_h = sizes[:, None, 1], sizes[:, None, 0]
    else:
        src_h, src_w = check_size(source_frame_size, "source_frame_size")
    inside = (
        (positions[..., 0] >= 0) & (positions[..., 0] < src_w) & (positions[..., 1] >= 0) & (positions[..., 1] < src_h)
    )
    if valid is not None:
        inside = inside & valid[:, None]
    grid = frame_to_grid(positions, source_frame_size).reshape(batch, height, width, 2)
    # "border" keeps the half-pixel rim of the frame at full strength; outside the frame the mask gives zeros.
    scale = inside.to(work) if weight is None else inside * weight.to(work)
    scale = scale.reshape(batch, 1, height, width)
    if opaque_ops():
        sampled = _grid_sample_op(image.to(work), grid, scale)
    else:
        sampled = _sample_scaled(image.to(work), grid, scale)
    return sampled.to(image.dtype)
