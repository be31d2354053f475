"""Checkpoints: safe to load, verified on load, written atomically, with everything a bit-exact resume needs.

A checkpoint holds the model's state dict (unwrapped from DDP), the optimiser, the learning-rate scheduler and
the AMP scaler, the position in training (step, epoch, batch within the epoch), the full configuration, and the
RNG states (torch CPU and CUDA, numpy, Python). It is a :mod:`fuseseg.engine.tensorfile` of kind
:data:`FORMAT`: tensors plus JSON metadata, loaded with torch's restricted (``weights_only``) unpickler, so a file
from elsewhere cannot run code, and checked against its sha256, so a damaged file is an error naming it. Weights
that are NaN or infinite are refused: such a model labels every point as its first class.

Writing is atomic (temporary file, fsync, rename), so an interrupted write (Ctrl-C, kill -9, a full disk) leaves
the previous checkpoint as it was.

Files of the first format (``fuseseg-checkpoint-v1``, plain pickles) are refused with the command that converts
them: :func:`convert_checkpoint` (``fuseseg convert-checkpoint OLD NEW``) reads them through the same restricted
unpickler, allowing only the numpy array types their RNG states need, so converting runs no code either.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fuseseg.config import WARP_KEYS, Config, ModelConfig
from fuseseg.engine.tensorfile import (
    ForeignFileError,
    TensorFileError,
    UnreadableFileError,
    UnsafeFileError,
    load_tensor_file,
    save_tensor_file,
)

__all__ = [
    "FORMAT",
    "LEGACY_FORMAT",
    "WARP_ONLY_KEYS",
    "CheckpointError",
    "capture_rng",
    "check_compatible",
    "check_finite_weights",
    "convert_checkpoint",
    "load_checkpoint",
    "model_from_checkpoint",
    "restore_rng",
    "save_checkpoint",
    "variant_of",
]

#: Format tag of every checkpoint written now.
FORMAT = "fuseseg-checkpoint-v2"
#: The earlier format: a plain pickle (numpy RNG states included), refused on load, convertible.
LEGACY_FORMAT = "fuseseg-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, damaged, unsafe, not a fuseseg checkpoint, or does not fit its use."""


def capture_rng() -> dict[str, Any]:
    """The state of every random generator a training step draws from."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng` (CUDA states only where CUDA is available)."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically as a verifiable, code-free checkpoint file.

    Returns:
        The path written.

    Raises:
        OutputError: the disk refused the write (the previous file at ``path`` is unchanged).
    """
    payload = {k: v for k, v in payload.items() if k != "format"}
    return save_tensor_file(path, payload, FORMAT)


def _legacy_globals() -> list[Any]:
    """What a v1 checkpoint's numpy RNG state needs from the unpickler (functions that only build arrays)."""
    multiarray = getattr(np, "_core", np.core).multiarray  # numpy 2 moved it; 1.x keeps np.core
    return [multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def _read_legacy(path: Path) -> dict[str, Any] | None:
    """A v1 checkpoint read through the restricted unpickler, or None when the file is not one."""
    try:
        with torch.serialization.safe_globals(_legacy_globals()):
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return None
    return data if isinstance(data, dict) and data.get("format") == LEGACY_FORMAT else None


def _legacy_message(path: Path) -> str:
    return (
        f"{path} is a {LEGACY_FORMAT} checkpoint (a plain pickle without checksum); convert it once with "
        f"`fuseseg convert-checkpoint {path} NEW.pt` (reads it without running code) and use NEW.pt"
    )


def check_finite_weights(state: dict[str, Any], path: str | Path) -> None:
    """Refuse a state dict holding NaN or infinite floating-point values (named with the first bad tensor)."""
    bad = [
        (k, int((~torch.isfinite(v)).sum()), v.numel())
        for k, v in state.items()
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    if bad:
        name, count, total = bad[0]
        more = f" and {len(bad) - 1} more tensors" if len(bad) > 1 else ""
        raise CheckpointError(
            f"checkpoint {path}: weight {name!r} holds {count} NaN / infinite values (of {total}){more}; such a "
            "model labels every point the same. The run diverged or the file was damaged: use an earlier checkpoint"
        )


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and verify a checkpoint.

    Raises:
        CheckpointError: the file is missing, truncated, damaged (checksum), unsafe (it would run code), a
            :data:`LEGACY_FORMAT` file (the message says how to convert it), not a fuseseg checkpoint, or its
            weights are not finite.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path} is a folder; give a checkpoint file (e.g. {path / 'last.pt'})")
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = load_tensor_file(path, FORMAT, map_location=map_location)
    except UnsafeFileError as error:
        if _read_legacy(path) is not None:
            raise CheckpointError(_legacy_message(path)) from None
        raise CheckpointError(f"refused checkpoint: {error}") from None
    except ForeignFileError:
        if _read_legacy(path) is not None:
            raise CheckpointError(_legacy_message(path)) from None
        raise CheckpointError(f"{path} is not a fuseseg checkpoint (expected format {FORMAT!r})") from None
    except UnreadableFileError as error:
        raise CheckpointError(
            f"{error}. Use an earlier checkpoint (writes are atomic, so last.pt of a run is never half-written)"
        ) from None
    except TensorFileError as error:
        raise CheckpointError(str(error)) from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} is not a fuseseg checkpoint (its payload is not a mapping)")
    for key in ("model", "variant", "config"):
        if key not in data:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}")
    check_finite_weights(data["model"], path)
    return {"format": FORMAT, **data}


def convert_checkpoint(source: str | Path, target: str | Path) -> Path:
    """Convert a :data:`LEGACY_FORMAT` checkpoint into the current format (no code of the old file runs).

    Raises:
        CheckpointError: ``source`` is not a v1 checkpoint, or ``target`` is ``source``.
    """
    source, target = Path(source), Path(target)
    if not source.is_file():
        raise CheckpointError(f"checkpoint not found: {source}")
    if target.resolve() == source.resolve():
        raise CheckpointError(f"convert into a new file, not over {source} (keep the original until NEW works)")
    data = _read_legacy(source)
    if data is None:
        raise CheckpointError(
            f"{source} is not a {LEGACY_FORMAT} checkpoint that can be read without running code; nothing converted"
        )
    for key in ("model", "variant", "config"):
        if key not in data:
            raise CheckpointError(f"checkpoint {source} lacks {key!r}; nothing converted")
    model = data["model"]
    data["model"] = dict(model)  # an OrderedDict with torch's module-version metadata: the tensors are what counts
    check_finite_weights(data["model"], source)
    save_checkpoint(target, data)
    load_checkpoint(target)  # the new file verifies
    return target


def variant_of(checkpoint: dict[str, Any]) -> str:
    """The model variant a checkpoint holds."""
    return str(checkpoint["variant"])


#: Model keys that only shape the parameter-free warp: an evaluation may change them (the miniature's Table 3 does).
WARP_ONLY_KEYS = ("num_control_points", "spline_order", *WARP_KEYS)


def check_compatible(checkpoint: dict[str, Any], cfg: Config, path: Path, warp_may_differ: bool = False) -> list[str]:
    """Refuse a checkpoint of another model than the configuration asks for.

    Args:
        checkpoint: a loaded checkpoint.
        cfg: the configuration that is to use it.
        path: its file, for the messages.
        warp_may_differ: accept other values of :data:`WARP_ONLY_KEYS` (the warp has no parameters, so the weights
            load either way): evaluating a model with another warp is an experiment, resuming its training is not.

    Returns:
        One line per accepted difference (empty when ``warp_may_differ`` is false or nothing differs).
    """
    stored = checkpoint["config"]["model"]
    if checkpoint["variant"] != cfg.model.variant:
        raise CheckpointError(
            f"checkpoint {path} holds a {checkpoint['variant']!r} model but the configuration asks for "
            f"{cfg.model.variant!r}: set model.variant={checkpoint['variant']} or start a new run (another out_dir)"
        )
    defaults = ModelConfig()
    notes = []
    for key in ("num_control_points", "spline_order", "crf", "crf_iterations", *WARP_KEYS):
        # A checkpoint written before a key existed was trained with its default (the warp options: the paper's).
        value = stored.get(key, getattr(defaults, key)) if key in WARP_KEYS else stored.get(key)
        wanted = getattr(cfg.model, key)
        if value == wanted:
            continue
        if warp_may_differ and key in WARP_ONLY_KEYS:
            notes.append(f"checkpoint {path} was trained with model.{key}={value!r}; using {wanted!r}")
            continue
        raise CheckpointError(
            f"checkpoint {path} was trained with model.{key}={value!r}, the configuration says {wanted!r}"
        )
    return notes


def model_from_checkpoint(
    checkpoint: dict[str, Any],
    cfg: Config,
    path: str | Path,
    device: str | torch.device = "cpu",
    *,
    warp_may_differ: bool = True,
) -> tuple[nn.Module, list[str]]:
    """The one way the application turns a loaded checkpoint into a model (evaluate, infer, rgb-lookup, demo).

    Args:
        checkpoint: from :func:`load_checkpoint`.
        cfg: the configuration to build (the checkpoint's, possibly with --set overrides on top).
        path: the checkpoint's file, for the messages.
        device: where the model goes.
        warp_may_differ: see :func:`check_compatible`.

    Returns:
        The model in eval mode on ``device``, and the accepted differences (one line each).

    Raises:
        CheckpointError: another variant or setting, or weights that do not fit the model.
    """
    from fuseseg.engine.modeling import build_from_config

    path = Path(path)
    notes = check_compatible(checkpoint, cfg, path, warp_may_differ=warp_may_differ)
    model = build_from_config(cfg.model)
    try:
        model.load_state_dict(checkpoint["model"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path} does not fit a {checkpoint['variant']} model: {e}") from e
    return model.to(device).eval(), notes
