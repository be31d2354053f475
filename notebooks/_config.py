"""The one place the notebooks read their sizes from, and where they save their figures.

``FUSESEG_NOTEBOOK_SCALE``:
    ``full`` (the default, what a reader runs; each notebook takes under 3 minutes on 2 CPU cores), ``small``
    (what CI runs through ``tests/test_notebooks.py``: the same cells on fewer control-point counts, fewer
    samples and fewer training steps, under ~40 s per notebook) or ``long`` (``full``, but notebook 03 trains
    400 steps instead of 80, about 10 minutes: long enough for the camera's effect to show).
``FUSESEG_NOTEBOOK_THREADS``:
    torch CPU threads (default 1). On a 2-core machine that others share, two threads are often several times
    *slower* than one (the OpenMP workers wait for a busy core); set 2 on a quiet machine.
``FUSESEG_FIGURES_DIR``:
    when set, :func:`save_figure` writes the notebooks' key figures there as PNGs (``scripts/make_figures.py``
    sets it to ``docs/figures``); when unset it does nothing, so running a notebook never writes into the
    repository.

Usage in a notebook (its working directory is ``notebooks/``)::

    from _config import SIZES, THREADS, save_figure
    torch.set_num_threads(THREADS)
"""

from __future__ import annotations

import dataclasses
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["FIGURES_DIR", "MAX_FIGURE_BYTES", "SCALE", "SIZES", "THREADS", "Sizes", "save_figure", "sizes_for"]

SCALES = ("small", "full", "long")
MAX_FIGURE_BYTES = 300_000  # docs/figures stay small enough for the repository


@dataclass(frozen=True)
class Sizes:
    """Every size a notebook depends on; ``full`` and ``small`` differ only here."""

    scale: str
    # 02_spline_warp: the control-point sweep and the spline orders
    control_point_counts: tuple[int, ...]
    spline_orders: tuple[int, ...]
    # 03_fuseseg: synthetic data, training and evaluation (on top of the training app's "demo" preset)
    train_samples: int
    val_samples: int
    train_steps: int
    batch_size: int
    # 04_plug_in_your_model
    plugin_train_samples: int
    plugin_train_steps: int


_SIZES = {
    "full": Sizes(
        scale="full",
        control_point_counts=(4, 8, 16, 24, 48, 96, 192, 384),
        spline_orders=(1, 2),
        train_samples=48,
        val_samples=8,
        train_steps=80,
        batch_size=4,
        plugin_train_samples=16,
        plugin_train_steps=60,
    ),
    "small": Sizes(
        scale="small",
        control_point_counts=(4, 48, 384),
        spline_orders=(1, 2),
        train_samples=4,
        val_samples=2,
        train_steps=3,
        batch_size=2,
        plugin_train_samples=2,
        plugin_train_steps=3,
    ),
}


_SIZES["long"] = dataclasses.replace(_SIZES["full"], scale="long", train_steps=400)


def sizes_for(scale: str) -> Sizes:
    """The sizes of ``scale`` (``"small"``, ``"full"`` or ``"long"``)."""
    if scale not in _SIZES:
        raise ValueError(f"FUSESEG_NOTEBOOK_SCALE must be one of {SCALES}, got {scale!r}")
    return _SIZES[scale]


SCALE = os.environ.get("FUSESEG_NOTEBOOK_SCALE", "full")
SIZES = sizes_for(SCALE)
THREADS = int(os.environ.get("FUSESEG_NOTEBOOK_THREADS", "1"))
FIGURES_DIR = Path(os.environ["FUSESEG_FIGURES_DIR"]) if os.environ.get("FUSESEG_FIGURES_DIR") else None


def save_figure(fig: Any, name: str, dpi: int = 100) -> Path | None:
    """Write ``fig`` (a matplotlib figure) to ``FIGURES_DIR/<name>.png`` if ``FUSESEG_FIGURES_DIR`` is set.

    A PNG that would exceed :data:`MAX_FIGURE_BYTES` is re-encoded with an adaptive 256-colour palette, then, if
    still too large, rendered at lower resolutions until it fits.

    Returns:
        the path written, or ``None`` when no figure folder is set.
    """
    if FIGURES_DIR is None:
        return None
    FIGURES_DIR.mkdir(parents=True, exist_ok=True)
    path = FIGURES_DIR / f"{name}.png"
    data = b""
    for resolution in (dpi, int(dpi * 0.8), int(dpi * 0.64), int(dpi * 0.5)):
        data = _png(fig, resolution, palette=False)
        if len(data) > MAX_FIGURE_BYTES:
            data = _png(fig, resolution, palette=True)
        if len(data) <= MAX_FIGURE_BYTES:
            break
    path.write_bytes(data)
    return path


def _png(fig: Any, dpi: int, palette: bool) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    if not palette:
        return buffer.getvalue()
    from PIL import Image  # matplotlib's own dependency

    buffer.seek(0)
    image = Image.open(buffer).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    out = io.BytesIO()
    image.save(out, format="png", optimize=True)
    return out.getvalue()
