"""The public surfaces of ``fuseseg_geo`` and ``fuseseg.models``, pinned: removing, renaming or adding a name fails.

The pinned sets are the contract users program against. A change to them is deliberate: update the set here in
the same commit that changes ``__all__``.

Every exported name must resolve, and be documented: a function or class by its own docstring, a constant by a
``#:`` comment on the line(s) above its assignment in the module that defines it (the Sphinx convention).
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
from pathlib import Path
from types import ModuleType

import pytest

import fuseseg.models
import fuseseg_geo

#: fuseseg_geo's public names.
GEO_NAMES = {
    "Correspondences",
    "HybridField",
    "LidarCameraCalibration",
    "OCCLUSION_REFERENCE_FOCAL_PX",
    "PolyharmonicSpline",
    "RangeImage",
    "RangeProjector",
    "RigCorrespondences",
    "RigField",
    "RigWarp",
    "SensorSpec",
    "SplineWarp",
    "__version__",
    "beam_ids_from_scan_order",
    "camera_occlusion_mask",
    "checks_enabled",
    "depth_discontinuities",
    "edge_aware_sampling",
    "farthest_point_sampling",
    "feature_pixel_centres",
    "frame_to_grid",
    "median_beam_elevations",
    "polyharmonic_kernel",
    "read_calibration_file",
    "read_mmdet3d_info",
    "set_checks_enabled",
    "visibility_mask",
}
#: Names fixed by name for any rig and for kornia users: cameras, rigs, the point-cloud reader, the functional warp
#: and the padding of ragged correspondences.
GEO_CONTRACT = {"Camera", "CameraRig", "read_point_cloud", "warp_image_polyharmonic", "pad_correspondences"}

#: fuseseg.models' public names.
MODELS_NAMES = {
    "CLASS_NAMES",
    "DEFAULT_CLASS_WEIGHTS",
    "KITTI_MEAN",
    "KITTI_STD",
    "MODEL_NAMES",
    "PAPER_FUSED_LAYERS",
    "Fire",
    "FireDeconv",
    "FuseSeg",
    "FusionGraph",
    "FusionInputs",
    "FusionSegmenter",
    "MobileNetV2",
    "ModelInputs",
    "PositionalGraph",
    "RandomInitWarning",
    "RangeSegmenter",
    "RecurrentCRF",
    "SegmentationLoss",
    "SqueezeSeg",
    "WeightsMismatchError",
    "build_model",
    "export_onnx",
    "export_program",
    "fit_warp",
    "get_model",
    "graph_inputs",
    "inference_graph",
    "list_models",
    "point_colors",
    "register_model",
    "segmentation_loss",
    "spline_tensors",
}

PACKAGES = {
    "fuseseg_geo": (fuseseg_geo, GEO_NAMES | GEO_CONTRACT),
    "fuseseg.models": (fuseseg.models, MODELS_NAMES),
}


def _submodules(package: ModuleType) -> list[ModuleType]:
    """The package's own modules (not subpackages such as ``fuseseg_geo.samples``)."""
    return [
        importlib.import_module(f"{package.__name__}.{info.name}")
        for info in pkgutil.iter_modules(package.__path__)
        if not info.ispkg
    ]


def _has_doc_comment(package: ModuleType, name: str) -> bool:
    """Whether a module of ``package``'s distribution assigns ``name`` at top level right under a ``#:`` comment.

    The whole top-level package is searched: a package may re-export a constant defined elsewhere in it.
    """
    pattern = re.compile(rf"^#:[^\n]*\n(?:#:[^\n]*\n)*{re.escape(name)}\s*[:=]", flags=re.MULTILINE)
    top = Path(importlib.import_module(package.__name__.partition(".")[0]).__file__).parent
    return any(pattern.search(path.read_text()) for path in sorted(top.rglob("*.py")))


def _is_documented(package: ModuleType, name: str) -> bool:
    if name == "__version__":  # a dunder with one meaning everywhere (PEP 396); hatch reads it
        return isinstance(package.__version__, str)
    obj = getattr(package, name)
    if inspect.isclass(obj):
        # Its own docstring: not one inherited from a base class, nor the signature that dataclasses and
        # NamedTuples write when there is none.
        doc = vars(obj).get("__doc__") or ""
        return bool(doc.strip()) and not doc.startswith(f"{obj.__name__}(")
    if callable(obj):
        return bool(inspect.getdoc(obj))
    return _has_doc_comment(package, name)


@pytest.mark.parametrize("package_name", PACKAGES)
def test_every_export_resolves_and_is_documented(package_name: str) -> None:
    package, _ = PACKAGES[package_name]
    assert len(package.__all__) == len(set(package.__all__)), f"{package_name}.__all__ lists a name twice"
    missing = [name for name in package.__all__ if not hasattr(package, name)]
    assert not missing, f"{package_name}.__all__ names what the package does not define: {missing}"
    undocumented = [name for name in package.__all__ if not _is_documented(package, name)]
    assert not undocumented, f"{package_name} exports names without a docstring / #: comment: {undocumented}"


@pytest.mark.parametrize("package_name", PACKAGES)
def test_every_module_declares_all(package_name: str) -> None:
    package, _ = PACKAGES[package_name]
    lacking = [m.__name__ for m in _submodules(package) if not isinstance(getattr(m, "__all__", None), list | tuple)]
    assert not lacking, f"modules without __all__: {lacking}"


def test_geo_names_are_exported() -> None:
    assert set(fuseseg_geo.__all__) >= GEO_NAMES, f"removed: {sorted(GEO_NAMES - set(fuseseg_geo.__all__))}"


def test_geo_contract_names_are_exported() -> None:
    missing = GEO_CONTRACT - set(fuseseg_geo.__all__)
    assert not missing, f"fuseseg_geo lacks the contract names {sorted(missing)}"
    assert inspect.isclass(fuseseg_geo.Camera) and inspect.isclass(fuseseg_geo.CameraRig)
    for name in ("read_point_cloud", "warp_image_polyharmonic", "pad_correspondences"):
        assert callable(getattr(fuseseg_geo, name)) and not inspect.isclass(getattr(fuseseg_geo, name)), name


def test_models_names_are_exported() -> None:
    removed = MODELS_NAMES - set(fuseseg.models.__all__)
    assert not removed, f"removed from fuseseg.models: {sorted(removed)}"


@pytest.mark.parametrize("package_name", PACKAGES)
def test_nothing_outside_the_pinned_set_is_exported(package_name: str) -> None:
    package, pinned = PACKAGES[package_name]
    extra = set(package.__all__) - pinned
    assert not extra, f"{package_name} exports names that are not pinned here: {sorted(extra)}"
