"""``fuseseg demo``: the whole system on this machine with no data set, in under 10 minutes on 2 CPU cores.

Steps: generate a small synthetic train/val set (cached in ``OUT/cache``), train ``sqseg`` and ``fuseseg`` with
the ``demo`` preset (``fuseseg/configs/demo.yaml``), evaluate both on the validation scenes, print the comparison
table, write pictures, then run the geometry on the bundled real KITTI frames (:mod:`fuseseg.engine.geometry_demo`).

The budget is enforced, not hoped for: each training run gets a share of what is left of ``budget_min`` and stops
early (with a checkpoint, noted in the output) if the machine is slower than expected.

Output folder::

    OUT/comparison.md, comparison.json     the table (IoU per class, mean) of both models
    OUT/runs/{sqseg,fuseseg}/              checkpoints and metric logs of the two runs
    OUT/sample_<i>_range.png               range image, ground truth, sqseg and fuseseg predictions
    OUT/sample_<i>_camera.png              camera image with the control points, the RGB image warped into the
                                           range view, and fuseseg's prediction drawn on the image
    OUT/loss_curve.png                     training loss of both runs
    OUT/geometry/                          the geometry pictures of the real KITTI frames
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

__all__ = ["DEMO_VARIANTS", "quick_overrides", "run_demo"]

DEMO_VARIANTS = ("sqseg", "fuseseg")
# Fractions of the remaining budget: FuseSeg's step costs more than SqueezeSeg's (its MobileNetV2 branch).
_SHARE = {"sqseg": 0.4, "fuseseg": 1.0}
_WIDTH = 600  # pictures are enlarged to at least this width


def _say(text: str) -> None:
    print(text, flush=True)


def quick_overrides() -> list[str]:
    """``--set`` values of the ``demo`` preset's smoke size (``fuseseg demo --quick``): seconds, not results."""
    return [
        "data.synthetic_train_samples=4",
        "data.synthetic_val_samples=2",
        "data.range_width=32",
        "data.image_scale=0.125",
        "data.synthetic_options={azimuth_steps: 256}",
        "train.steps=2",
        "train.batch_size=2",
        "eval.batch_size=2",
        "train.threads=1",  # a smoke run is often one of several processes (CI): do not oversubscribe the cores
    ]


def _pictures(out: Path, cfg: Any, models: dict[str, torch.nn.Module], count: int = 2) -> list[Path]:
    from fuseseg.data import collate
    from fuseseg.engine import viz
    from fuseseg.engine.data import build_dataset
    from fuseseg.engine.modeling import model_inputs

    val = build_dataset(cfg.data, "val", train=False)
    written = []
    for i in range(min(count, len(val))):
        sample = val[i]
        batch = collate([sample])
        preds = {}
        with torch.no_grad():
            for name, model in models.items():
                preds[name] = model.eval()(**model_inputs(batch, torch.device("cpu"))).argmax(1)[0]
        mask = sample["mask"]
        # The miniature's small pictures are enlarged to a readable width: range images across only (their rows are
        # already repeated), camera images uniformly; nearest neighbour keeps the pixels crisp.
        cf = max(1, -(-_WIDTH // int(mask.shape[-1])))

        def wide(img: np.ndarray, cf: int = cf) -> np.ndarray:
            return viz.widen_columns(img, cf)

        rng = wide(viz.range_picture(sample["range_image"][3], mask))
        rows = [viz.caption(rng, "range image (near = red)")]
        rows.append(viz.caption(wide(viz.label_picture(sample["labels"], mask)), "ground truth"))
        for name, pred in preds.items():
            rows.append(viz.caption(wide(viz.label_picture(pred, mask)), f"prediction: {name}"))
        rows.append(viz.legend(rng.shape[1]))
        written.append(viz.save_png(out / f"sample_{i}_range.png", viz.stack(rows)))

        k = cfg.model.num_control_points
        warped, control = viz.warped_image_picture(sample, k)
        ctrl_range = viz.control_points_picture(rng, control * torch.tensor([float(cf), 1.0]))
        # The image positions of the control points: their correspondences.
        rxy = sample["corr_range_xy"]
        match = ((rxy[None] - control[:, None]).abs().sum(-1) == 0).float().argmax(1)
        camera = viz.points_on_image(sample["image"], sample["corr_image_xy"], sample["labels"].new_zeros(len(rxy)))
        for x, y in sample["corr_image_xy"][match].tolist():
            cv2.circle(camera, (int(x), int(y)), 3, (255, 255, 255), 1, cv2.LINE_AA)
        col = rxy.floor().long()
        fused = preds.get("fuseseg", next(iter(preds.values())))
        overlay = viz.points_on_image(sample["image"], sample["corr_image_xy"], fused[col[:, 1], col[:, 0]])
        rows = [
            viz.caption(
                viz.widen(camera, _WIDTH), f"camera image, projected points, the {len(control)} control points"
            ),
            viz.caption(ctrl_range, "the control points in the range image (farthest point sampling)"),
            viz.caption(wide(warped), "camera image warped into the range view by the order-1 spline"),
            viz.caption(viz.widen(overlay, _WIDTH), "fuseseg's prediction on the camera image"),
            viz.legend(_WIDTH),
        ]
        written.append(viz.save_png(out / f"sample_{i}_camera.png", viz.stack(rows)))
    return written


def _loss_curve(out: Path, runs: dict[str, Path]) -> Path:
    from fuseseg.engine import viz

    series = {}
    for name, run in runs.items():
        records = [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines() if line]
        series[name] = ([r["step"] for r in records], [r["loss"] for r in records])
    return viz.save_png(out / "loss_curve.png", viz.loss_curve(series, title="training loss (log scale)"))


def run_demo(out: str | Path = "demo_out", budget_min: float = 9.0, quick: bool = False) -> dict[str, Any]:
    """Run the demo; see the module docstring. Returns the evaluation rows and the wall time."""
    from fuseseg.config import load_config
    from fuseseg.engine.atomic import write_text
    from fuseseg.engine.checkpoint import load_checkpoint, model_from_checkpoint
    from fuseseg.engine.data import build_dataset
    from fuseseg.engine.evaluate import evaluate_model
    from fuseseg.engine.metrics import write_results
    from fuseseg.engine.trainer import Trainer

    started = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _say(
        f"fuseseg demo: trains sqseg and fuseseg on generated street scenes on the CPU and compares them.\n"
        f"It finishes in under 10 minutes on 2 CPU cores (measured: 4.5 min on 2 shared cores; each training run is "
        f"capped so that the whole demo stays within {budget_min:g} min). Output: {out.resolve()}"
    )
    overrides = [f"data.cache_dir={out / 'cache'}"] + (quick_overrides() if quick else [])
    base = load_config("demo", overrides)
    torch.set_num_threads(base.train.threads or torch.get_num_threads())

    d = base.data
    _say(f"[1/5] synthetic data: {d.synthetic_train_samples} training and {d.synthetic_val_samples} validation "
         f"scenes, range image 64 x {d.range_width}, image scale {d.image_scale:g}")  # fmt: skip
    build_dataset(base.data, "train", train=False)  # generates and caches once for both runs
    val = build_dataset(base.data, "val", train=False)
    _say(f"      ready after {time.perf_counter() - started:.0f} s")

    runs, models, rows = {}, {}, []
    for i, variant in enumerate(DEMO_VARIANTS):
        left = budget_min * 60 - (time.perf_counter() - started) - (25 if quick else 75)  # keep time for the rest
        limit = max(10.0, left * _SHARE[variant])
        run_dir = out / "runs" / variant
        cfg = load_config("demo", [*overrides, f"model.variant={variant}", f"train.out_dir={run_dir}",
                                   f"train.max_time_s={limit:.0f}"])  # fmt: skip
        t = cfg.train
        _say(f"[{2 + i}/5] training {variant}: {t.steps} steps of {t.batch_size} frames (at most {limit:.0f} s)")
        result = Trainer(cfg).fit()
        if result.status != "finished":
            _say(f"      stopped at step {result.step} ({result.status}): the machine is slower than budgeted")
        last = run_dir / "last.pt"
        model, _ = model_from_checkpoint(load_checkpoint(last), cfg, last)  # verified, runs no code
        models[variant], runs[variant] = model, run_dir
        ev = evaluate_model(model, val, batch_size=cfg.eval.batch_size)
        s = ev["all"].summary()
        rows.append({"method": variant, "iou": s["iou"], "mean_iou": s["mean_iou"], "steps": result.step,
                     "summary": s, "eval_ms_per_frame": ev["ms_per_frame"]})  # fmt: skip

    _say("[4/5] comparison on the validation scenes (IoU %, all valid pixels):")
    table = write_results(out, "comparison", rows, f"{len(val)} synthetic validation scenes")
    _say(table)
    pictures = _pictures(out, base, models)
    pictures.append(_loss_curve(out, runs))
    _say("      pictures: " + ", ".join(p.name for p in pictures))

    _say("[5/5] geometry on the bundled real KITTI frames")
    from fuseseg.engine import geometry_demo

    geometry = geometry_demo.run(out / "geometry")
    _say(f"      written to {out / 'geometry'}")
    wall = time.perf_counter() - started
    _say(f"fuseseg demo: done in {wall / 60:.1f} min")
    summary = {"rows": rows, "wall_s": wall, "geometry": geometry}
    write_text(out / "demo.json", json.dumps(summary, indent=2, default=str))  # atomic, as every output
    return summary
