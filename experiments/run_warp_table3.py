"""Table 3 in miniature with the warp mode: FuseSeg trained with the paper's spline or the hybrid warp, through the app.

What it runs (the ``miniature`` preset, as ``run_miniature.py``, whose helpers it imports):

1. Generates (or loads from the cache) the synthetic train/val scenes.
2. The spline models: the ``fuseseg`` runs of ``run_miniature.py`` (``WORK/miniature/runs/fuseseg_s<seed>``) when
   their configuration is the current preset's (checked key by key) and they are complete; otherwise it trains them
   again (``WORK/warp_table3/runs/fuseseg_spline_s<seed>``).
3. The hybrid models: ``fuseseg train --config miniature --set model.warp_mode=hybrid`` per seed
   (``WORK/warp_table3/runs/fuseseg_hybrid_s<seed>``), two runs at a time, one torch thread each; a complete run
   found there is reused.
4. Evaluates every checkpoint with both warp modes at each N (the warp has no parameters, so any count and mode
   load), mean IoU over car / pedestrian / cyclist on all valid pixels of the validation scenes.
5. Times one frame (the bundled KITTI frame 000000 at the miniature's size, 64 x 128 range image, 1/2 image, no
   CRF) per mode and N, 1 torch thread: the whole forward with the fit, and the fit alone; repeats interleaved.
6. Writes ``experiments/warp_table3.md`` and ``.json``.

Usage::

    nohup .venv/bin/python experiments/run_warp_table3.py > experiments/work/warp_table3.log 2>&1 &
    .venv/bin/python experiments/run_warp_table3.py --quick   # a smoke run of the whole pipeline (a minute)
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_miniature import (
    PAPER_TABLE3,
    QUICK,
    ROOT,
    evaluate_run,
    fmt,
    fuseseg_cmd,
    log,
    mean_std,
    run_parallel,
)

from fuseseg.engine.bench import cpu_name

MODES = ("spline", "hybrid")
# Keys of a run's configuration that do not change what it trains.
NOT_TRAINING = {("data", "cache_dir"), ("train", "out_dir"), ("train", "threads"), ("train", "progress")}


def config_differences(stored: dict[str, Any], expected: dict[str, Any]) -> list[str]:
    """``section.key`` entries where a stored run configuration differs from the expected one."""
    diffs = []
    for section, values in expected.items():
        if not isinstance(values, dict):
            if stored.get(section) != values:
                diffs.append(section)
            continue
        for key, value in values.items():
            if (section, key) not in NOT_TRAINING and stored.get(section, {}).get(key) != value:
                diffs.append(f"{section}.{key}")
    return diffs


def complete_run(run: Path, common: list[str], seed: int, mode: str) -> tuple[bool, str]:
    """Whether ``run`` holds a finished training of the current preset with this seed and warp mode."""
    from fuseseg.config import config_to_dict, load_config
    from fuseseg.engine.checkpoint import load_checkpoint

    if not (run / "last.pt").is_file():
        return False, "no last.pt"
    ckpt = load_checkpoint(run / "last.pt", map_location="cpu")
    expected = load_config("miniature", [*common, f"seed={seed}", f"model.warp_mode={mode}"])
    stored = config_to_dict(load_config(base=ckpt["config"]))  # keys added since then take their defaults
    diffs = config_differences(stored, config_to_dict(expected))
    if diffs:
        return False, f"configuration differs in {', '.join(diffs)}"
    if ckpt["step"] != expected.train.steps:
        return False, f"stopped at step {ckpt['step']} of {expected.train.steps}"
    return True, f"complete ({ckpt['step']} steps)"


def time_modes(counts: list[int], repeats: int, warmup: int, quick: bool) -> dict[str, dict[int, dict[str, float]]]:
    """Median / min ms of one frame's forward (with the fit) and of the fit alone, per mode and N (interleaved)."""
    from fuseseg.config import ModelConfig
    from fuseseg.engine.bench import bench_input
    from fuseseg.engine.modeling import build_from_config, model_inputs, seed_everything

    batch = bench_input(32 if quick else 128, 0.125 if quick else 0.5)
    device = torch.device("cpu")
    configs = [(mode, n) for mode in MODES for n in counts]
    models = {}
    for mode, n in configs:
        seed_everything(0)
        models[mode, n] = build_from_config(ModelConfig(crf=False, num_control_points=n, warp_mode=mode)).eval()
    inputs = model_inputs(batch, device)
    corr = (inputs["corr_range_xy"], inputs["corr_image_xy"], inputs["corr_mask"])
    times: dict[tuple[str, int], dict[str, list[float]]] = {c: {"forward": [], "fit": []} for c in configs}
    with torch.no_grad():
        for r in range(warmup + repeats):
            for c in configs:
                start = time.perf_counter()
                models[c](**inputs)
                middle = time.perf_counter()
                models[c].fit(*corr)
                end = time.perf_counter()
                if r >= warmup:
                    times[c]["forward"].append(1000 * (middle - start))
                    times[c]["fit"].append(1000 * (end - middle))
    out: dict[str, dict[int, dict[str, float]]] = {mode: {} for mode in MODES}
    for (mode, n), t in times.items():
        out[mode][n] = {f"{k}_{s}_ms": f(v) for k, v in t.items() for s, f in (("median", statistics.median),
                                                                              ("min", min))}  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0,1,2", help="training seeds")
    parser.add_argument("--counts", default="4,48,384", help="control-point counts N at evaluation")
    parser.add_argument("--parallel", type=int, default=2, help="training runs at a time")
    parser.add_argument("--repeats", type=int, default=10, help="timed forward passes per mode and N")
    parser.add_argument("--work", type=Path, default=ROOT / "experiments" / "work", help="runs, logs and data cache")
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "warp_table3.md")
    parser.add_argument("--retrain-spline", action="store_true", help="train the spline models even if found")
    parser.add_argument("--commit", default=None, help="code commit to report (default: git rev-parse HEAD)")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run of the whole pipeline")
    args = parser.parse_args()
    started = time.perf_counter()
    seeds = [int(s) for s in args.seeds.split(",")]
    counts = [int(k) for k in args.counts.split(",")]
    work = args.work / ("warp_table3_quick" if args.quick else "warp_table3")
    common = [f"data.cache_dir={args.work / 'cache'}", "train.threads=1", "train.progress=false",
              *(QUICK if args.quick else [])]  # fmt: skip
    torch.set_num_threads(1)

    import fuseseg
    import fuseseg_geo
    from fuseseg.config import load_config
    from fuseseg.engine.data import build_dataset

    commit = args.commit or subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                                           text=True).stdout.strip()  # fmt: skip
    log(f"code: {Path(fuseseg.__file__).parent}, {Path(fuseseg_geo.__file__).parent} (commit {commit or 'unknown'})")
    cfg = load_config("miniature", common)
    build_dataset(cfg.data, "train", train=False)
    build_dataset(cfg.data, "val", train=False)

    runs: dict[str, dict[int, Path]] = {mode: {} for mode in MODES}
    provenance: dict[str, dict[int, str]] = {mode: {} for mode in MODES}
    jobs = []
    for seed in seeds:
        for mode in MODES:
            mine = work / "runs" / f"fuseseg_{mode}_s{seed}"
            found = [mine]
            if mode == "spline" and not args.retrain_spline and not args.quick:
                found.insert(0, args.work / "miniature" / "runs" / f"fuseseg_s{seed}")
            for run in found:
                ok, why = complete_run(run, common, seed, mode)
                log(f"{mode} seed {seed}: {run}: {why}")
                if ok:
                    runs[mode][seed] = run
                    provenance[mode][seed] = f"reused {run.relative_to(args.work)}"
                    break
            else:
                sets = [*common, f"seed={seed}", f"model.warp_mode={mode}", f"train.out_dir={mine}"]
                argv = fuseseg_cmd("train", "--config", "miniature", *[a for s in sets for a in ("--set", s)])
                jobs.append((f"fuseseg_{mode}_s{seed}", argv))
                runs[mode][seed] = mine
                provenance[mode][seed] = f"trained {mine.relative_to(args.work)}"
    log(f"{len(jobs)} training runs, {args.parallel} at a time")
    train_started = time.perf_counter()
    run_parallel(jobs, args.parallel, work / "logs")
    train_s = time.perf_counter() - train_started

    results: dict[str, dict[str, dict[int, Any]]] = {}
    for trained in MODES:
        for evaluated in MODES:
            key = f"{trained}->{evaluated}"
            results[key] = {}
            for seed in seeds:
                out = evaluate_run(runs[trained][seed], [*common, f"model.warp_mode={evaluated}"], tuple(counts))
                results[key][seed] = out["control_points"]
                per_n = ", ".join(f"N={k} {100 * out['control_points'][k]['all']['mean_iou']:.1f}" for k in counts)
                log(f"trained {trained}, evaluated {evaluated}, seed {seed}: {per_n}")

    args.warmup = 0 if args.quick else 2
    args.repeats = 1 if args.quick else args.repeats
    timing = time_modes(counts, args.repeats, args.warmup, args.quick)
    wall = time.perf_counter() - started
    machine = f"{cpu_name()}, {torch.get_num_threads()} torch thread, torch {torch.__version__}"
    report = write_report(args, cfg, seeds, counts, results, timing, provenance, commit, wall, train_s, machine)
    out_md = args.out if not args.quick else work / "warp_table3.md"
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(report)
    out_md.with_suffix(".json").write_text(json.dumps(
        {"command": sys.argv, "commit": commit, "seeds": seeds, "counts": counts, "results": results,
         "timing": timing, "runs": provenance, "wall_s": wall, "train_s": train_s, "machine": machine},
        indent=2, default=str))  # fmt: skip
    log(f"written {out_md} after {wall / 60:.1f} min")


def write_report(
    args: argparse.Namespace,
    cfg: Any,
    seeds: list[int],
    counts: list[int],
    results: dict[str, dict[int, Any]],
    timing: dict[str, dict[int, dict[str, float]]],
    provenance: dict[str, dict[int, str]],
    commit: str,
    wall: float,
    train_s: float,
    machine: str,
) -> str:
    classes = ("car", "pedestrian", "cyclist")
    d = cfg.data
    label = {"spline": "spline (paper)", "hybrid": "hybrid"}
    flags = "".join(f" --{k} {getattr(args, k)}" for k, v in (("seeds", "0,1,2"), ("counts", "4,48,384"))
                    if getattr(args, k) != v)  # fmt: skip
    reused = sorted({p for mode in provenance.values() for p in mode.values() if p.startswith("reused")})
    lines = [
        "# Table 3 in miniature: control points and warp mode, effect on segmentation (synthetic scenes)",
        "",
        f"Made by `python experiments/run_warp_table3.py{flags}` at code commit `{commit[:12] or 'unknown'}` "
        f"(wall time {wall / 60:.0f} min, of it {train_s / 60:.0f} min training, on 2 shared vCPUs: {machine}; "
        "other jobs shared the machine). Through the app: `fuseseg train --config miniature --set "
        "model.warp_mode=hybrid`, no patching. Preset `fuseseg/configs/miniature.yaml`: "
        f"{d.synthetic_train_samples} training / {d.synthetic_val_samples} validation synthetic scenes, range image "
        f"64 x {d.range_width}, camera image at {d.image_scale:g} scale, no CRF, AdamW {cfg.optim.lr:g} halved every "
        f"{cfg.optim.lr_step} steps, {cfg.train.steps} steps of {cfg.train.batch_size} frames, MobileNetV2 from "
        f"random weights, N = {cfg.model.num_control_points} control points in training. Seeds "
        f"{', '.join(map(str, seeds))}. Each checkpoint is evaluated with both warp modes at N = "
        f"{', '.join(map(str, counts))} (the warp has no parameters, so any mode and count load; not a retraining "
        "per N as in the paper). IoU in % over all valid pixels of the validation scenes; mean ± standard "
        "deviation over the seeds.",
        "",
    ]
    if reused:
        lines += [
            "The spline models are the `fuseseg` runs of `experiments/run_miniature.py` (experiments/miniature.md), "
            "reused: their stored configuration equals the current preset key by key (checked by this script), and "
            "the current code generates exactly the training and validation scenes they were trained on (checked "
            "tensor by tensor against the data cache of those runs before this one). The hybrid models were trained "
            "by this script.",
            "",
        ]
    lines += [
        "| trained with | evaluated with | N | car | ped | cyc | mean IoU | mean IoU per seed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, runs in results.items():
        trained, evaluated = key.split("->")
        for k in counts:
            entries = [runs[s][k]["all"] for s in seeds]
            cells = [fmt([e["iou"][c] or 0.0 for e in entries]) for c in classes]
            cells.append(fmt([e["mean_iou"] for e in entries]))
            cells.append(", ".join(f"{100 * e['mean_iou']:.1f}" for e in entries))
            lines.append(f"| {label[trained]} | {label[evaluated]} | {k} | " + " | ".join(cells) + " |")

    def paired(a: str, b: str, k: int) -> str:
        diffs = [100 * (results[a][s][k]["all"]["mean_iou"] - results[b][s][k]["all"]["mean_iou"]) for s in seeds]
        m, s = mean_std(diffs)
        return f"{m:+.1f} ± {s:.1f} (per seed {', '.join(f'{x:+.1f}' for x in diffs)})"

    paper = ", ".join(f"N = {k} {PAPER_TABLE3[k][0]}" for k in counts if k in PAPER_TABLE3)
    lines += ["", f"Paper (KITTI, FuseSeg with the spline retrained per N, mean IoU): {paper}.", ""]
    lines += ["Paired differences of mean IoU (same seed), points:", ""]
    for k in counts:
        lines.append(
            f"- N = {k}: trained and evaluated with the hybrid - the paper's spline: "
            f"{paired('hybrid->hybrid', 'spline->spline', k)}; the spline models evaluated with the hybrid - with "
            f"the spline: {paired('spline->hybrid', 'spline->spline', k)}"
        )
    lines += [
        "",
        "## Runtime",
        "",
        "One frame, the bundled KITTI frame 000000 at the miniature's size (64 x 128 range image, 1/2 image, no "
        f"CRF), 1 torch thread, median (min) of {args.repeats} interleaved repeats after {args.warmup} warm-up "
        "rounds, ms: the whole forward including the fit, and the fit alone (control points + linear solve, plus "
        "what the hybrid stores at fit).",
        "",
        "| N | " + " | ".join(f"{label[m]}: forward | {label[m]}: fit" for m in MODES) + " |",
        "|---|" + "---|---|" * len(MODES),
    ]
    for k in counts:
        cells = []
        for m in MODES:
            t = timing[m][k]
            cells += [f"{t['forward_median_ms']:.0f} ({t['forward_min_ms']:.0f})",
                      f"{t['fit_median_ms']:.1f} ({t['fit_min_ms']:.1f})"]  # fmt: skip
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "The machine is shared with other jobs: the forward times are noisy; the fit column is what the mode and N "
        "change. Runs: "
        + "; ".join(f"{label[m]} seed {s}: {p}" for m, per in provenance.items() for s, p in per.items())
        + ".",
        "",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
