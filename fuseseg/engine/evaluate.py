"""Evaluation: IoU per class over a data set (SqueezeSeg's definition), all valid pixels and in-image pixels.

:func:`evaluate_model` runs a model over a data set and accumulates two confusion matrices in one pass: over all
valid pixels, and over the valid pixels whose point projects into the camera image (the paper's comparison with
RGB-only methods). Under torchrun every process takes every ``world_size``-th sample and the matrices are summed,
so each frame counts exactly once.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Subset

from fuseseg.engine.distributed import World, all_reduce_sum
from fuseseg.engine.metrics import ConfusionMatrix, in_image_mask, write_results
from fuseseg.engine.modeling import amp_context, model_inputs

__all__ = ["EvalResult", "evaluate_model", "report"]


class EvalResult(dict):
    """``{"all": ConfusionMatrix, "in_image": ConfusionMatrix, "frames": int, "ms_per_frame": float}``."""


def _loader(dataset: Dataset, batch_size: int, world: World, num_workers: int) -> DataLoader:
    from fuseseg.data import collate

    indices = list(range(world.rank, len(dataset), world.world_size))  # type: ignore[arg-type]
    return DataLoader(
        Subset(dataset, indices),
        batch_size=batch_size,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=collate,
        # A private generator: creating this loader must not draw from the global RNG that training uses.
        generator=torch.Generator(),
    )


@torch.no_grad()
def evaluate_model(
    model: nn.Module,
    dataset: Dataset,
    *,
    batch_size: int = 8,
    device: torch.device | None = None,
    world: World | None = None,
    amp: torch.dtype | None = None,
    num_workers: int = 0,
    progress: bool = False,
) -> EvalResult:
    """Predict every sample of ``dataset`` and accumulate the confusion matrices.

    Args:
        model: a segmentation model (put into eval mode here, restored afterwards).
        dataset: prepared samples (see :func:`fuseseg.engine.data.build_dataset`).
        batch_size: frames per forward pass.
        device: where to run (the model's device by default).
        world: the torchrun world (None: one process).
        amp: autocast dtype or None.
        num_workers: DataLoader workers.
        progress: show a progress bar.

    Returns:
        An :class:`EvalResult`.
    """
    world = world or World()
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    cm_all, cm_img = ConfusionMatrix(4), ConfusionMatrix(4)
    frames, seconds = 0, 0.0
    loader = _loader(dataset, batch_size, world, num_workers)
    if progress and world.is_main:
        from tqdm import tqdm

        loader = tqdm(loader, desc="evaluate", leave=False)  # type: ignore[assignment]
    try:
        for batch in loader:
            inputs = model_inputs(batch, device, model)
            start = time.perf_counter()
            with amp_context(amp, device):
                logits = model(**inputs)
            if not bool(torch.isfinite(logits).all()):  # argmax would call every pixel class 0: a silent score
                names = batch.get("name", [])
                raise ValueError(
                    f"the model's output holds NaN / infinite values on frames {list(names)[:4]}; no score computed"
                )
            pred = logits.argmax(1).cpu()
            seconds += time.perf_counter() - start
            labels, mask = batch["labels"], batch["mask"]
            cm_all.update(pred, labels, mask)
            inside = in_image_mask(batch["corr_range_xy"], batch["corr_mask"], tuple(mask.shape[-2:]))
            cm_img.update(pred, labels, mask & inside)
            frames += int(labels.shape[0])
    finally:
        model.train(was_training)
    assert cm_all.matrix is not None and cm_img.matrix is not None
    all_reduce_sum(cm_all.matrix, world)
    all_reduce_sum(cm_img.matrix, world)
    counts = torch.tensor([float(frames), seconds], dtype=torch.float64)
    all_reduce_sum(counts, world)
    frames_total = int(counts[0])
    return EvalResult(
        all=cm_all, in_image=cm_img, frames=frames_total, ms_per_frame=1000.0 * float(counts[1]) / max(frames_total, 1)
    )


def report(
    result: EvalResult, method: str, out_dir: str | Path | None, only_in_image: bool = False, stem: str = "eval"
) -> tuple[str, dict[str, Any]]:
    """The paper-style table (printed by the CLI) and its JSON; written to ``out_dir/<stem>.md|json`` if given.

    The table shows the in-image numbers when ``only_in_image``; the JSON always holds both.
    """
    key = "in_image" if only_in_image else "all"
    chosen = result[key].summary()
    other = result["in_image" if key == "all" else "all"].summary()
    row = {
        "method": method,
        "iou": chosen["iou"],
        "mean_iou": chosen["mean_iou"],
        "pixels": key,
        "frames": result["frames"],
        "eval_ms_per_frame": result["ms_per_frame"],
        "summary": chosen,
        "other_pixels": {"pixels": "in_image" if key == "all" else "all", **other},
    }
    title = f"IoU (%) over {'in-image' if only_in_image else 'all valid'} pixels of {result['frames']} frames"
    if out_dir is not None:
        table = write_results(out_dir, stem, [row], title)
    else:
        from fuseseg.engine.metrics import format_table

        table = format_table([row], title, runtime=False)
    return table, row
