"""The paper's experiments in miniature, on synthetic scenes, on 2 CPU cores: Table 1, Table 3, RGB-only comparison.

What it runs (all through the ``fuseseg`` command line or its engine, with the ``miniature`` preset):

1. Generates the synthetic train/val scenes once (cached in ``experiments/work/cache``).
2. Table 1: trains ``sqseg``, ``sqseg_rgb``, ``fuseseg_rrgb`` and ``fuseseg`` for every seed (two runs at a time,
   one torch thread each), then evaluates each final checkpoint on the validation scenes (all valid pixels and
   in-image pixels).
3. Table 3: evaluates every ``fuseseg`` checkpoint with 4 ... 384 control points. The warp has no parameters, so a
   model trained with 48 points runs with any count; the miniature does not retrain per count (six more trainings
   per seed would not fit the time budget), which the table says.
4. RGB-only comparison: oracle class masks of the validation images (``synthetic_masks.py``, per pixel and at
   1/8 resolution) labelled onto the points by ``fuseseg rgb-lookup``, against the trained models on the same
   in-image pixels.
5. Latency with ``fuseseg bench`` at the miniature's size and at the paper's (64 x 512, full image, CRF).
6. Writes ``experiments/miniature.md`` (and ``miniature.json``) with the command that made them.

Usage::

    nohup .venv/bin/python experiments/run_miniature.py > experiments/work/miniature.log 2>&1 &
    .venv/bin/python experiments/run_miniature.py --quick      # a smoke run of the whole pipeline (minutes)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

from fuseseg.contract import PAPER_VARIANTS as VARIANTS

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "experiments" / "work"
CONTROL_POINTS = (4, 24, 48, 96, 192, 384)
PAPER_TABLE1 = {  # paper: KITTI IoU %, runtime on a GTX 1080 Ti
    "fuseseg": (71.1, 36.8, 36.0, 48.0, 20),
    "fuseseg_rrgb": (67.4, 23.4, 31.2, 40.7, 20),
    "sqseg": (67.2, 20.2, 24.1, 37.2, 9),
    "sqseg_rgb": (63.7, 18.8, 22.8, 35.1, 13),
}
PAPER_TABLE3 = {4: (45.6, 19), 24: (47.7, 19), 48: (48.0, 20), 96: (46.8, None), 192: (47.2, 22), 384: (47.7, 26)}
QUICK = [
    "data.synthetic_train_samples=4",
    "data.synthetic_val_samples=2",
    "data.range_width=32",
    "data.image_scale=0.125",
    "train.steps=2",
    "train.batch_size=2",
    "eval.batch_size=2",
]


def log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)


def fuseseg_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "fuseseg", *args]


def run_parallel(jobs: list[tuple[str, list[str]]], parallel: int, logs: Path) -> None:
    """Run ``(name, argv)`` jobs, ``parallel`` at a time, each with one torch thread; logs to ``logs/<name>.log``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    logs.mkdir(parents=True, exist_ok=True)
    pending, running = list(jobs), []
    while pending or running:
        while pending and len(running) < parallel:
            name, argv = pending.pop(0)
            handle = (logs / f"{name}.log").open("w")
            running.append((name, subprocess.Popen(argv, stdout=handle, stderr=subprocess.STDOUT, env=env), handle))
            log(f"started {name}")
        time.sleep(2)
        for item in list(running):
            name, proc, handle = item
            if proc.poll() is not None:
                handle.close()
                running.remove(item)
                log(f"finished {name} (exit {proc.returncode})")
                if proc.returncode != 0:
                    raise SystemExit(f"{name} failed: see {logs / f'{name}.log'}")


def evaluate_run(run: Path, overrides: list[str], control_points: tuple[int, ...] = ()) -> dict[str, Any]:
    """All-pixel and in-image IoU of a run's final checkpoint (and, for fuseseg, per control-point count)."""
    from fuseseg.config import load_config
    from fuseseg.engine.checkpoint import load_checkpoint
    from fuseseg.engine.data import build_dataset
    from fuseseg.engine.evaluate import evaluate_model
    from fuseseg.engine.modeling import build_from_config

    ckpt = load_checkpoint(run / "last.pt")
    cfg = load_config(overrides=overrides, base=ckpt["config"])
    val = build_dataset(cfg.data, "val", train=False)
    out: dict[str, Any] = {"step": ckpt["step"]}
    for k in (None, *control_points):
        mcfg = cfg.model if k is None else type(cfg.model)(**{**vars(cfg.model), "num_control_points": k})
        model = build_from_config(mcfg)
        model.load_state_dict(ckpt["model"])  # the warp has no parameters: any control-point count loads
        result = evaluate_model(model, val, batch_size=cfg.eval.batch_size)
        entry = {"all": result["all"].summary(), "in_image": result["in_image"].summary()}
        if k is None:
            out.update(entry)
        else:
            out.setdefault("control_points", {})[k] = entry
    return out


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def fmt(values: list[float]) -> str:
    m, s = mean_std([100 * v for v in values])
    return f"{m:.1f} ± {s:.1f}"


def bench(name: str, args: list[str], logs: Path) -> dict[str, Any]:
    out = WORK / name
    cmd = fuseseg_cmd("bench", *args, "--out", str(out))
    log(" ".join(cmd[2:]))
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    with (logs / f"{name}.log").open("w") as handle:
        subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, check=True)
    return json.loads((out / "bench.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0,1,2", help="training seeds")
    parser.add_argument("--parallel", type=int, default=2, help="training runs at a time")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run of the whole pipeline")
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "miniature.md")
    args = parser.parse_args()
    started = time.perf_counter()
    seeds = [int(s) for s in args.seeds.split(",")]
    tag = "quick" if args.quick else "miniature"
    work = WORK / tag
    cache = WORK / "cache"
    logs = work / "logs"
    common = [f"data.cache_dir={cache}", "train.threads=1", "train.progress=false", *(QUICK if args.quick else [])]
    torch.set_num_threads(1)

    from fuseseg.config import load_config
    from fuseseg.engine.data import build_dataset

    cfg = load_config("miniature", common)
    log(f"data: {cfg.data.synthetic_train_samples} + {cfg.data.synthetic_val_samples} scenes -> {cache}")
    build_dataset(cfg.data, "train", train=False)
    build_dataset(cfg.data, "val", train=False)

    jobs = []
    for seed in seeds:
        for variant in ("fuseseg", "sqseg", "fuseseg_rrgb", "sqseg_rgb"):  # heavy and light runs interleaved
            name = f"{variant}_s{seed}"
            sets = [*common, f"seed={seed}", f"model.variant={variant}", f"train.out_dir={work / 'runs' / name}"]
            jobs.append((name, fuseseg_cmd("train", "--config", "miniature", *[a for s in sets for a in ("--set", s)])))
    log(f"{len(jobs)} training runs, {args.parallel} at a time")
    run_parallel(jobs, args.parallel, logs)

    results: dict[str, dict[int, Any]] = {v: {} for v in VARIANTS}
    for seed in seeds:
        for variant in VARIANTS:
            counts = CONTROL_POINTS if variant == "fuseseg" else ()
            results[variant][seed] = evaluate_run(work / "runs" / f"{variant}_s{seed}", common, counts)
            log(f"evaluated {variant} seed {seed}: mean IoU {100 * results[variant][seed]['all']['mean_iou']:.1f}")

    masks = {"oracle per-pixel mask": work / "masks_oracle", "oracle mask at 1/8 resolution": work / "masks_stride8"}
    lookup = {}
    for (label, folder), factor in zip(masks.items(), (1, 8)):
        subprocess.run([sys.executable, str(ROOT / "experiments" / "synthetic_masks.py"), "--config", "miniature",
                        *[a for s in common for a in ("--set", s)], "--factor", str(factor), "--out", str(folder)],
                       check=True)  # fmt: skip
        out = work / f"lookup_{factor}"
        cmd = fuseseg_cmd("rgb-lookup", "--masks", str(folder), "--config", "miniature", "--out", str(out),
                          *[a for s in common for a in ("--set", s)])  # fmt: skip
        subprocess.run(cmd, check=True, capture_output=True)
        lookup[label] = json.loads((out / "rgb_lookup.json").read_text())["rows"][0]["summary"]
        log(f"RGB lookup ({label}): mean IoU {100 * lookup[label]['mean_iou']:.1f}")

    if args.quick:
        mini_args = ["--range-width", "32", "--image-scale", "0.125", "--repeats", "1", "--warmup", "0"]
        full_args = ["--range-width", "32", "--image-scale", "0.125", "--repeats", "1", "--warmup", "0"]
    else:
        mini_args = ["--range-width", "128", "--image-scale", "0.5", "--no-crf", "--repeats", "10", "--warmup", "2"]
        full_args = ["--repeats", "7", "--warmup", "1"]
    bench_mini = bench(f"{tag}_bench_small", [*mini_args, "--threads", "1"], logs)
    bench_full = bench(f"{tag}_bench_full", [*full_args, "--threads", "2"], logs)

    wall = time.perf_counter() - started
    report = write_report(args, cfg, seeds, results, lookup, bench_mini, bench_full, wall)
    out = args.out if not args.quick else work / "miniature.md"
    out.write_text(report)
    out.with_suffix(".json").write_text(json.dumps(
        {"seeds": seeds, "results": results, "rgb_lookup": lookup, "bench_small": bench_mini, "bench_full": bench_full,
         "wall_s": wall}, indent=2, default=str))  # fmt: skip
    log(f"written {out} after {wall / 60:.1f} min")


def _ms(bench_json: dict[str, Any], method: str) -> float | None:
    for row in bench_json["rows"]:
        if row["method"] == method:
            return float(row["median_ms"])
    return None


def write_report(
    args: argparse.Namespace,
    cfg: Any,
    seeds: list[int],
    results: dict[str, dict[int, Any]],
    lookup: dict[str, Any],
    bench_small: dict[str, Any],
    bench_full: dict[str, Any],
    wall: float,
) -> str:
    names = {"sqseg": "SqSeg w/o RGB", "sqseg_rgb": "SqSeg w/ RGB", "fuseseg_rrgb": "FuseSeg R-RGB"}
    names["fuseseg"] = "FuseSeg"
    classes = ("car", "pedestrian", "cyclist")
    d = cfg.data
    cmd = "python experiments/run_miniature.py" + (f" --seeds {args.seeds}" if args.seeds != "0,1,2" else "")
    lines = [
        "# FuseSeg experiments in miniature (synthetic scenes, 2 CPU cores)",
        "",
        f"Made by `{cmd}` (wall time {wall / 60:.0f} min on 2 shared CPU cores; code as of this file's commit), preset "
        "`fuseseg/configs/miniature.yaml`: "
        f"{d.synthetic_train_samples} training / {d.synthetic_val_samples} validation synthetic scenes, range image "
        f"64 x {d.range_width}, camera image at {d.image_scale:g} scale, no CRF, AdamW {cfg.optim.lr:g} halved every "
        f"{cfg.optim.lr_step} steps, {cfg.train.steps} steps of {cfg.train.batch_size} frames, MobileNetV2 from "
        f"random weights. Seeds {', '.join(map(str, seeds))} (initialisation, data order, dropout, augmentation; "
        "the scenes are the same). IoU in % over all valid pixels of the validation scenes, accumulated over the "
        "split; mean ± standard deviation over the seeds. Paper columns: KITTI, GTX 1080 Ti (docs/paper.md).",
        "",
        "## Table 1: the four variants",
        "",
        "| method | car | ped | cyc | avg | avg per seed | ms (64x128, CPU 1 thread) | ms (64x512, CPU 2 threads) "
        "| paper car / ped / cyc / avg | paper ms |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for variant in ("fuseseg", "fuseseg_rrgb", "sqseg", "sqseg_rgb"):
        runs = [results[variant][s] for s in seeds]
        cells = [fmt([r["all"]["iou"][c] or 0.0 for r in runs]) for c in classes]
        cells.append(fmt([r["all"]["mean_iou"] for r in runs]))
        cells.append(", ".join(f"{100 * r['all']['mean_iou']:.1f}" for r in runs))
        small, full = _ms(bench_small, variant), _ms(bench_full, variant)
        cells += [f"{small:.0f}" if small else "-", f"{full:.0f}" if full else "-"]
        p = PAPER_TABLE1[variant]
        cells += [f"{p[0]} / {p[1]} / {p[2]} / {p[3]}", str(p[4])]
        lines.append(f"| {names[variant]} | " + " | ".join(cells) + " |")
    fs = [results["fuseseg"][s]["all"]["mean_iou"] for s in seeds]
    sq = [results["sqseg"][s]["all"]["mean_iou"] for s in seeds]
    diffs = [a - b for a, b in zip(fs, sq)]
    m, s = mean_std([100 * x for x in diffs])
    lines += [
        "",
        f"FuseSeg - SqSeg w/o RGB, mean IoU: {m:+.1f} ± {s:.1f} points (per seed: "
        + ", ".join(f"{100 * x:+.1f}" for x in diffs)
        + ").",
        "",
        "## Table 3: number of control points",
        "",
        "The FuseSeg checkpoints of Table 1 (trained with 48 control points) evaluated with each count; the warp has "
        "no parameters, so this measures how the warp's accuracy at test time affects the segmentation, not a "
        "retraining per count as in the paper.",
        "",
        "| control points | car | ped | cyc | avg | ms (64x128, CPU 1 thread) | ms (64x512, CPU 2 threads) "
        "| paper avg | paper ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for k in CONTROL_POINTS:
        runs = [results["fuseseg"][s]["control_points"][k]["all"] for s in seeds]
        cells = [fmt([r["iou"][c] or 0.0 for r in runs]) for c in classes] + [fmt([r["mean_iou"] for r in runs])]
        small = _ms(bench_small, f"fuseseg, {k} control points")
        full = _ms(bench_full, f"fuseseg, {k} control points")
        cells += [f"{small:.0f}" if small else "-", f"{full:.0f}" if full else "-"]
        pa, pm = PAPER_TABLE3[k]
        cells += [str(pa), str(pm) if pm else "-"]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## RGB-only comparison (in-image pixels only)",
        "",
        "Points labelled by a class mask of the camera image at their projection (`fuseseg rgb-lookup`), against the "
        "trained models on the same pixels (valid range pixels whose point projects into the image). No image "
        "segmenter is trained in the miniature: the masks are the renderer's true classes (an oracle: perfect "
        "classification), per pixel or at 1/8 resolution (the boundaries of a stride-8 network). The lookup's "
        "errors are then those of the geometry alone (LiDAR-camera parallax, boundaries). Paper: DeepLabv3+ "
        "MobileNetV2 43.6 avg (95 ms), Xception65 50.0 (369 ms), FuseSeg 52.1 (20 ms).",
        "",
        "| method | car | ped | cyc | avg |",
        "|---|---|---|---|---|",
    ]
    for label, summary in lookup.items():
        cells = [f"{100 * (summary['iou'][c] or 0.0):.1f}" for c in classes] + [f"{100 * summary['mean_iou']:.1f}"]
        lines.append(f"| RGB lookup, {label} | " + " | ".join(cells) + " |")
    for variant in ("fuseseg", "sqseg"):
        runs = [results[variant][s]["in_image"] for s in seeds]
        cells = [fmt([r["iou"][c] or 0.0 for r in runs]) for c in classes] + [fmt([r["mean_iou"] for r in runs])]
        lines.append(f"| {names[variant]} ({len(seeds)} seeds) | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Runtime",
        "",
        f"`fuseseg bench` on the bundled KITTI frame 000000, median of the timed forward passes: small = "
        f"{bench_small['device']}, 64 x 128 range image, 1/2 image, no CRF (the miniature's models); full = "
        f"{bench_full['device']}, 64 x 512, full 375 x 1242 image, with the CRF (the paper's models). A CPU shared "
        "with other jobs: the numbers are noisy, and they are not comparable with the paper's GPU milliseconds "
        "except in their ratios.",
        "",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
