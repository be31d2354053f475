"""The ``fuseseg`` command line: ``train``, ``evaluate``, ``infer``, ``export``, ``bench``, ``rgb-lookup``, ``demo``.

Every subcommand prints its options with their defaults under ``--help``. User errors (a bad configuration, a
missing file, an unusable checkpoint, a refused write) end with one ``fuseseg <command>: error: ...`` line and
exit status 2; an interrupted run exits with 130 after saying where its last checkpoint is; ``infer`` over a
folder writes every good frame and exits with 1 after listing the frames that failed.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fuseseg.contract import CLASS_NAMES, PAPER_VARIANTS

if TYPE_CHECKING:  # the CLI imports torch and the engine lazily, so that --help answers at once
    import torch

    from fuseseg.config import Config

__all__ = ["build_parser", "main"]

EXIT_FRAMES_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the option help, and the description/epilog kept as written."""


def _config_epilog() -> str:
    import dataclasses

    from fuseseg.config import Config, _scalar

    lines = ["configuration keys (default; override with --set KEY=VALUE, document: --print-config):"]

    def walk(obj: object, prefix: str) -> None:
        for f in dataclasses.fields(obj):  # type: ignore[arg-type]
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, f"{prefix}{f.name}.")
            else:
                lines.append(f"  {prefix}{f.name} = {_scalar(value)}")

    walk(Config(), "")
    return "\n".join(lines)


def _add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        default=None,
        help="YAML or TOML configuration file (only the keys it changes), or a packaged preset: "
        "default, demo, miniature, kitti",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one configuration key, e.g. --set train.steps=100 --set model.variant=sqseg (repeatable)",
    )


def _add_memory_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--retain-memory",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep freed memory in the process (glibc): CPU forward passes without page faults, the resident "
        "size staying at its peak (fuseseg.engine.allocator)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="fuseseg",
        description="FuseSeg (Krispel et al., WACV 2020): LiDAR point cloud segmentation fusing RGB. "
        "Train, evaluate, infer, benchmark, compare with RGB-only labels, or run the demo.",
        formatter_class=_Formatter,
    )
    from fuseseg import __version__

    parser.add_argument("--version", action="version", version=f"fuseseg {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "train",
        help="train a model (also under torchrun)",
        formatter_class=_Formatter,
        description="Train a model. Configuration: defaults < --config file < --set overrides. Multi-process: "
        "torchrun --nproc-per-node N -m fuseseg train ... (gloo on CPU, nccl on GPU).",
        epilog=_config_epilog(),
    )
    _add_config_options(p)
    p.add_argument("--out-dir", default=None, help="shortcut for --set train.out_dir=DIR")
    p.add_argument(
        "--resume",
        nargs="?",
        const="last",
        default=None,
        metavar="CHECKPOINT",
        help="continue a run: from CHECKPOINT, or from OUT_DIR/last.pt when no path is given; without --config, "
        "with the checkpoint's configuration (--set on top)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace the run in OUT_DIR (its checkpoints and logs are deleted)"
    )
    p.add_argument(
        "--allow-changed",
        action="store_true",
        help="with --resume: continue although training keys (lr, seed, data, batch size, ...) differ from the "
        "checkpoint's; every change is applied and recorded in OUT_DIR/changes.jsonl",
    )
    p.add_argument("--print-config", action="store_true", help="print the resolved, commented configuration and exit")
    _add_memory_option(p)

    p = sub.add_parser(
        "evaluate",
        help="IoU per class of a checkpoint on a data split",
        formatter_class=_Formatter,
        description="Per-class IoU (car, pedestrian, cyclist) and their mean, TP / (TP + FP + FN) accumulated "
        "over the whole split. The data settings are the checkpoint's unless --config / --set change them "
        "(e.g. --set data.root=/data/kitti).",
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="checkpoint written by fuseseg train")
    _add_config_options(p)
    p.add_argument("--split", default="val", choices=("val", "train"), help="which split of the data configuration")
    p.add_argument("--only-in-image", action="store_true", help="count only pixels whose point is in the image")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for eval.md / eval.json (default: next to the checkpoint, eval_SPLIT)",
    )
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--batch-size", type=int, default=None, help="frames per forward pass (default: eval.batch_size)")
    p.add_argument("--name", default=None, help="method name in the table (default: the variant)")
    _add_memory_option(p)

    p = sub.add_parser(
        "infer",
        help="per-point labels for LiDAR sweeps (KITTI, nuScenes infos, OpenCalib frames)",
        formatter_class=_Formatter,
        description="Writes OUT/<stem>.label.npy (int64, one class per point of the sweep, in its order; 0 outside "
        "the range image's field of view), OUT/<stem>.range.png and OUT/<stem>.image.png (every camera).",
    )
    p.add_argument("--velodyne", type=Path, default=None, help="KITTI .bin sweep (float32 x, y, z, reflectance), "
                   "or a sweep with a ring column (.pcd, .pcd.bin) with an OpenCalib --calib")  # fmt: skip
    p.add_argument("--image", type=Path, default=None, help="the camera image (KITTI: the left colour PNG)")
    p.add_argument("--calib", type=Path, default=None, help="KITTI object calib .txt, or a raw calib_cam_to_cam.txt; "
                   "with a .pcd sweep: OpenCalib's calib.txt or <camera>-intrinsic.json")  # fmt: skip
    p.add_argument("--input", type=Path, default=None, help="instead: a folder in the KITTI object layout, or an "
                   "OpenCalib frame folder (calib.pcd, calib.jpg, calib.txt)")  # fmt: skip
    p.add_argument(
        "--nuscenes-info",
        type=Path,
        default=None,
        help="instead: an mmdetection3d nuScenes info .pkl (every camera; labels per point of each sweep)",
    )
    p.add_argument("--index", type=int, default=None, help="with --nuscenes-info: only this frame of the info")
    p.add_argument(
        "--data-root",
        type=Path,
        default=None,
        help="with --nuscenes-info: where its files are (default: the info file's folder)",
    )
    p.add_argument(
        "--extrinsic",
        type=Path,
        default=None,
        help="with --calib <camera>-intrinsic.json: OpenCalib's <lidar>-to-<camera>-extrinsic.json",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="data.KEY=VALUE",
        help="data settings over the model's configuration, e.g. data.sensor=nuscenes (repeatable)",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default: next to each sweep)")
    p.add_argument("--checkpoint", type=Path, default=None, help="trained checkpoint")
    p.add_argument(
        "--variant",
        default=None,
        help="without --checkpoint: an untrained model of this variant (a dry run); with it: the variant the "
        "checkpoint must hold",
    )
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--no-pictures", action="store_true", help="write only the .label.npy files")
    _add_memory_option(p)

    p = sub.add_parser(
        "export",
        help="the inference graph of a checkpoint as ONNX or a torch.export program",
        formatter_class=_Formatter,
        description="Exports the model of --checkpoint (or an untrained --variant) for the frame size of its "
        "configuration (data.range_width, data.image_scale), checks the written file on the bundled KITTI frame "
        "000000 and prints the largest difference to PyTorch. A fusion model's warp fit stays outside the graph: "
        "its spline tensors are graph inputs (docs/models.md).",
    )
    p.add_argument("--checkpoint", type=Path, default=None, help="trained checkpoint")
    p.add_argument("--variant", default=None, help="without --checkpoint: an untrained model of this variant")
    p.add_argument("--out", type=Path, required=True, help="the file to write (.onnx or .pt2)")
    p.add_argument("--format", default="onnx", choices=("onnx", "program"), help="ONNX or torch.export's .pt2")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (>= 17)")

    p = sub.add_parser(
        "bench",
        help="latency per variant and per control-point count",
        formatter_class=_Formatter,
        description="Inference latency on the bundled KITTI frame 000000: median and p90 over --repeats timed "
        "forward passes after --warmup (CUDA-synchronised), per variant and for fuseseg per control-point count.",
    )
    p.add_argument(
        "--variants",
        default=",".join(PAPER_VARIANTS),
        help="comma-separated registered models or import paths (package.module:Class)",
    )
    p.add_argument("--control-points", default="4,24,48,96,192,384", help="comma-separated counts ('' for none)")
    p.add_argument("--repeats", type=int, default=20, help="timed forward passes per configuration")
    p.add_argument("--warmup", type=int, default=3, help="untimed forward passes first")
    p.add_argument("--batch-size", type=int, default=1, help="frames per forward pass")
    p.add_argument("--range-width", type=int, default=512, help="range-image columns")
    p.add_argument("--image-scale", type=float, default=1.0, help="camera image scale")
    p.add_argument("--no-crf", action="store_true", help="time the networks without the recurrent CRF")
    p.add_argument("--amp", default="off", choices=("off", "fp16", "bf16"), help="autocast dtype")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", type=Path, default=None, help="folder for bench.md / bench.json")
    _add_memory_option(p)

    p = sub.add_parser(
        "rgb-lookup",
        help="label points by image class masks (the paper's RGB-only comparison)",
        formatter_class=_Formatter,
        description="Each range pixel whose point is in the image takes the class of MASKS/<frame>.png (8-bit, "
        "value = class id) at its projection; IoU over those in-image pixels only. --compare evaluates "
        "checkpoints on the same pixels.",
    )
    p.add_argument("--masks", required=True, type=Path, help="folder of <frame name>.png class-id masks")
    _add_config_options(p)
    p.add_argument("--split", default="val", choices=("val", "train"), help="which split of the data configuration")
    p.add_argument("--compare", type=Path, nargs="*", default=[], help="checkpoints to evaluate on the same pixels")
    p.add_argument("--name", default="RGB lookup", help="name of the lookup row")
    p.add_argument("--out", type=Path, default=None, help="folder for rgb_lookup.md / .json")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")

    p = sub.add_parser(
        "convert-checkpoint",
        help="convert a checkpoint of the first format (a plain pickle) into the current, verifiable one",
        formatter_class=_Formatter,
        description="Reads a fuseseg-checkpoint-v1 file with torch's restricted unpickler (only tensors and the "
        "numpy arrays of its RNG states: nothing in it can run) and writes it as a checksummed checkpoint.",
    )
    p.add_argument("source", type=Path, help="the old checkpoint")
    p.add_argument("target", type=Path, help="the new checkpoint (a new file)")

    p = sub.add_parser(
        "demo",
        help="the whole system on synthetic data in under 10 minutes (no data set needed)",
        formatter_class=_Formatter,
        description="Generates a small synthetic train/val set, trains sqseg and fuseseg for a few minutes on the "
        "CPU, evaluates both, prints the comparison, writes pictures to --out, then runs the geometry on the "
        "bundled real KITTI frames. Budgeted to finish in under 10 minutes on 2 CPU cores.",
    )
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder")
    p.add_argument(
        "--budget-min", type=float, default=9.0, help="hard time budget in minutes (training stops early to meet it)"
    )
    p.add_argument("--quick", action="store_true", help="a tiny smoke run (seconds; the numbers mean nothing)")
    return parser


# --------------------------------------------------------------------------------------------------- commands
def _cmd_train(args: argparse.Namespace) -> int:
    from fuseseg.config import dump_yaml, load_config
    from fuseseg.engine import distributed
    from fuseseg.engine.trainer import Trainer

    overrides = list(args.overrides) + ([f"train.out_dir={args.out_dir}"] if args.out_dir else [])
    cfg = load_config(args.config, overrides)
    checkpoint = None  # read once: for the configuration here, for the weights and state by the trainer
    if args.resume and args.config is None:  # no --config: resume with the run's own configuration, --set on top
        from fuseseg.engine.checkpoint import load_checkpoint

        last = Path(cfg.train.out_dir) / "last.pt" if args.resume == "last" else Path(args.resume)
        if last.is_file():
            checkpoint = load_checkpoint(last)
            cfg = load_config(None, [f"train.out_dir={cfg.train.out_dir}", *overrides], base=checkpoint["config"])
    if args.print_config:
        print(dump_yaml(cfg), end="")
        return 0
    world = distributed.init(cfg.train.device)
    try:
        resume: Path | bool | None = None
        if args.resume == "last":
            resume = True
            if not (Path(cfg.train.out_dir) / "last.pt").is_file():
                raise FileNotFoundError(f"--resume: no checkpoint {Path(cfg.train.out_dir) / 'last.pt'}")
        elif args.resume:
            resume = Path(args.resume)
        trainer = Trainer(
            cfg, world, resume, overwrite=args.overwrite, allow_changed=args.allow_changed, checkpoint=checkpoint
        )
        if world.is_main:
            where = f"{world.world_size} processes" if world.distributed else str(world.device)
            start = f" from step {trainer.step}" if resume else ""
            print(
                f"fuseseg train: {cfg.model.variant} on {cfg.data.source} ({len(trainer.train_set)} training frames, "
                f"{trainer.steps_per_epoch} steps per epoch) on {where}{start} -> {cfg.train.out_dir}",
                flush=True,
            )
        result = trainer.fit()
    finally:
        distributed.shutdown()
    if world.is_main:
        if result.val:
            print(json.dumps({"step": result.step, **{k: v for k, v in result.val.items() if "iou" in k}}))
        if result.status == "interrupted":
            print(
                f"fuseseg train: interrupted at step {result.step}; checkpoint {result.last_checkpoint} is complete. "
                f"Continue with: fuseseg train ... --resume",
                file=sys.stderr,
            )
        elif result.status == "time limit":
            print(f"fuseseg train: stopped by train.max_time_s at step {result.step}", file=sys.stderr)
    return EXIT_INTERRUPTED if result.status == "interrupted" else 0


def _checkpoint_config(path: Path, config: str | None, overrides: Sequence[str]) -> tuple[dict[str, Any], Config]:
    """A checkpoint and its configuration, with --config / --set applied on top (e.g. another data root)."""
    from fuseseg.config import load_config
    from fuseseg.engine.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    cfg = load_config(config, overrides, base=ckpt["config"])
    return ckpt, cfg


def _load_trained(ckpt: dict[str, Any], cfg: Config, path: Path, device: torch.device) -> torch.nn.Module:
    """The checkpoint's model, checked against the configuration, in eval mode on ``device``."""
    from fuseseg.engine.checkpoint import model_from_checkpoint

    # The warp has no parameters: evaluating with other control points or warp options is allowed, and said.
    model, notes = model_from_checkpoint(ckpt, cfg, path, device, warp_may_differ=True)
    for note in notes:
        print(f"fuseseg: {note}", file=sys.stderr)
    return model


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from fuseseg.engine.data import build_dataset
    from fuseseg.engine.distributed import resolve_device
    from fuseseg.engine.evaluate import evaluate_model, report

    ckpt, cfg = _checkpoint_config(args.checkpoint, args.config, args.overrides)
    device = resolve_device(args.device)
    model = _load_trained(ckpt, cfg, args.checkpoint, device)
    dataset = build_dataset(cfg.data, args.split, train=False)
    result = evaluate_model(
        model,
        dataset,
        batch_size=args.batch_size or cfg.eval.batch_size,
        device=device,
        progress=True,
    )
    out = args.out or args.checkpoint.parent / f"eval_{args.split}"
    table, _ = report(result, args.name or ckpt["variant"], out, args.only_in_image)
    print(table, end="")
    print(f"written: {out / 'eval.md'}, {out / 'eval.json'}")
    return 0


def _cmd_infer(args: argparse.Namespace) -> int:
    from fuseseg.engine.distributed import resolve_device
    from fuseseg.engine.infer import Frame, find_frames, infer_frames, load_model

    if sum(x is not None for x in (args.input, args.nuscenes_info, args.velodyne)) > 1:
        raise ValueError("give one of --input DIR, --nuscenes-info PKL or --velodyne/--image/--calib")
    if args.nuscenes_info is not None:
        from fuseseg.data.nuscenes import nuscenes_frames

        frames: list[Any] = nuscenes_frames(args.nuscenes_info, args.data_root, args.index)
    elif args.input is not None and (args.input / "calib.pcd").is_file():
        from fuseseg.data.opencalib import OpenCalibFrame

        frames = [OpenCalibFrame.from_folder(args.input)]
    elif args.input is not None:
        frames = find_frames(args.input)
    else:
        missing = [n for n, v in (("--velodyne", args.velodyne), ("--image", args.image), ("--calib", args.calib))
                   if v is None]  # fmt: skip
        if missing:
            raise ValueError(f"missing {', '.join(missing)} (or give --input DIR)")
        if args.velodyne.name.endswith((".pcd", ".pcd.bin")):  # a sweep with a ring column and an OpenCalib camera
            from fuseseg.data.opencalib import OpenCalibFrame

            frames = [OpenCalibFrame(args.velodyne, args.image, args.calib, args.extrinsic)]
        else:
            frames = [Frame(args.velodyne, args.image, args.calib)]
    device = resolve_device(args.device)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        model, cfg = load_model(args.checkpoint, args.variant, device)
    if args.overrides:
        from fuseseg.config import config_to_dict, load_config

        other = [o for o in args.overrides if not o.startswith("data.")]
        if other:
            raise ValueError(f"infer --set takes data settings only (the model is the checkpoint's): {other}")
        cfg = load_config(overrides=args.overrides, base=config_to_dict(cfg))

    def report(frame: Frame, info: dict[str, Any]) -> None:
        counts = ", ".join(f"{n} {c}" for n, c in zip(CLASS_NAMES, info["class_counts"]))
        print(f"{frame.stem}: {info['points']} points ({counts}) -> {info['labels']}", flush=True)

    if args.input is None and len(frames) == 1:  # one frame: its error is the command's error
        (failure,) = infer_frames(model, cfg, frames, args.out, device, not args.no_pictures, report) or (None,)
        if failure is not None:
            raise ValueError(failure.reason)
        return 0
    failures = infer_frames(model, cfg, frames, args.out, device, pictures=not args.no_pictures, report=report)
    for failure in failures:
        print(f"fuseseg infer: failed: {failure.frame.velodyne}: {failure.reason}", file=sys.stderr)
    if failures:
        print(f"fuseseg infer: {len(failures)} of {len(frames)} frames failed (listed above); the other "
              f"{len(frames) - len(failures)} were written", file=sys.stderr)  # fmt: skip
        return EXIT_FRAMES_FAILED
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    import torch

    from fuseseg.engine.bench import benchmark, device_name, format_bench
    from fuseseg.engine.distributed import resolve_device
    from fuseseg.engine.modeling import amp_dtype

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    variants = [v for v in args.variants.split(",") if v]
    counts = [int(k) for k in args.control_points.split(",") if k.strip()]
    rows = benchmark(
        variants,
        counts,
        device=device,
        repeats=args.repeats,
        warmup=args.warmup,
        batch_size=args.batch_size,
        range_width=args.range_width,
        image_scale=args.image_scale,
        crf=not args.no_crf,
        amp=amp_dtype(args.amp, device),
    )
    where = device_name(device) + (", freed memory kept in the process" if args.retain_memory else "")
    table = format_bench(rows, where)
    print(table, end="")
    if args.out:
        from fuseseg.engine.atomic import write_text

        write_text(args.out / "bench.md", table)
        settings = {k: str(v) for k, v in vars(args).items() if k != "func"}
        write_text(args.out / "bench.json", json.dumps({"device": device_name(device), "args": settings,
                                                        "rows": rows}, indent=2))  # fmt: skip
    return 0


def _cmd_rgb_lookup(args: argparse.Namespace) -> int:
    from fuseseg.config import load_config
    from fuseseg.engine.data import build_dataset
    from fuseseg.engine.distributed import resolve_device
    from fuseseg.engine.evaluate import evaluate_model
    from fuseseg.engine.metrics import format_table, write_results
    from fuseseg.engine.rgb_lookup import rgb_lookup

    device = resolve_device(args.device)
    if args.compare:
        ckpt, cfg = _checkpoint_config(args.compare[0], args.config, args.overrides)
    else:
        cfg = load_config(args.config, args.overrides)
    dataset = build_dataset(cfg.data, args.split, train=False)
    cm = rgb_lookup(dataset, args.masks, progress=True)
    s = cm.summary()
    rows = [{"method": args.name, "iou": s["iou"], "mean_iou": s["mean_iou"], "summary": s}]
    for path in args.compare:
        ckpt, cfg_i = _checkpoint_config(path, args.config, args.overrides)
        model = _load_trained(ckpt, cfg_i, path, device)
        result = evaluate_model(model, dataset, batch_size=cfg_i.eval.batch_size, device=device)
        si = result["in_image"].summary()
        rows.append({"method": f"{ckpt['variant']} ({path})", "iou": si["iou"], "mean_iou": si["mean_iou"],
                     "summary": si})  # fmt: skip
    title = f"IoU (%) over the in-image pixels of {len(dataset)} frames"  # type: ignore[arg-type]
    table = write_results(args.out, "rgb_lookup", rows, title) if args.out else format_table(rows, title, False)
    print(table, end="")
    return 0


def _cmd_convert_checkpoint(args: argparse.Namespace) -> int:
    from fuseseg.engine.checkpoint import convert_checkpoint

    print(f"written: {convert_checkpoint(args.source, args.target)}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    import torch

    from fuseseg.engine.deploy import export_model
    from fuseseg.engine.infer import load_model

    model, cfg = load_model(args.checkpoint, args.variant, torch.device("cpu"))
    info = export_model(model, cfg, args.out, fmt=args.format, opset=args.opset)
    diff = "not checked (no runtime)" if info["max_abs_diff"] is None else f"{info['max_abs_diff']:.2e}"
    print(f"written: {info['path']} ({info['format']}; inputs {', '.join(info['inputs'])}; "
          f"largest difference to PyTorch on KITTI 000000: {diff})")  # fmt: skip
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from fuseseg.engine.demo import run_demo

    run_demo(args.out, budget_min=args.budget_min, quick=args.quick)
    return 0


_COMMANDS = {
    "train": _cmd_train,
    "evaluate": _cmd_evaluate,
    "infer": _cmd_infer,
    "bench": _cmd_bench,
    "export": _cmd_export,
    "rgb-lookup": _cmd_rgb_lookup,
    "convert-checkpoint": _cmd_convert_checkpoint,
    "demo": _cmd_demo,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status.

    User errors are reported in one line (no traceback): configuration errors, missing files, unusable
    checkpoints and invalid values. Anything else is a bug and propagates with its traceback.
    """
    from fuseseg.config import ConfigError
    from fuseseg.engine.atomic import OutputError
    from fuseseg.engine.checkpoint import CheckpointError
    from fuseseg.engine.trainer import TrainingError

    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "retain_memory", False):
        from fuseseg.engine.allocator import retain_freed_memory

        args.retain_memory = retain_freed_memory()  # what took effect (False off glibc), as bench.json records it
    try:
        return _COMMANDS[args.command](args)
    except (ConfigError, CheckpointError, FileNotFoundError, TrainingError, ValueError, OutputError) as e:
        print(f"fuseseg {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"fuseseg {args.command}: aborted; completed checkpoints are intact", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
