"""The facts that the configuration, the models, the data and the engine share, written once (no torch import).

- The classes of the KITTI task (``docs/paper.md`` "SqueezeSeg (range branch)"): :data:`CLASS_NAMES` by label,
  :data:`IGNORE_INDEX` for pixels and points without a label.
- The model contract: :data:`MODEL_INPUT_KEYS`, the batch entries every model's ``forward`` takes (in this
  order), and :data:`FUSION_KEYS`, the per-correspondence entries that a fusion model's warp may read on top
  (see :mod:`fuseseg.models.fusion`).
- :data:`PAPER_VARIANTS`: the names under which the paper's four rows are registered
  (:func:`fuseseg.models.list_models` holds every registered name, these and any added later).
- The warp options of :class:`fuseseg_geo.SplineWarp` as the application exposes them (``model.warp_*``), the
  paper's value first.

Example:
    >>> CLASS_NAMES[0], NUM_CLASSES
    ('unknown', 4)
"""

from __future__ import annotations

__all__ = [
    "CLASS_NAMES",
    "FUSION_KEYS",
    "IGNORE_INDEX",
    "MODEL_INPUT_KEYS",
    "NUM_CLASSES",
    "PAPER_FUSED_LAYERS",
    "PAPER_VARIANTS",
    "WARP_KEYS",
    "WARP_MODES",
    "WARP_OCCLUSIONS",
    "WARP_OPTIONS",
    "WARP_SAMPLERS",
]

#: Class names by label id. "unknown" is SqueezeSeg's name for everything that is not one of the three objects.
CLASS_NAMES: tuple[str, ...] = ("unknown", "car", "pedestrian", "cyclist")
NUM_CLASSES: int = len(CLASS_NAMES)

#: Label of empty pixels, non-finite points and padding. -1 (not 255) so that a label used as an index by mistake
#: fails loudly instead of reading a wrong class.
IGNORE_INDEX: int = -1

#: The batch entries that are the keyword arguments of every fuseseg model's ``forward``, in its order.
MODEL_INPUT_KEYS: tuple[str, ...] = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")

#: Per-sample facts of the correspondences that a warp fit may need beyond their positions: ``corr_depth``
#: ``(M,)`` camera depth of each correspondence's point, ``corr_range`` ``(M,)`` its LiDAR range, ``focal_px``
#: ``()`` the camera's horizontal focal length in pixels of the sample's image.
FUSION_KEYS: tuple[str, ...] = ("corr_depth", "corr_range", "focal_px")

#: The paper's model variants (``docs/paper.md`` "Results to compare with"), as registered.
PAPER_VARIANTS: tuple[str, ...] = ("sqseg", "sqseg_rgb", "fuseseg_rrgb", "fuseseg")

#: FuseSeg's fusion (``docs/paper.md`` "FuseSeg (RGB branch and fusion)"): range-branch layer -> MobileNetV2
#: ``features`` index whose output is concatenated after it.
PAPER_FUSED_LAYERS: dict[str, int] = {"fire2": 6, "fire4": 13, "fire7": 18}

#: ``SplineWarp(sampler=...)``: farthest point sampling (the paper) or edge-aware control points.
WARP_SAMPLERS: tuple[str, ...] = ("fps", "edge_aware")
#: ``SplineWarp(occlusion=...)``: keep every correspondence (the paper) or drop those the camera cannot see.
WARP_OCCLUSIONS: tuple[str, ...] = ("keep", "drop")
#: ``SplineWarp(mode=...)``: the spline (the paper) or the exact-where-known hybrid field.
WARP_MODES: tuple[str, ...] = ("spline", "hybrid")
#: The ``model`` configuration keys of the warp options and their values.
WARP_OPTIONS: dict[str, tuple[str, ...]] = {
    "warp_sampler": WARP_SAMPLERS,
    "warp_occlusion": WARP_OCCLUSIONS,
    "warp_mode": WARP_MODES,
}
WARP_KEYS: tuple[str, ...] = tuple(WARP_OPTIONS)
