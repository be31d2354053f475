"""The configuration of ``fuseseg train`` (and of what a checkpoint remembers about its run).

One tree of dataclasses holds every setting, each field with its documentation (``metadata["doc"]``) and, where
the set of values is closed, its choices. The defaults are the paper's (``docs/paper.md``): SqueezeSeg's
optimiser and loss, FuseSeg's 48 control points and fused layers, KITTI's 64 x 512 range image over the front
90 degrees. A configuration is built in three layers, each overriding the one before::

    defaults  <-  a YAML or TOML file (partial: only the keys it changes)  <-  ``--set key=value`` overrides

Every key is checked: an unknown key (with the nearest valid name suggested) or a value of the wrong type raises
:class:`ConfigError` naming the key and the file, before anything runs. :func:`dump_yaml` writes a complete,
commented file; ``fuseseg/configs/default.yaml`` is that file for the defaults (a test keeps the two equal).

Example:
    >>> cfg = load_config(overrides=["model.variant=sqseg", "train.steps=10"])
    >>> cfg.model.variant, cfg.train.steps, cfg.optim.lr
    ('sqseg', 10, 0.01)
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import textwrap
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import yaml

from fuseseg.contract import (
    CLASS_NAMES,
    PAPER_FUSED_LAYERS,
    PAPER_VARIANTS,
    WARP_KEYS,
    WARP_MODES,
    WARP_OCCLUSIONS,
    WARP_SAMPLERS,
)

__all__ = [
    "PRESETS",
    "Config",
    "ConfigError",
    "DataConfig",
    "EvalConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "changed_keys",
    "config_from_dict",
    "config_to_dict",
    "dump_yaml",
    "load_config",
    "preset_path",
]

DATA_SOURCES = ("synthetic", "kitti-raw", "kitti-object", "squeezeseg-npy", "nuscenes_info")
# data.sensor: the presets of fuseseg_geo.SensorSpec by constructor name, and "fit" (a table per sweep from its
# ring column); a test keeps them equal to SensorSpec's (this module does not import torch).
SENSOR_PRESETS = ("hdl64e", "nuscenes", "vlp16", "vlp32c", "os1_64")
SENSOR_TABLE_KEYS = ("name", "inclinations_deg", "heights_m", "rings")
__all__ += ["WARP_KEYS"]  # fuseseg.contract's, where the engine reads it beside the configuration


class ConfigError(ValueError):
    """A configuration file or override is invalid (unknown key, wrong type, value out of its choices)."""


def _field(default: Any, doc: str, choices: tuple[Any, ...] | None = None) -> Any:
    """A dataclass field carrying its documentation (and choices) for ``--help``, the YAML dump and the checks."""
    return field(default=default, metadata=_meta(doc, choices))


def _meta(doc: str, choices: tuple[Any, ...] | None = None) -> dict[str, Any]:
    return {"doc": doc, "choices": choices}


@dataclass
class DataConfig:
    """Where the frames come from and how they are prepared."""

    source: str = _field(
        "synthetic",
        "Data source: synthetic (generated street scenes, no files), kitti-raw (KITTI raw drives + tracklets, "
        "what FuseSeg trains on), kitti-object (KITTI 3D object benchmark, labels from label_2 boxes) or "
        "squeezeseg-npy (SqueezeSeg's preprocessed lidar_2d/*.npy frames, no camera) or nuscenes_info (nuScenes "
        "frames of an mmdetection3d info file, every camera of the rig; labels from the 3D boxes).",
        DATA_SOURCES,
    )
    root: str | None = _field(
        None,
        "Data folder: kitti-raw: the folder holding the date folders (2011_09_26/...); kitti-object: the folder "
        "holding training/; squeezeseg-npy: the folder of .npy frames; nuscenes_info: the nuScenes folder the info "
        "files name their files in (null: each info file's own folder). Unused for synthetic.",
    )
    sensor: str | dict[str, Any] = field(
        default="hdl64e",
        metadata=_meta(
            "The LiDAR whose beams are the range image's rows (their count is its height): a preset of "
            "fuseseg_geo.SensorSpec (hdl64e: KITTI's HDL-64E, nuscenes: nuScenes' 32-beam LIDAR_TOP, vlp16, vlp32c, "
            "os1_64), 'fit' (a table fitted to each sweep's own ring column, for a sensor without a preset) or a "
            "table {name, inclinations_deg (top beam first), heights_m, rings (optional: the ring number of each "
            "row)}."
        ),
    )
    azimuth_origin_deg: float | None = _field(
        None,
        "Azimuth of the sensor's forward direction in its own frame (the range image's centre column for a "
        "symmetric fov_deg): 0 for x forward (KITTI), 90 for y forward (nuScenes). null: the source's own (90 for "
        "nuscenes_info, 0 otherwise).",
    )
    cameras: list[str] = field(
        default_factory=list,
        metadata=_meta("nuscenes_info: the cameras to fuse, by name, in this order (empty: every camera of the info)."),
    )
    train_split: str = _field(
        "train",
        "Training frames. kitti-raw and squeezeseg-npy: 'train', 'val' or 'all' (SqueezeSeg's split of KITTI raw, "
        "shipped with fuseseg) or the path of a file with one frame name per line; kitti-object: 'all' or such a "
        "file; nuscenes_info: an mmdetection3d info .pkl ('train' / 'val': root/nuscenes_infos_train.pkl / "
        "_val.pkl, mmdetection3d's names; a relative path is taken under root). Unused for synthetic.",
    )
    val_split: str = _field("val", "Validation frames, as train_split.")
    synthetic_train_samples: int = _field(64, "synthetic: number of training scenes (scene seed synthetic_seed).")
    synthetic_val_samples: int = _field(16, "synthetic: number of validation scenes (scene seed synthetic_seed + 1).")
    synthetic_seed: int = _field(0, "synthetic: seed of the training scenes; validation uses synthetic_seed + 1.")
    synthetic_options: dict[str, Any] = field(
        default_factory=dict,
        metadata=_meta(
            "synthetic: overrides of the scene generator (fuseseg.data.synthetic.SyntheticConfig, flat), e.g. "
            "{pedestrians: [2, 6], azimuth_steps: 1044}. Empty: the generator's defaults."
        ),
    )
    range_width: int = _field(
        512, "Range-image columns over fov_deg (FuseSeg: 512; a multiple of 16). squeezeseg-npy frames are 512."
    )
    fov_deg: list[float] = field(
        default_factory=lambda: [-45.0, 45.0],
        metadata=_meta("Azimuth field of view [min, max] in degrees (KITTI labels: the front 90)."),
    )
    image_scale: float = _field(
        1.0,
        "Resize the camera image by this factor (the calibration and the correspondences follow); below 1 makes "
        "the RGB branch cheaper. 1: KITTI's 375 x 1242.",
    )
    augment: bool = _field(True, "Training augmentation: paired horizontal flip and colour jitter (docs/paper.md).")
    flip_p: float = _field(0.5, "Probability of the paired horizontal flip.")
    color_jitter: float = _field(0.1, "Strength of the brightness, contrast and saturation jitter of the image.")
    num_workers: int = _field(0, "DataLoader worker processes (0: load in the training process).")
    cache: bool = _field(
        False, "Keep every prepared sample in memory after its first load (augmentation still runs each epoch)."
    )
    cache_dir: str | None = _field(
        None,
        "Folder for an on-disk cache of the prepared data set (one file per split and data configuration); "
        "later runs with the same data settings load it instead of generating or reading the frames again.",
    )


@dataclass
class ModelConfig:
    """Which network (``fuseseg.models.build_model``) and its settings."""

    variant: str = _field(
        "fuseseg",
        "Model: a registered name (fuseseg.models.list_models(); the paper's: sqseg (SqueezeSeg, range only), "
        "sqseg_rgb (point colours as 3 extra inputs), fuseseg_rrgb (RGB image warped into the range view first), "
        "fuseseg (MobileNetV2 features warped in)) or the import path of your own, 'my_package.models:MyFusion'.",
    )
    num_control_points: int = _field(48, "FuseSeg: control points of the spline warp (the paper's choice: 48).")
    spline_order: int = _field(1, "FuseSeg: order of the polyharmonic spline (the paper: first order).")
    warp_sampler: str = _field(
        "fps",
        "FuseSeg: control points of the warp: fps (the paper: farthest point sampling) or edge_aware (a share of "
        "them in pairs across range discontinuities; beyond the paper).",
        WARP_SAMPLERS,
    )
    warp_occlusion: str = _field(
        "keep",
        "FuseSeg: keep (the paper) or drop (correspondences whose point the camera cannot see take no part in the "
        "warp's fit; the depth comes from each frame's calibration; beyond the paper).",
        WARP_OCCLUSIONS,
    )
    warp_mode: str = _field(
        "spline",
        "FuseSeg: spline (the paper) or hybrid (the correspondences' exact image positions where they are dense, the "
        "spline elsewhere; beyond the paper; does not export to ONNX).",
        WARP_MODES,
    )
    fused_layers: list[str] | dict[str, int] = field(
        default_factory=lambda: list(PAPER_FUSED_LAYERS),
        metadata=_meta(
            "FuseSeg: the range-branch layers after which warped RGB features are concatenated: names of the "
            "paper's (fire2, fire4, fire7) or a mapping from a layer among fire2, fire4, fire6, fire7, fire8 to a "
            "MobileNetV2 features index, e.g. {fire2: 6, fire6: 13}."
        ),
    )
    rgb_crop: bool = _field(
        False,
        "FuseSeg: run the RGB branch only on the image rows and columns the warp reads (plus a margin, aligned to "
        "the stride 32; beyond the paper). Off by default: no accuracy loss in the miniature "
        "(experiments/rgb_crop.md), but it saves only 2-5 % of the CPU latency on KITTI and reads its box on the "
        "host in every forward pass.",
    )
    crf: bool = _field(True, "Apply SqueezeSeg's recurrent CRF after conv14.")
    crf_iterations: int = _field(3, "Mean-field iterations of the CRF (paper: 3).")
    dropout: float = _field(0.5, "Drop probability before conv14 (paper: keep 0.5).")
    rgb_weights: str | None = _field(
        None,
        "FuseSeg: path of a torchvision mobilenet_v2 ImageNet state dict for the RGB branch (the paper starts from "
        "ImageNet); null: random initialisation (nothing is ever downloaded).",
    )
    options: dict[str, Any] = field(
        default_factory=dict,
        metadata=_meta(
            "Further keyword arguments of the model's constructor (your own model's settings), e.g. {width: 32}. "
            "The keys above go to the models that take them; setting one a model does not take is an error."
        ),
    )


@dataclass
class OptimConfig:
    """Optimiser and learning-rate schedule (paper: SqueezeSeg's)."""

    name: str = _field("sgd", "Optimiser: sgd (the paper's, with momentum) or adamw.", ("sgd", "adamw"))
    lr: float = _field(0.01, "Initial learning rate (paper: 0.01).")
    momentum: float = _field(0.9, "SGD momentum (paper: 0.9).")
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999], metadata=_meta("AdamW betas."))
    weight_decay: float = _field(1e-4, "Weight decay (paper: 1e-4).")
    lr_step: int = _field(10000, "Multiply the learning rate by lr_gamma every lr_step steps (paper: 10k).")
    lr_gamma: float = _field(0.5, "Learning-rate factor every lr_step steps (paper: halved).")
    grad_clip: float = _field(1.0, "Clip the global gradient norm at this value (paper: 1); 0 disables.")


@dataclass
class LossConfig:
    """The masked, class-weighted cross entropy (docs/paper.md "SqueezeSeg (range branch)")."""

    class_weights: list[float] = field(
        default_factory=lambda: [1.0 / 15.0, 1.0, 10.0, 10.0],
        metadata=_meta(f"Loss weight of {', '.join(CLASS_NAMES)} (paper: 1/15, 1, 10, 10)."),
    )
    coefficient: float = _field(15.0, "Loss coefficient (paper: 15).")


@dataclass
class TrainConfig:
    """The training loop."""

    out_dir: str = _field(
        "runs/fuseseg", "Run folder: checkpoints (last.pt, best.pt), metrics.csv / .jsonl, steps.jsonl, config.yaml."
    )
    steps: int = _field(
        40000,
        "Optimiser steps in total. The paper gives no total; 40000 halves the learning rate four times (lr_step 10k).",
    )
    batch_size: int = _field(32, "Global batch size, split evenly over torchrun processes (paper: 32).")
    device: str = _field("auto", "Device: auto (cuda if available), cpu, cuda or cuda:N.")
    amp: str = _field(
        "auto",
        "Mixed precision: auto (fp16 on CUDA, off on CPU), off, fp16 (CUDA only) or bf16.",
        ("auto", "off", "fp16", "bf16"),
    )
    deterministic: bool = _field(
        True, "Deterministic algorithms (bit-exact repeats and resumes on CPU; some CUDA kernels are slower)."
    )
    threads: int | None = _field(None, "torch CPU threads per process (null: torch's default).")
    log_every: int = _field(10, "Steps between progress-bar updates and steps.jsonl records.")
    eval_every_epochs: int = _field(1, "Evaluate on the validation split every this many epochs (0: only at the end).")
    checkpoint_every: int = _field(1000, "Steps between checkpoints (last.pt); one is also written at the end.")
    max_time_s: float | None = _field(
        None, "Stop after this many seconds of training (with a checkpoint); null: no limit. Not deterministic."
    )
    progress: bool = _field(True, "Show a tqdm progress bar (loss and throughput).")


@dataclass
class EvalConfig:
    """Evaluation settings used during training and by ``fuseseg evaluate``."""

    batch_size: int = _field(8, "Batch size of evaluation.")
    only_in_image: bool = _field(False, "Count only pixels whose point projects into the camera image.")


@dataclass
class Config:
    """A complete ``fuseseg train`` configuration."""

    seed: int = _field(0, "Seed of the initialisation, the data order, dropout and the augmentation draws.")
    data: DataConfig = field(default_factory=DataConfig, metadata={"doc": "Data source and preparation."})
    model: ModelConfig = field(default_factory=ModelConfig, metadata={"doc": "Network."})
    optim: OptimConfig = field(default_factory=OptimConfig, metadata={"doc": "Optimiser and schedule."})
    loss: LossConfig = field(default_factory=LossConfig, metadata={"doc": "Loss."})
    train: TrainConfig = field(default_factory=TrainConfig, metadata={"doc": "Training loop."})
    eval: EvalConfig = field(default_factory=EvalConfig, metadata={"doc": "Evaluation."})


#: Packaged presets (``fuseseg/configs/<name>.yaml``), usable as ``--config <name>``.
PRESETS = ("default", "demo", "miniature", "kitti")


def preset_path(name: str) -> Path:
    """Path of a packaged preset."""
    return Path(__file__).parent / "configs" / f"{name}.yaml"


# ----------------------------------------------------------------------------------------------- type checking
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is not None:
        args = ", ".join(_type_name(a) for a in typing.get_args(tp))
        return f"{origin.__name__}[{args}]"
    return "null" if tp is type(None) else getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; ints are accepted for floats (YAML writes ``1`` for 1.0)."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list ({_type_name(tp)}), got {value!r} ({type(value).__name__})")
        (item,) = typing.get_args(tp)
        return [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {value!r} ({type(value).__name__})")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" (no dot) as a string; it is a number to a user
            try:
                return float(value)
            except ValueError:
                pass
    elif tp is str:
        if isinstance(value, str):
            return value
    else:  # pragma: no cover - every annotation of this module is handled above
        raise TypeError(f"unsupported annotation {tp!r} for {key}")
    raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")


def _unknown(key: str, valid: Iterable[str], where: str) -> ConfigError:
    valid = sorted(valid)
    close = difflib.get_close_matches(key.rsplit(".", 1)[-1], valid, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    parent = key.rsplit(".", 1)[0] + "." if "." in key else ""
    scope = parent or "the top level"
    return ConfigError(f"unknown key {key!r}{where}.{hint} Valid keys of {scope}: {', '.join(valid)}")


def _merge(obj: Any, values: Mapping[str, Any], prefix: str, where: str) -> Any:
    """Return a copy of the dataclass ``obj`` with ``values`` (a nested mapping, partial) applied and checked."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{prefix.rstrip('.') or 'the configuration'}{where}: expected a mapping, got {values!r}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    hints = _hints(type(obj))
    changes: dict[str, Any] = {}
    for name, value in values.items():
        key = f"{prefix}{name}"
        if name not in fields:
            raise _unknown(key, fields, where)
        current = getattr(obj, name)
        if dataclasses.is_dataclass(current):
            changes[name] = _merge(current, value, f"{key}.", where)
            continue
        if isinstance(current, dict) and isinstance(value, Mapping):
            value = {**current, **value}  # option mappings merge key by key, as sections do
        checked = _coerce(value, hints[name], key)
        choices = fields[name].metadata.get("choices")
        if choices and checked not in choices:
            raise ConfigError(f"{key}{where}: {checked!r} is not one of {', '.join(map(str, choices))}")
        changes[name] = checked
    return dataclasses.replace(obj, **changes)


def _validate(cfg: Config) -> None:
    """Checks of sense that types alone do not express: ranges, signs, lengths; each error names its key."""
    d, m, o, t = cfg.data, cfg.model, cfg.optim, cfg.train
    fov_ok = len(d.fov_deg) == 2 and -180.0 <= d.fov_deg[0] < d.fov_deg[1] <= 180.0
    checks = [
        (fov_ok, "data.fov_deg", "must be [min, max] with -180 <= min < max <= 180", d.fov_deg),
        (d.range_width > 0 and d.range_width % 16 == 0, "data.range_width",
         "must be a positive multiple of 16 (SqueezeSeg pools the width four times)", d.range_width),
        (0.0 < d.image_scale <= 4.0, "data.image_scale", "must lie in (0, 4]", d.image_scale),
        (d.synthetic_train_samples >= 0, "data.synthetic_train_samples", "must be >= 0", d.synthetic_train_samples),
        (d.synthetic_val_samples >= 0, "data.synthetic_val_samples", "must be >= 0", d.synthetic_val_samples),
        (0.0 <= d.flip_p <= 1.0, "data.flip_p", "is a probability: it must lie in [0, 1]", d.flip_p),
        (0.0 <= d.color_jitter < 1.0, "data.color_jitter", "must lie in [0, 1)", d.color_jitter),
        (d.num_workers >= 0, "data.num_workers", "must be >= 0", d.num_workers),
        (m.num_control_points >= 3, "model.num_control_points",
         "must be >= 3 (the spline's affine part needs three points)", m.num_control_points),
        (m.spline_order >= 1, "model.spline_order", "must be >= 1", m.spline_order),
        (m.crf_iterations >= 1, "model.crf_iterations", "must be >= 1 (switch the CRF off with model.crf=false)",
         m.crf_iterations),
        (0.0 <= m.dropout < 1.0, "model.dropout", "is a drop probability: it must lie in [0, 1)", m.dropout),
        (bool(m.fused_layers), "model.fused_layers", "must name at least one layer", m.fused_layers),
        (o.lr > 0 and math.isfinite(o.lr), "optim.lr", "must be a finite number > 0", o.lr),
        (0.0 <= o.momentum < 1.0, "optim.momentum", "must lie in [0, 1)", o.momentum),
        (len(o.betas) == 2 and all(0.0 <= b < 1.0 for b in o.betas), "optim.betas",
         "needs two values in [0, 1)", o.betas),
        (o.weight_decay >= 0, "optim.weight_decay", "must be >= 0", o.weight_decay),
        (o.lr_step >= 1, "optim.lr_step", "must be >= 1", o.lr_step),
        (0.0 < o.lr_gamma <= 1.0, "optim.lr_gamma", "must lie in (0, 1] (the factor every lr_step steps)",
         o.lr_gamma),
        (o.grad_clip >= 0, "optim.grad_clip", "must be >= 0 (0 disables clipping)", o.grad_clip),
        (len(cfg.loss.class_weights) == len(CLASS_NAMES), "loss.class_weights",
         f"needs {len(CLASS_NAMES)} values ({', '.join(CLASS_NAMES)})", cfg.loss.class_weights),
        (all(w > 0 and math.isfinite(w) for w in cfg.loss.class_weights), "loss.class_weights",
         "must all be finite and > 0", cfg.loss.class_weights),
        (cfg.loss.coefficient > 0 and math.isfinite(cfg.loss.coefficient), "loss.coefficient",
         "must be finite and > 0", cfg.loss.coefficient),
        (t.steps >= 0, "train.steps", "must be >= 0", t.steps),
        (t.batch_size >= 1, "train.batch_size", "must be >= 1", t.batch_size),
        (t.threads is None or t.threads >= 1, "train.threads", "must be >= 1 or null", t.threads),
        (t.log_every >= 1, "train.log_every", "must be >= 1", t.log_every),
        (t.eval_every_epochs >= 0, "train.eval_every_epochs", "must be >= 1, or 0 (only at the end)",
         t.eval_every_epochs),
        (t.checkpoint_every >= 1, "train.checkpoint_every", "must be >= 1", t.checkpoint_every),
        (t.max_time_s is None or t.max_time_s > 0, "train.max_time_s", "must be > 0 or null", t.max_time_s),
        (cfg.eval.batch_size >= 1, "eval.batch_size", "must be >= 1", cfg.eval.batch_size),
    ]  # fmt: skip
    for ok, key, rule, value in checks:
        if not ok:
            raise ConfigError(f"{key} {rule}, got {value!r}")
    _validate_variant(m.variant)
    _validate_sensor(cfg.data.sensor)


def _validate_sensor(sensor: str | dict[str, Any]) -> None:
    if isinstance(sensor, str):
        if sensor not in (*SENSOR_PRESETS, "fit"):
            raise ConfigError(f"data.sensor: {sensor!r} is not one of {', '.join(SENSOR_PRESETS)}, fit (or a table)")
        return
    unknown = sorted(set(sensor) - set(SENSOR_TABLE_KEYS))
    missing = [k for k in ("inclinations_deg", "heights_m") if k not in sensor]
    if unknown or missing:
        raise ConfigError(
            f"data.sensor: a table needs the keys inclinations_deg and heights_m (and optionally name, rings); "
            f"got {sorted(sensor)}"
        )


def _validate_variant(variant: str) -> None:
    """A registered model name or an importable path; the registry (and torch) is only imported for other names
    than the paper's, so that a bad name fails here, before anything runs."""
    if variant in PAPER_VARIANTS:
        return
    from fuseseg.models.registry import get_model

    try:
        get_model(variant)
    except ValueError as e:
        raise ConfigError(f"model.variant: {e}") from e


def changed_keys(before: Mapping[str, Any], after: Config | Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """The keys whose values differ between two configurations, ``{"optim.lr": (0.01, 0.02), ...}``.

    Args:
        before: a configuration mapping (e.g. the one stored in a checkpoint; missing keys count as defaults).
        after: a configuration or its mapping.
    """
    old = _merge(Config(), before, "", " (in the earlier configuration)")
    new = after if isinstance(after, Config) else _merge(Config(), after, "", "")
    out: dict[str, tuple[Any, Any]] = {}

    def walk(a: Any, b: Any, prefix: str) -> None:
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if dataclasses.is_dataclass(x):
                walk(x, y, f"{prefix}{f.name}.")
            elif x != y:
                out[f"{prefix}{f.name}"] = (x, y)

    walk(old, new, "")
    return out


def config_from_dict(values: Mapping[str, Any], where: str = "") -> Config:
    """Defaults with a (partial, nested) mapping applied; ``where`` names the source in error messages."""
    cfg = _merge(Config(), values, "", where)
    _validate(cfg)
    return cfg


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """The configuration as plain nested dicts and lists (YAML/JSON serialisable, loadable by ``config_from_dict``)."""
    return dataclasses.asdict(cfg)


def _read_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path} (packaged presets: {', '.join(PRESETS)})")
    text = path.read_text()
    try:
        if path.suffix.lower() == ".toml":
            import tomllib  # Python >= 3.11; TOML is optional on 3.10

            data = tomllib.loads(text)
        else:
            data = yaml.safe_load(text)
    except Exception as e:  # YAML and TOML raise their own error types; both mean "not a valid file"
        raise ConfigError(f"cannot parse {path}: {e}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of keys at the top level, got {type(data).__name__}")
    return data


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not of the form key=value (e.g. train.steps=100)")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override {text!r} has no key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: cannot parse the value ({e})") from e
    return key.split("."), value


def _resolve_file(config: str | Path) -> Path:
    text = str(config)
    if text in PRESETS:
        return preset_path(text)
    return Path(config)


def load_config(
    config: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
) -> Config:
    """Build a configuration: defaults, then ``base``, then the file ``config``, then ``key=value`` overrides.

    Args:
        config: a YAML (``.yaml``/``.yml``) or TOML (``.toml``) file, or a preset name of :data:`PRESETS`.
        overrides: ``"section.key=value"`` strings; the value is parsed as YAML (``true``, ``1e-3``, ``[1, 2]``).
        base: a mapping applied before the file (e.g. the configuration stored in a checkpoint).

    Raises:
        ConfigError: an unknown key, a value of the wrong type or out of its choices, an unreadable file.
    """
    cfg = Config()
    if base is not None:
        cfg = _merge(cfg, base, "", " (in the checkpoint's configuration)")
    if config is not None:
        path = _resolve_file(config)
        cfg = _merge(cfg, _read_file(path), "", f" (in {path})")
    for text in overrides:
        parts, value = _parse_override(text)
        nested: dict[str, Any] = {}
        node = nested
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
        cfg = _merge(cfg, nested, "", f" (in --set {text})")
    _validate(cfg)
    return cfg


# ------------------------------------------------------------------------------------------------- YAML dump
def _scalar(value: Any) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    return text.removesuffix("\n...").strip()


def dump_yaml(cfg: Config | None = None, header: str | None = None) -> str:
    """A complete YAML file of ``cfg`` (defaults when None) with every field's documentation as a comment."""
    cfg = cfg or Config()
    lines = [f"# {line}" if line else "#" for line in (header or _HEADER).splitlines()] + [""]

    def emit(obj: Any, indent: str) -> None:
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            doc = f.metadata.get("doc", "")
            choices = f.metadata.get("choices")
            if choices:
                doc += f" One of: {', '.join(map(str, choices))}."
            if dataclasses.is_dataclass(value):
                lines.append("")
                lines.extend(f"{indent}# {w}" for w in textwrap.wrap(doc, 110 - len(indent)))
                lines.append(f"{indent}{f.name}:")
                emit(value, indent + "  ")
            else:
                lines.extend(f"{indent}# {w}" for w in textwrap.wrap(doc, 110 - len(indent)))
                lines.append(f"{indent}{f.name}: {_scalar(value)}")

    emit(cfg, "")
    return "\n".join(lines) + "\n"


_HEADER = """fuseseg training configuration: every field, with the paper's defaults (docs/paper.md).
Generated by `fuseseg train --print-config`; a config file may hold only the keys it changes.
Override any key on the command line: fuseseg train --config FILE --set train.steps=100 --set model.variant=sqseg"""
