"""FuseSeg with and without ``model.rgb_crop``, 3 seeds paired, on the synthetic scenes of the ``miniature`` preset.

What it runs (the ``fuseseg`` command line and :mod:`run_miniature`'s helpers):

1. Generates the synthetic train/val scenes once (the cache ``experiments/work/cache`` that ``run_miniature.py``
   shares).
2. Trains ``fuseseg`` with ``model.rgb_crop=false`` and ``model.rgb_crop=true`` for every seed (same seed, same
   initialisation, data order and augmentation draws in both arms; all six at once, one torch thread each).
   The crop's margin is ``--margin`` (default 0, not the model's 64): the miniature's camera image is at 1/2
   scale (188 x 621) and the LiDAR reaches its rows 53-58 and below, so a 64-pixel margin reaches row 0 and the
   crop would never be taken. With margin 0 the box starts at row 32 (32 of 188 rows cut) and keeps only ~22
   image pixels, 0.7 stride-32 feature pixels, above the highest sampled position: in feature pixels about what
   the full-scale KITTI crop keeps with a margin of 0-16, a harder case than its default 64 (2-3 feature pixels).
3. Evaluates every final checkpoint on the validation scenes as trained, and the crop-off checkpoints once more
   with the crop switched on at test time only (what the crop does to a model trained without it).
4. Writes ``experiments/rgb_crop.md`` and ``rgb_crop.json``: per-seed IoU, mean ± std over the seeds and the
   paired difference (crop on - crop off, per seed, then mean ± std).

Usage::

    nice -n 15 .venv/bin/python experiments/run_rgb_crop.py > experiments/work/rgb_crop.log 2>&1 &
    .venv/bin/python experiments/run_rgb_crop.py --quick      # a smoke run of the whole pipeline (a minute)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_miniature import QUICK, ROOT, WORK, evaluate_run, fuseseg_cmd, log, mean_std, run_parallel

CLASSES = ("car", "pedestrian", "cyclist")
ARMS = {"off": "false", "on": "true"}
PRESET_STEPS = 250  # fuseseg/configs/miniature.yaml's train.steps


def iou_row(summary: dict[str, Any]) -> list[float]:
    """``[car, pedestrian, cyclist, mean]`` IoU in % of an evaluation summary."""
    return [100 * (summary["iou"][c] or 0.0) for c in CLASSES] + [100 * summary["mean_iou"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0,1,2", help="training seeds")
    parser.add_argument("--parallel", type=int, default=6, help="training runs at a time")
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: the preset's 250)")
    parser.add_argument("--margin", type=int, default=0, help="rgb_crop_margin of both arms (image pixels)")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run of the whole pipeline")
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "rgb_crop.md")
    parser.add_argument("--resume", action="store_true", help="continue each training from its last.pt")
    parser.add_argument(
        "--evaluate-only", action="store_true", help="evaluate the runs' latest checkpoints (last.pt) without training"
    )
    args = parser.parse_args()
    started = time.perf_counter()
    seeds = [int(s) for s in args.seeds.split(",")]
    from fuseseg.config import load_config
    from fuseseg.engine.data import build_dataset

    tag = "rgb_crop_quick" if args.quick else "rgb_crop"
    work = WORK / tag
    # Validation only at the end (train.eval_every_epochs=0): the final checkpoint is what is compared, and
    # evaluating does not touch the training's random streams.
    common = [f"data.cache_dir={WORK / 'cache'}", "train.threads=1", "train.progress=false"]
    common.append("train.eval_every_epochs=0")
    common += QUICK if args.quick else []
    if args.steps:  # fewer steps: the learning-rate schedule shrinks with them (as many halvings as the preset's)
        preset = load_config("miniature")
        lr_step = max(1, round(preset.optim.lr_step * args.steps / preset.train.steps))
        common += [f"train.steps={args.steps}", f"optim.lr_step={lr_step}"]
    common.append(f"model.options={{rgb_crop_margin: {args.margin}}}")
    torch.set_num_threads(1)

    cfg = load_config("miniature", common)
    log(f"data: {cfg.data.synthetic_train_samples} + {cfg.data.synthetic_val_samples} scenes")
    build_dataset(cfg.data, "train", train=False)
    build_dataset(cfg.data, "val", train=False)

    jobs = []
    for seed in seeds:
        for arm, value in ARMS.items():
            name = f"fuseseg_crop_{arm}_s{seed}"
            sets = [*common, f"seed={seed}", "model.variant=fuseseg", f"model.rgb_crop={value}"]
            sets.append(f"train.out_dir={work / 'runs' / name}")
            argv = fuseseg_cmd("train", "--config", "miniature", *[a for s in sets for a in ("--set", s)])
            jobs.append((name, [*argv, "--resume"] if args.resume else argv))
    if not args.evaluate_only:
        log(f"{len(jobs)} training runs, {args.parallel} at a time")
        run_parallel(jobs, args.parallel, work / "logs")

    # results[arm][seed]: "off" / "on" as trained; "off_test_crop": the crop-off checkpoint run with the crop.
    results: dict[str, dict[int, Any]] = {"off": {}, "on": {}, "off_test_crop": {}}
    for seed in seeds:
        for arm in ARMS:
            results[arm][seed] = evaluate_run(work / "runs" / f"fuseseg_crop_{arm}_s{seed}", common)
        off_run = work / "runs" / f"fuseseg_crop_off_s{seed}"
        results["off_test_crop"][seed] = evaluate_run(off_run, [*common, "model.rgb_crop=true"])
        log("seed {}: mean IoU off {:.1f}, on {:.1f}, off with the crop at test {:.1f}".format(
            seed, *(100 * results[k][seed]["all"]["mean_iou"] for k in results)))  # fmt: skip

    wall = time.perf_counter() - started
    command = "nice -n 15 .venv/bin/python experiments/run_rgb_crop.py" + "".join(
        f" --{k}" + (f" {v}" if v != "" else "")
        for k, v in (("seeds", args.seeds if args.seeds != "0,1,2" else None), ("steps", args.steps),
                     ("margin", args.margin if args.margin else None),
                     ("resume", "" if args.resume else None), ("evaluate-only", "" if args.evaluate_only else None))
        if v is not None
    )  # fmt: skip
    report, summary = write_report(command, cfg, seeds, results, wall, args.margin, args.evaluate_only, args.resume)
    out = args.out if not args.quick else work / "rgb_crop.md"
    out.write_text(report)
    payload = {"command": command, "seeds": seeds, "steps": cfg.train.steps, "margin": args.margin}
    payload.update(summary=summary, wall_s=wall)
    out.with_suffix(".json").write_text(json.dumps({**payload, "results": results}, indent=2, default=str))
    log(f"written {out} after {wall / 60:.1f} min")


def write_report(
    command: str,
    cfg: Any,
    seeds: list[int],
    results: dict[str, dict[int, Any]],
    wall: float,
    margin: int,
    evaluate_only: bool = False,
    resume: bool = False,
) -> tuple[str, dict[str, Any]]:
    d = cfg.data
    labels = {
        "off": "crop off",
        "on": "crop on",
        "off_test_crop": "crop off in training, on at test",
    }
    lines = [
        "# FuseSeg's RGB crop (`model.rgb_crop`): 3 seeds, paired",
        "",
        f"Made by `{command}` ({'evaluation' if evaluate_only else 'wall'} time {wall / 60:.0f} min on 2 shared CPU "
        "cores; code as of this file's commit), "
        f"preset `fuseseg/configs/miniature.yaml`: {d.synthetic_train_samples} training / {d.synthetic_val_samples} "
        f"validation synthetic scenes, range image 64 x {d.range_width}, camera image at {d.image_scale:g} scale, no "
        f"CRF, AdamW {cfg.optim.lr:g} halved every {cfg.optim.lr_step} steps, {cfg.train.steps} steps of "
        f"{cfg.train.batch_size} frames, MobileNetV2 from random weights. Each seed trains both arms with the same "
        "initialisation, data order, dropout and augmentation draws; only `model.rgb_crop` differs. IoU in % over "
        "all valid pixels of the validation scenes. The third arm evaluates the crop-off checkpoints with the crop "
        "switched on at test time only.",
        "",
        f"The crop's margin is {margin} image pixels (`model.options={{rgb_crop_margin: {margin}}}`, in both arms). "
        "At the miniature's 1/2-scale image (188 x 621) the LiDAR reaches rows 53-58 and below, so the model's "
        "default margin of 64 pixels reaches row 0 and the crop would never be taken; with margin 0 the box starts "
        "at row 32 and keeps about 22 pixels (0.7 stride-32 feature pixels) above the highest sampled position, "
        "in feature pixels about what the full-scale KITTI crop keeps with a margin of 0-16 (its default 64 keeps "
        "2-3): a harder case than the default.",
        "",
    ]
    if resume or evaluate_only:
        lines += [
            "The trainings ran in more than one invocation: "
            + ("each continued from its own last checkpoint (`--resume`; with `train.deterministic` a resume is "
               "bit-exact on the CPU). " if resume
               else "")
            + ("This file evaluates the runs' final checkpoints (`--evaluate-only`)." if evaluate_only else ""),
            "",
        ]  # fmt: skip
    if cfg.train.steps != PRESET_STEPS:
        lines += [
            f"**Shortened**: {cfg.train.steps} steps instead of the preset's {PRESET_STEPS} (the learning rate halved "
            f"every {cfg.optim.lr_step} steps, as many halvings as the preset's): six trainings of {PRESET_STEPS} "
            "steps did not fit the CPU time available on the shared machine. The models are less trained than "
            "`miniature.md`'s, so their IoU is not comparable with that table's; the paired difference is what "
            "this table is for.",
            "",
        ]
    steps = sorted({r["step"] for arm in results.values() for r in arm.values()})
    if steps != [cfg.train.steps]:
        lines += [
            f"**Stopped early**: the trainings were stopped at their last checkpoint (steps {steps} of "
            f"{cfg.train.steps}; column `step`) because the shared CPU could not finish them in time; both arms of a "
            "seed are compared at the step given.",
            "",
        ]
    lines += [
        "## Per seed",
        "",
        "| arm | seed | step | car | ped | cyc | avg |",
        "|---|---|---|---|---|---|---|",
    ]
    rows = {arm: {s: iou_row(results[arm][s]["all"]) for s in seeds} for arm in results}
    for arm in results:
        for s in seeds:
            cells = " | ".join(f"{v:.1f}" for v in rows[arm][s])
            lines.append(f"| {labels[arm]} | {s} | {results[arm][s]['step']} | {cells} |")
    lines += ["", "## Mean ± std over the seeds, and the paired difference", "",
              "| | car | ped | cyc | avg |", "|---|---|---|---|---|"]  # fmt: skip
    summary: dict[str, Any] = {}
    for arm in results:
        stats = [mean_std([rows[arm][s][i] for s in seeds]) for i in range(4)]
        summary[arm] = stats
        lines.append(f"| {labels[arm]} | " + " | ".join(f"{m:.1f} ± {sd:.1f}" for m, sd in stats) + " |")
    for arm in ("on", "off_test_crop"):
        diffs = [[rows[arm][s][i] - rows["off"][s][i] for s in seeds] for i in range(4)]
        stats = [mean_std(d) for d in diffs]
        summary[f"{arm}_minus_off"] = {"mean_std": stats, "per_seed": diffs}
        lines.append(f"| {labels[arm]} - crop off (paired) | " + " | ".join(f"{m:+.2f} ± {sd:.2f}" for m, sd in stats)
                     + " |")  # fmt: skip
    m, sd = summary["on_minus_off"]["mean_std"][3]
    noise = summary["off"][3][1]
    se = sd / len(seeds) ** 0.5
    within = abs(m) <= noise and abs(m) <= 2 * se if len(seeds) > 1 else False
    loss = m < -noise and m + 2 * se < 0  # worse by more than the seeds' spread, and consistently so
    summary["within_seed_noise"] = within
    summary["loss_beyond_seed_noise"] = loss
    class_losses = []  # the same one-sided rule per class
    for i, name in enumerate(CLASSES):
        cm, csd = summary["on_minus_off"]["mean_std"][i]
        if cm < -summary["off"][i][1] and cm + 2 * csd / len(seeds) ** 0.5 < 0:
            class_losses.append(f"{name} {cm:+.2f} ± {csd:.2f}")
    summary["class_losses_beyond_seed_noise"] = class_losses
    lines += [
        "",
        f"Mean IoU, crop on - crop off: {m:+.2f} ± {sd:.2f} points (per seed: "
        + ", ".join(f"{x:+.2f}" for x in summary["on_minus_off"]["per_seed"][3])
        + f"); the seed standard deviation of the crop-off arm is {noise:.2f} points. "
        f"Within seed noise (|mean difference| <= the crop-off seeds' std and <= 2 standard errors of the paired "
        f"difference, {2 * se:.2f}): **{'yes' if within else 'no'}**. A loss beyond seed noise (the crop worse by "
        f"more than that std, and the paired difference's mean + 2 standard errors below 0): "
        f"**{'yes' if loss else 'no'}**. Classes with such a loss (same rule per class): "
        f"**{', '.join(class_losses) if class_losses else 'none'}**.",
        "",
    ]
    return "\n".join(lines) + "\n", summary


if __name__ == "__main__":
    main()
