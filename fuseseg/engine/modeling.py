"""The model from a configuration, inputs from a batch, and the seeding/determinism switches of a run."""

from __future__ import annotations

import dataclasses
import os
import random
import warnings
from collections.abc import Mapping
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from fuseseg.config import ModelConfig
from fuseseg.contract import MODEL_INPUT_KEYS

__all__ = [
    "INPUT_KEYS",
    "amp_context",
    "amp_dtype",
    "build_from_config",
    "model_inputs",
    "model_kwargs",
    "seed_everything",
    "set_deterministic",
]

#: The batch entries every model reads (``fuseseg.contract.MODEL_INPUT_KEYS``); a model names more in its
#: ``input_keys``.
INPUT_KEYS = MODEL_INPUT_KEYS

# ModelConfig key -> the constructor argument it sets, where the names differ.
_ARGUMENT = {"spline_order": "order"}
# Keys that are not constructor arguments.
_NOT_ARGUMENTS = ("variant", "options")


def model_kwargs(cfg: ModelConfig, accepted: tuple[str, ...]) -> dict[str, Any]:
    """The constructor arguments of ``cfg`` for a model taking ``accepted``: each key goes where it is taken.

    A key the model does not take may keep its default (``sqseg`` has no warp); a changed one is an error, so
    that a setting never goes silently unused.

    Raises:
        ValueError: a changed key the model does not take, naming it; ``model.options`` repeating a key.
    """
    defaults = ModelConfig()
    kwargs: dict[str, Any] = {}
    keys = {_ARGUMENT.get(f.name, f.name): f.name for f in dataclasses.fields(cfg) if f.name not in _NOT_ARGUMENTS}
    clash = sorted(set(cfg.options) & set(keys))
    if clash:
        raise ValueError(f"model.options sets {clash}: use the keys {', '.join(f'model.{keys[k]}' for k in clash)}")
    for f in dataclasses.fields(cfg):
        if f.name in _NOT_ARGUMENTS:
            continue
        argument, value = _ARGUMENT.get(f.name, f.name), getattr(cfg, f.name)
        if argument in accepted:
            kwargs[argument] = value
        elif value != getattr(defaults, f.name):
            raise ValueError(f"model.{f.name} is set to {value!r} but {cfg.variant} takes no {argument!r} argument")
    return {**kwargs, **cfg.options}


def build_from_config(cfg: ModelConfig) -> nn.Module:
    """Build ``cfg.variant`` (a registered name or an import path) with the settings it takes.

    Without ``rgb_weights`` the MobileNetV2 branch starts from a random initialisation; the models warn about it,
    which a run configured that way asked for, so the warning is silenced here (the run's log records the
    setting).
    """
    from fuseseg.models import RandomInitWarning, get_model

    entry = get_model(cfg.variant)
    kwargs = model_kwargs(cfg, entry.arguments)
    if cfg.rgb_weights is not None and not os.path.isfile(cfg.rgb_weights):
        raise FileNotFoundError(f"model.rgb_weights not found: {cfg.rgb_weights}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        return entry.build(**kwargs)


def model_inputs(batch: Mapping[str, Any], device: torch.device, model: nn.Module | None = None) -> dict[str, Tensor]:
    """The model's keyword arguments from a collated batch, moved to ``device``.

    Args:
        batch: a collated batch (:func:`fuseseg.data.collate`).
        device: where the model runs.
        model: the model (or its DistributedDataParallel wrapper) that takes them: the entries of its
            ``input_keys`` (e.g. the fusion keys its warp options need). ``None``: the six tensors of the model
            contract only.
    """
    inner = getattr(model, "module", model)  # DistributedDataParallel keeps the model as .module
    keys = getattr(inner, "input_keys", INPUT_KEYS)
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(f"the batch lacks {missing}, which {type(inner).__name__} reads")
    return {k: batch[k].to(device, non_blocking=True) for k in keys}


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy and Python's ``random``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def set_deterministic(enabled: bool) -> None:
    """Select deterministic kernels (bit-exact repeats on CPU; on CUDA as far as the kernels allow)."""
    if enabled:
        # cuBLAS needs this workspace setting for deterministic matmuls; it must be set before CUDA starts.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    # warn_only: an op without a deterministic CUDA kernel warns instead of stopping a long run.
    torch.use_deterministic_algorithms(enabled, warn_only=True)
    torch.backends.cudnn.deterministic = enabled
    torch.backends.cudnn.benchmark = not enabled


def amp_dtype(mode: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of ``train.amp`` on ``device``, None for full precision.

    ``auto`` is fp16 on CUDA and off on CPU (CPU autocast runs bf16 kernels that are slower than fp32 on most
    CPUs); ``fp16`` needs CUDA; ``bf16`` works on both where the hardware supports it.
    """
    if mode == "off":
        return None
    if mode == "auto":
        return torch.float16 if device.type == "cuda" else None
    if mode == "fp16":
        if device.type != "cuda":
            raise ValueError("train.amp=fp16 needs a CUDA device; use bf16 or off on the CPU")
        return torch.float16
    if mode == "bf16":
        if device.type == "cuda" and not torch.cuda.is_bf16_supported():
            raise ValueError("train.amp=bf16: this GPU does not support bfloat16")
        return torch.bfloat16
    raise ValueError(f"unknown amp mode {mode!r}")


def amp_context(dtype: torch.dtype | None, device: torch.device) -> AbstractContextManager[Any]:
    """``torch.autocast`` for ``dtype`` (or a no-op)."""
    if dtype is None:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)
