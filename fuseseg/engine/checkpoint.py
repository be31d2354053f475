"""Checkpoints: written atomically, validated on load, with everything a bit-exact resume needs.

A checkpoint is a ``torch.save`` dict with a format tag, the model's state dict (unwrapped from DDP), the
optimiser, the learning-rate scheduler and the AMP scaler, the position in training (step, epoch, batch within the
epoch), the full configuration, and the RNG states (torch CPU and CUDA, numpy, Python). Writing goes to a
temporary file in the same folder, is flushed to disk, then renamed over the target (``os.replace`` is atomic on
POSIX and Windows), so an interrupted write (Ctrl-C, a full disk, a killed job) leaves the previous checkpoint as
it was.
"""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "FORMAT",
    "CheckpointError",
    "capture_rng",
    "load_checkpoint",
    "restore_rng",
    "save_checkpoint",
    "variant_of",
]

#: Format tag stored in every checkpoint.
FORMAT = "fuseseg-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, not a fuseseg checkpoint, or does not match what is asked of it."""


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
    """Write ``payload`` (plus the format tag) to ``path`` atomically: temp file, fsync, rename.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save({"format": FORMAT, **payload}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        # Whatever stopped the write (KeyboardInterrupt included), the target is untouched; drop the partial file.
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and validate a checkpoint.

    Raises:
        CheckpointError: the file is missing, truncated or corrupt, or not a fuseseg checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        # weights_only=False: the payload holds numpy / Python RNG states; only load checkpoints you trust.
        data = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # torch raises RuntimeError / EOFError / UnpicklingError for damaged files
        size = path.stat().st_size
        raise CheckpointError(
            f"cannot read checkpoint {path} ({size} bytes): it is truncated or corrupt ({type(e).__name__}: {e}). "
            "Use an earlier checkpoint (writes are atomic, so last.pt of a run is never half-written)."
        ) from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a fuseseg checkpoint (expected format {FORMAT!r})")
    for key in ("model", "variant", "config"):
        if key not in data:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}")
    return data


def variant_of(checkpoint: dict[str, Any]) -> str:
    """The model variant a checkpoint holds."""
    return str(checkpoint["variant"])
