"""``RangeSegmenter``: the base of every fuseseg model, owner of the forward contract and the export hooks.

The contract (``fuseseg.contract.MODEL_INPUT_KEYS``): ``forward(range_image, mask, image, corr_range_xy,
corr_image_xy, corr_mask)`` or ``forward(batch)`` with a collated batch mapping, returning ``(B, C, H, W)``
logits over the range image. The base unpacks the batch, checks every tensor it reads (static properties only:
shape, dtype, device, so the checks trace away under ``torch.export``) and hands a :class:`ModelInputs` to
:meth:`RangeSegmenter.segment_inputs`, the one method a subclass writes. A subclass declares what it reads with
class attributes (or properties) :attr:`~RangeSegmenter.needs_image`, :attr:`~RangeSegmenter.needs_correspondences`,
:attr:`~RangeSegmenter.needs_calibration` and :attr:`~RangeSegmenter.extra_input_keys`; the application reads
:attr:`~RangeSegmenter.input_keys` to know which batch entries to pass.

Export (:mod:`fuseseg.models.export`) asks the model for its graph: :meth:`~RangeSegmenter.inference_graph`,
:meth:`~RangeSegmenter.graph_input_names` and :meth:`~RangeSegmenter.graph_inputs`. The base's graph takes the
tensors the model reads, positionally; a fusion model splits at its warp fit (:mod:`fuseseg.models.fusion`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from fuseseg.contract import MODEL_INPUT_KEYS
from fuseseg.models.export import PositionalGraph
from fuseseg_geo.checks import check_floating, check_mask, check_shape

__all__ = ["ModelInputs", "RangeSegmenter", "read_batch"]


@dataclass(frozen=True)
class ModelInputs:
    """The checked tensors of one forward call (``None`` where the model does not read them)."""

    range_image: Tensor  # (B, C, H, W) raw x, y, z, range, intensity
    mask: Tensor  # (B, H, W) bool validity mask
    image: Tensor | None = None  # (B, 3, Hi, Wi) RGB in [0, 1]
    corr_range_xy: Tensor | None = None  # (B, M, 2) range-frame positions (col + 0.5, row + 0.5)
    corr_image_xy: Tensor | None = None  # (B, M, 2) image-frame positions (u + 0.5, v + 0.5)
    corr_mask: Tensor | None = None  # (B, M) bool
    extra: Mapping[str, Tensor] = field(default_factory=dict)  # the model's extra_input_keys that were given


def read_batch(range_image: Tensor | Mapping[str, Any], *args: Tensor | None, **extra: Any) -> dict[str, Any]:
    """The forward arguments as one mapping: a batch mapping (as the data loaders give) or the contract's tensors.

    Returns:
        ``{key: value}`` for the six keys of ``MODEL_INPUT_KEYS`` (``None`` where missing) and the given extras;
        a batch mapping's other entries are kept, so that a model may read its extra keys from it.

    Raises:
        TypeError: a batch mapping and tensors given together. KeyError: a mapping without ``range_image``.
    """
    if isinstance(range_image, Mapping):
        if any(a is not None for a in args):
            raise TypeError("Pass either a batch mapping or tensors, not both")
        if "range_image" not in range_image:
            raise KeyError(f"The batch mapping has no 'range_image' entry; it holds {sorted(range_image)}")
        batch = {k: range_image.get(k) for k in MODEL_INPUT_KEYS}
        batch.update({k: v for k, v in range_image.items() if k not in batch})
    else:
        batch = dict(zip(MODEL_INPUT_KEYS, (range_image, *args)))
        batch.update(dict.fromkeys(MODEL_INPUT_KEYS[len(args) + 1 :]))
    batch.update({k: v for k, v in extra.items() if v is not None})
    return batch


def _check_like(tensor: Tensor, name: str, ref: Tensor, batch: int, floating: bool) -> None:
    if tensor.shape[0] != batch:
        raise ValueError(f"{name} has batch size {tensor.shape[0]}, expected {batch} (the batch size of range_image)")
    if tensor.device != ref.device:
        raise ValueError(f"{name} is on {tensor.device}, expected {ref.device} (the device of range_image)")
    if floating and tensor.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {tensor.dtype}, expected {ref.dtype} (the dtype of range_image)")


class RangeSegmenter(nn.Module):
    """Base class of the fuseseg models: a network segmenting a range image, optionally with the camera.

    Subclasses implement :meth:`segment_inputs` and set what they read:

    - :attr:`range_channels` (5: x, y, z, range, intensity), :attr:`width_multiple` (the width stride of the
      encoder), :attr:`min_image_size` (the smallest image side the RGB branch takes);
    - :attr:`needs_image`, :attr:`needs_correspondences`: whether ``image`` and the correspondences are required
      (otherwise they are not checked and reach the model as ``None``);
    - :attr:`needs_calibration`: whether the model reads the batch's ``(B, 3, 4)`` ``calibration``;
    - :attr:`extra_input_keys`: other batch entries it reads (``ModelInputs.extra``), e.g. ``corr_depth``.

    Example:
        >>> class Zeros(RangeSegmenter):
        ...     def segment_inputs(self, inputs):
        ...         return inputs.range_image.new_zeros(inputs.range_image.shape[0], 4, *inputs.mask.shape[1:])
        >>> Zeros()(torch.rand(1, 5, 64, 32)).shape
        torch.Size([1, 4, 64, 32])
    """

    range_channels: int = 5
    width_multiple: int = 16
    min_image_size: int = 1
    needs_image: bool = False
    needs_correspondences: bool = False
    needs_calibration: bool = False

    @property
    def extra_input_keys(self) -> tuple[str, ...]:
        """Batch entries beyond ``MODEL_INPUT_KEYS`` that the forward reads (``calibration`` if it needs it)."""
        return ("calibration",) if self.needs_calibration else ()

    @property
    def input_keys(self) -> tuple[str, ...]:
        """Every batch entry :meth:`forward` reads: what the application passes."""
        return (*MODEL_INPUT_KEYS, *self.extra_input_keys)

    # --------------------------------------------------------------------------------------------- forward
    def forward(
        self,
        range_image: Tensor | Mapping[str, Any],
        mask: Tensor | None = None,
        image: Tensor | None = None,
        corr_range_xy: Tensor | None = None,
        corr_image_xy: Tensor | None = None,
        corr_mask: Tensor | None = None,
        **extra: Any,
    ) -> Tensor:
        """Segment a range image.

        Args:
            range_image: ``(B, 5, H, W)`` raw x, y, z, range, intensity, or a batch mapping holding the arguments.
            mask: ``(B, H, W)`` bool validity mask (``None``: all valid).
            image: ``(B, 3, Hi, Wi)`` RGB in [0, 1] (models that need it).
            corr_range_xy: ``(B, M, 2)`` range-frame positions of the correspondences.
            corr_image_xy: ``(B, M, 2)`` their image-frame positions.
            corr_mask: ``(B, M)`` bool (``None``: all valid).
            **extra: the entries of :attr:`extra_input_keys` (a batch mapping may carry them instead).

        Returns:
            ``(B, num_classes, H, W)`` logits.
        """
        unexpected = sorted(set(extra) - set(self.extra_input_keys))
        if unexpected:
            raise TypeError(
                f"{type(self).__name__}.forward got unexpected keyword arguments {unexpected}; beyond the six tensors "
                f"of the contract it takes {list(self.extra_input_keys) or 'none'}"
            )
        batch = read_batch(range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask, **extra)
        return self.segment_inputs(self.check_inputs(batch))

    def segment_inputs(self, inputs: ModelInputs) -> Tensor:
        """The network on checked inputs; what a subclass implements."""
        raise NotImplementedError(f"{type(self).__name__} must implement segment_inputs(inputs)")

    def check_inputs(self, batch: Mapping[str, Any], *, correspondences: bool | None = None) -> ModelInputs:
        """Check the entries of ``batch`` this model reads against the contract.

        Args:
            batch: the forward arguments as one mapping (:func:`read_batch`).
            correspondences: check and return the correspondences (default: :attr:`needs_correspondences`).

        Raises:
            TypeError: a non-tensor, a wrong dtype, an unexpected keyword. ValueError: a wrong shape, batch size,
            device or width, a missing required input, an image too small for the RGB branch.
        """
        range_image = batch["range_image"]
        check_shape(range_image, "range_image", ("B", self.range_channels, "H", "W"))
        check_floating(range_image, "range_image")
        B, _, H, W = range_image.shape
        if W % self.width_multiple != 0 or W == 0:
            raise ValueError(
                f"range_image width must be a positive multiple of {self.width_multiple} (the encoder's total width "
                f"stride). Got width {W}"
            )
        mask = check_mask(batch.get("mask"), "mask", (B, H, W), range_image.device)
        image = corr_range_xy = corr_image_xy = corr_mask = None
        if self.needs_image:
            image = batch.get("image")
            if image is None:
                raise ValueError("image is required by this model: pass the RGB image (B, 3, H, W) in [0, 1]")
            check_shape(image, "image", ("B", 3, "Hi", "Wi"))
            _check_like(image, "image", range_image, B, floating=True)
            if min(image.shape[-2:]) < self.min_image_size:
                raise ValueError(
                    f"image is too small for the RGB branch: expected height and width >= {self.min_image_size}. "
                    f"Got {tuple(image.shape[-2:])}"
                )
        if self.needs_correspondences if correspondences is None else correspondences:
            corr_range_xy, corr_image_xy = batch.get("corr_range_xy"), batch.get("corr_image_xy")
            if corr_range_xy is None or corr_image_xy is None:
                raise ValueError("corr_range_xy and corr_image_xy are required by this model (B, M, 2 each)")
            check_shape(corr_range_xy, "corr_range_xy", ("B", "M", 2))
            _check_like(corr_range_xy, "corr_range_xy", range_image, B, floating=True)
            M = corr_range_xy.shape[1]
            if corr_image_xy.ndim == 3 and corr_image_xy.shape[1] != M:
                raise ValueError(
                    f"corr_image_xy holds {corr_image_xy.shape[1]} correspondences per sample, expected {M} "
                    f"(the length of corr_range_xy); pad both to a common length and mark padding in corr_mask"
                )
            check_shape(corr_image_xy, "corr_image_xy", ("B", M, 2))
            _check_like(corr_image_xy, "corr_image_xy", range_image, B, floating=True)
            corr_mask = check_mask(batch.get("corr_mask"), "corr_mask", (B, M), range_image.device)
        extra = {k: batch[k] for k in self.extra_input_keys if batch.get(k) is not None}
        for key, value in extra.items():
            if not isinstance(value, Tensor):
                raise TypeError(f"{key} must be a torch.Tensor, got {type(value).__name__}")
            if value.ndim == 0:
                raise ValueError(f"Invalid shape for {key}, expected a batch axis first ({B}, ...). Got ()")
            _check_like(value, key, range_image, B, floating=False)
        return ModelInputs(range_image, mask, image, corr_range_xy, corr_image_xy, corr_mask, extra)

    # ---------------------------------------------------------------------------------------------- export
    def graph_input_names(self) -> list[str]:
        """Names of the positional inputs of :meth:`inference_graph` (the ONNX graph's input names)."""
        names = ["range_image", "mask"]
        if self.needs_image:
            names.append("image")
        if self.needs_correspondences:
            names += ["corr_range_xy", "corr_image_xy", "corr_mask"]
        return names + list(self.extra_input_keys)

    @torch.no_grad()
    def graph_inputs(
        self, range_image: Tensor | Mapping[str, Any], *args: Tensor | None, **extra: Any
    ) -> tuple[Tensor, ...]:
        """The positional inputs of :meth:`inference_graph` for one batch (arguments as :meth:`forward` takes)."""
        inputs = self.check_inputs(read_batch(range_image, *args, **extra))
        values = {**{k: getattr(inputs, k) for k in MODEL_INPUT_KEYS}, **inputs.extra}
        missing = [name for name in self.graph_input_names() if values.get(name) is None]
        if missing:
            raise ValueError(f"{type(self).__name__}'s graph inputs need {', '.join(missing)}")
        return tuple(values[name] for name in self.graph_input_names())

    def inference_graph(self) -> nn.Module:
        """A module with positional tensor inputs for ``torch.export`` / ONNX (shares this model's weights)."""
        return PositionalGraph(self, self.graph_input_names())
