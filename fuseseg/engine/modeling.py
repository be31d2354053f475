"""The model from a configuration, inputs from a batch, and the seeding/determinism switches of a run."""

from __future__ import annotations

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

__all__ = [
    "INPUT_KEYS",
    "amp_context",
    "amp_dtype",
    "build_from_config",
    "model_inputs",
    "seed_everything",
    "set_deterministic",
]

#: Batch keys the models read (``fuseseg.data.MODEL_INPUT_KEYS``) plus what the loss and metrics need.
INPUT_KEYS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")


def build_from_config(cfg: ModelConfig) -> nn.Module:
    """Build ``cfg.variant`` with its settings (FuseSeg-only settings are passed to the FuseSeg variants only).

    Without ``rgb_weights`` the MobileNetV2 branch starts from a random initialisation; the models warn about it,
    which a run configured that way asked for, so the warning is silenced here (the run's log records the
    setting).
    """
    from fuseseg.models import RandomInitWarning, build_model

    kwargs: dict[str, Any] = {"crf": cfg.crf, "crf_iterations": cfg.crf_iterations, "dropout": cfg.dropout}
    if cfg.variant in ("fuseseg", "fuseseg_rrgb"):
        kwargs.update(
            num_control_points=cfg.num_control_points,
            order=cfg.spline_order,
            rgb_weights=cfg.rgb_weights,
            warp_sampler=cfg.warp_sampler,
            warp_occlusion=cfg.warp_occlusion,
            warp_mode=cfg.warp_mode,
        )
    elif cfg.rgb_weights is not None:
        raise ValueError(f"model.rgb_weights is set but {cfg.variant} has no RGB branch")
    if cfg.rgb_weights is not None and not os.path.isfile(cfg.rgb_weights):
        raise FileNotFoundError(f"model.rgb_weights not found: {cfg.rgb_weights}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        return build_model(cfg.variant, **kwargs)


def model_inputs(batch: Mapping[str, Any], device: torch.device, model: nn.Module | None = None) -> dict[str, Tensor]:
    """The model's keyword arguments from a collated batch, moved to ``device``.

    Args:
        batch: a collated batch (:func:`fuseseg.data.collate`).
        device: where the model runs.
        model: the model (or its DistributedDataParallel wrapper) that takes them: a FuseSeg whose warp needs the
            frames' calibration (``model.warp_occlusion=drop``) gets the batch's ``calibration`` too. ``None``:
            the six tensors of the model contract only.
    """
    inputs = {k: batch[k].to(device, non_blocking=True) for k in INPUT_KEYS}
    inner = getattr(model, "module", model)  # DistributedDataParallel keeps the model as .module
    if getattr(inner, "needs_calibration", False):
        inputs["calibration"] = batch["calibration"].to(device, non_blocking=True)
    return inputs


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
