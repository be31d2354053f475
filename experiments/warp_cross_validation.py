"""Cross-validation of the feature warp on the bundled KITTI frames: the paper's spline against the new options.

For each frame and split, a random 20% of the correspondences is held out, the warp is fitted on the rest and its
image position is compared with the true one at the held-out correspondences:

- input resolution: at the held-out range pixels (``SplineWarp.positions``);
- FuseSeg strides 4, 8, 16 (feature maps 64 x 128, 64 x 64, 64 x 32 of the 64 x 512 range frame): at every feature
  pixel that covers a held-out range pixel, the distance between the position the module samples at
  (``SplineWarp.feature_positions``) and the mean true position of the held-out range pixels it covers.

Statistics: median, 90th percentile, and the 90th percentile over the pixels next to a depth discontinuity (a
4-neighbour range pixel more than 1 m nearer or farther; for a feature pixel: covering such a held-out pixel).
Everything is pooled over the two frames and ``--splits`` random splits. Also written: the paper configuration
fitted on all correspondences (the figures of docs/paper.md), the occluded correspondences per frame, the precision and
recall of ``camera_occlusion_mask`` on synthetic scenes (which know the true visibility) and a figure.

Usage (a few minutes on one CPU thread)::

    python experiments/warp_cross_validation.py            # writes experiments/warp_cross_validation.{md,json,png}
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fuseseg_geo import (
    LidarCameraCalibration,
    RangeProjector,
    SplineWarp,
    camera_occlusion_mask,
    depth_discontinuities,
    samples,
)

HERE = Path(__file__).resolve().parent
IMAGE_SIZE = (375, 1242)
FRAME_SIZE = (64, 512)
LEVELS = {"input": (64, 512), "stride 4": (64, 128), "stride 8": (64, 64), "stride 16": (64, 32)}
NUM_CONTROL_POINTS = (4, 24, 48, 96, 192, 384)
CONFIGS = list(itertools.product(("fps", "edge_aware"), ("keep", "drop"), ("spline", "hybrid")))
PAPER = ("fps", "keep", "spline")
HOLD_OUT = 0.2


@dataclass
class Frame:
    name: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    target_xy: torch.Tensor  # (1, M, 2) range-pixel centres of the in-image correspondences
    source_xy: torch.Tensor  # (1, M, 2) their image positions
    depth: torch.Tensor  # (1, M) camera depth
    range_m: torch.Tensor  # (1, M) LiDAR range
    edge: torch.Tensor  # (M,) bool: next to a depth discontinuity > 1 m


def load_frame(name: str) -> Frame:
    import cv2

    root = samples.kitti_object_root() / "training"
    points = np.fromfile(root / "velodyne" / f"{name}.bin", dtype=np.float32).reshape(-1, 4)
    calibration = LidarCameraCalibration.from_kitti_object(root / "calib" / f"{name}.txt")
    image = RangeProjector()(points)
    corr = calibration.correspondences(image, IMAGE_SIZE)
    rows, cols = torch.nonzero(image.mask, as_tuple=True)
    range_m = image.data[3, rows, cols]
    # Discontinuities over all valid range pixels, so that neighbours outside the camera image count too.
    _, edge = depth_discontinuities(corr.range_xy[None], range_m[None])
    v = corr.valid
    rgb = cv2.cvtColor(cv2.imread(str(root / "image_2" / f"{name}.png")), cv2.COLOR_BGR2RGB)
    return Frame(
        name, rgb, corr.range_xy[v][None], corr.image_xy[v][None], corr.depth[v][None], range_m[v][None], edge[0, v]
    )


def make_warp(num: int, config: tuple[str, str, str]) -> SplineWarp:
    sampler, occlusion, mode = config
    return SplineWarp(num, sampler=sampler, occlusion=occlusion, mode=mode)  # type: ignore[arg-type]


def level_truth(frame: Frame, select: torch.Tensor, level: tuple[int, int]) -> tuple[torch.Tensor, ...]:
    """Mean true position ``(h * w, 2)``, count ``(h * w,)`` and discontinuity flag of the selected pixels per
    feature pixel (the footprint of feature pixel ``(i, j)`` is range pixels ``i * sh .. `` x ``j * sw ..``)."""
    height, width = level
    stride_y, stride_x = FRAME_SIZE[0] // height, FRAME_SIZE[1] // width
    cell = frame.target_xy[0, select].floor().long()
    linear = (cell[:, 1] // stride_y) * width + cell[:, 0] // stride_x
    total = torch.zeros(height * width, 2).index_add_(0, linear, frame.source_xy[0, select])
    count = torch.zeros(height * width).index_add_(0, linear, torch.ones(len(linear)))
    edge = torch.zeros(height * width).index_add_(0, linear, frame.edge[select].float()) > 0
    return total / count.clamp_min(1)[:, None], count, edge


def evaluate(frame: Frame, warp: SplineWarp, held: torch.Tensor) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Errors at the held-out correspondences per resolution: (all errors, errors next to a discontinuity)."""
    field = warp.fit(frame.target_xy, frame.source_xy, (~held)[None], frame.depth, frame.range_m)
    out = {}
    with torch.no_grad():
        for name, level in LEVELS.items():
            if name == "input":
                pred = warp.positions(field, frame.target_xy[:, held])[0]
                error = (pred - frame.source_xy[0, held]).norm(dim=-1)
                edge = frame.edge[held]
            else:
                truth, count, edge = level_truth(frame, held, level)
                pred = warp.feature_positions(field, level, FRAME_SIZE)[0]
                hit = count > 0
                error, edge = (pred - truth).norm(dim=-1)[hit], edge[hit]
            out[name] = (error.numpy(), error[edge].numpy())
    return out


def level_floor(frame: Frame, held: torch.Tensor) -> dict[str, np.ndarray]:
    """The metric's floor at the strides: the mean of *all* covered correspondences against the held-out mean."""
    out = {}
    for name, level in LEVELS.items():
        if name == "input":
            continue
        truth, count, _ = level_truth(frame, held, level)
        everything, _, _ = level_truth(frame, torch.ones_like(held), level)
        out[name] = (everything - truth).norm(dim=-1)[count > 0].numpy()
    return out


def stats(values: list[np.ndarray]) -> tuple[float, float]:
    joined = np.concatenate(values)
    return float(np.median(joined)), float(np.percentile(joined, 90))


def cross_validate(frames: list[Frame], splits: int) -> tuple[dict, dict]:
    results: dict = {}
    floors: dict = {name: [] for name in LEVELS if name != "input"}
    for frame in frames:
        num = frame.target_xy.shape[1]
        for split in range(splits):
            generator = torch.Generator().manual_seed(1000 * split + int(frame.name))
            held = torch.zeros(num, dtype=torch.bool)
            held[torch.randperm(num, generator=generator)[: round(HOLD_OUT * num)]] = True
            for name, values in level_floor(frame, held).items():
                floors[name].append(values)
            for num_points, config in itertools.product(NUM_CONTROL_POINTS, CONFIGS):
                errors = evaluate(frame, make_warp(num_points, config), held)
                for level, (all_errors, edge_errors) in errors.items():
                    entry = results.setdefault((num_points, config, level), ([], []))
                    entry[0].append(all_errors)
                    entry[1].append(edge_errors)
    table = {}
    for key, (all_errors, edge_errors) in results.items():
        median, p90 = stats(all_errors)
        _, edge_p90 = stats(edge_errors)
        table[key] = (median, p90, edge_p90)
    return table, {name: stats(values) for name, values in floors.items()}


def footprints(frame: Frame, level: tuple[int, int]) -> torch.Tensor:
    """``(M,)`` index of the feature pixel of ``level`` whose footprint holds each correspondence."""
    height, width = level
    stride_y, stride_x = FRAME_SIZE[0] // height, FRAME_SIZE[1] // width
    cell = frame.target_xy[0].floor().long()
    return (cell[:, 1] // stride_y) * width + cell[:, 0] // stride_x


def cross_validate_footprints(frames: list[Frame], splits: int) -> dict:
    """The strides with whole footprints held out: 20% of the feature pixels that hold correspondences lose all
    of them; the error is measured at those feature pixels (truth: the mean of the range pixels they cover)."""
    results: dict = {}
    for frame, split, level_name in itertools.product(frames, range(splits), [n for n in LEVELS if n != "input"]):
        level = LEVELS[level_name]
        owner = footprints(frame, level)
        occupied = torch.unique(owner)
        generator = torch.Generator().manual_seed(1000 * split + int(frame.name) + 7)
        chosen = occupied[torch.randperm(len(occupied), generator=generator)[: round(HOLD_OUT * len(occupied))]]
        held = torch.isin(owner, chosen)
        truth, count, edge = level_truth(frame, held, level)
        hit = count > 0
        for num_points, config in itertools.product(NUM_CONTROL_POINTS, CONFIGS):
            warp = make_warp(num_points, config)
            field = warp.fit(frame.target_xy, frame.source_xy, (~held)[None], frame.depth, frame.range_m)
            with torch.no_grad():
                pred = warp.feature_positions(field, level, FRAME_SIZE)[0]
            error = (pred - truth).norm(dim=-1)[hit]
            entry = results.setdefault((num_points, config, level_name), ([], []))
            entry[0].append(error.numpy())
            entry[1].append(error[edge[hit]].numpy())
    return {key: (*stats(a), stats(e)[1]) for key, (a, e) in results.items()}


def fit_on_all(frames: list[Frame]) -> dict[int, tuple[float, float]]:
    """The docs/paper.md measurement: paper configuration fitted on all correspondences, error at all of them."""
    out = {}
    for num in NUM_CONTROL_POINTS:
        warp = SplineWarp(num)
        errors = [
            (warp.positions(warp.fit(f.target_xy, f.source_xy), f.target_xy) - f.source_xy).norm(dim=-1)[0].numpy()
            for f in frames
        ]
        out[num] = stats(errors)
    return out


#: The rules compared on the synthetic scenes: name -> ``camera_occlusion_mask`` keyword arguments.
OCCLUSION_RULES: dict[str, dict] = {
    "defaults (footprint (1, 2) + bracket (8, 10), x1.2 + 0.3 m)": {},
    "footprint alone, the first default ((1, 4), x1.3 + 0.3 m)": {
        "radius_px": (1, 4),
        "rel_tolerance": 0.3,
        "span_px": 0,
    },
}
#: The scene sets: name -> (seed, frames, camera-LiDAR offset factor). The defaults were tuned on seed 11.
SYNTHETIC_SETS: dict[str, tuple[int, int, float]] = {
    "seed 11 (tuning set)": (11, 8, 1.0),
    "seed 23 (held out)": (23, 8, 1.0),
    "seed 23, camera-LiDAR offset x3": (23, 4, 3.0),
}


def synthetic_occlusion(seed: int, num_frames: int, offset_factor: float = 1.0) -> dict[str, dict[str, float]]:
    """Precision / recall of ``camera_occlusion_mask`` (each of :data:`OCCLUSION_RULES`) against the generator's
    true visibility, on ``num_frames`` frames of ``SyntheticScenes(seed)``.

    Also the recall over the occlusions whose occluder the LiDAR can return from (material dropout < 0.8; bicycle
    tubes and tyres drop 80-90% of the returns by design), found by casting each occluded point's camera ray, and
    for the defaults' misses among those, the image distance (Chebyshev, px) to the nearest point that hides them.
    ``offset_factor`` scales the camera-LiDAR translation of the KITTI calibration (more parallax, same sampling).
    """
    from scipy.spatial import cKDTree

    from fuseseg.data import SyntheticScenes
    from fuseseg.data.synthetic.dataset import KITTI_000000_CALIBRATION
    from fuseseg.data.synthetic.raycast import cast

    c = KITTI_000000_CALIBRATION
    velo_to_cam = np.reshape(c["Tr_velo_to_cam"], (3, 4)).copy()
    velo_to_cam[:, 3] *= offset_factor
    calibration = LidarCameraCalibration(np.reshape(c["P2"], (3, 4)), np.reshape(c["R0_rect"], (3, 3)), velo_to_cam)
    data = SyntheticScenes(num_frames, seed=seed, calibration=calibration)
    counts = {rule: np.zeros(4, dtype=np.int64) for rule in OCCLUSION_RULES}  # tp, fp, fn, fn (seen occluder)
    occluded_total, seen_total, miss_distance = 0, 0, []
    for index in range(num_frames):
        sample, frame = data[index], data.frame(index)
        rows, cols = sample["corr_range_xy"][:, 1].long(), sample["corr_range_xy"][:, 0].long()
        point = sample["index"][rows, cols]
        projection = sample["calibration"]
        xyz = sample["points"][point, :3].double()
        depth = (xyz @ projection[:, :3].T + projection[:, 3])[:, 2].float()
        truth = ~sample["point_camera_visible"][point]
        hidden = torch.nonzero(truth)[:, 0].numpy()
        surface = frame.sweep.surface[point.numpy()[hidden]]
        origin = frame.camera.center[None]
        _, part = cast(frame.scene.parts, origin, surface - origin, [None] * len(frame.scene.parts))
        seen = torch.zeros_like(truth)
        dropout = np.array([frame.scene.parts[p].material.dropout if p >= 0 else 1.0 for p in part])
        seen[torch.from_numpy(hidden[dropout < 0.8])] = True
        occluded_total += int(truth.sum())
        seen_total += int(seen.sum())
        for rule, options in OCCLUSION_RULES.items():
            found = camera_occlusion_mask(sample["corr_image_xy"][None], depth[None], IMAGE_SIZE, **options)[0]
            counts[rule] += [
                int((found & truth).sum()),
                int((found & ~truth).sum()),
                int((~found & truth).sum()),
                int((~found & seen).sum()),
            ]
            if not options:
                xy, z = sample["corr_image_xy"].numpy(), depth.numpy()
                tree = cKDTree(xy)
                for i in torch.nonzero(~found & seen)[:, 0].tolist():
                    near = [j for j in tree.query_ball_point(xy[i], 16.0, p=np.inf) if z[i] > z[j] * 1.2 + 0.3]
                    gaps = np.abs(xy[near] - xy[i]).max(axis=1) if near else [np.inf]
                    miss_distance.append(float(np.min(gaps)))
    out: dict[str, dict[str, float]] = {}
    for rule, (tp, fp, fn, fn_seen) in counts.items():
        out[rule] = {
            "precision": tp / max(1, tp + fp),
            "recall": tp / max(1, tp + fn),
            "recall_lidar_visible_occluders": tp / max(1, tp + fn_seen),
        }
    distance = np.asarray(miss_distance)
    out["summary"] = {
        "seed": seed,
        "frames": num_frames,
        "offset_factor": offset_factor,
        "occluded_per_frame": occluded_total / num_frames,
        "share_lidar_invisible_occluders": 1.0 - seen_total / max(1, occluded_total),
        "misses_seen_median_distance_px": float(np.median(distance)) if distance.size else float("nan"),
        "misses_seen_within_6px": float(np.mean(distance <= 6.0)) if distance.size else float("nan"),
    }
    return out


def figure(frames: list[Frame], table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(15, 9.5))
    for row, frame in enumerate(frames):
        ax = fig.add_subplot(3, 1, row + 1)
        occluded = SplineWarp(occlusion="drop").occluded(frame.source_xy, frame.depth)[0]
        xy = frame.source_xy[0]
        ax.imshow(frame.image, extent=(0, IMAGE_SIZE[1], IMAGE_SIZE[0], 0))
        ax.scatter(
            xy[~occluded, 0],
            xy[~occluded, 1],
            s=0.4,
            c=frame.depth[0, ~occluded],
            cmap="viridis_r",
            vmin=3,
            vmax=50,
            linewidths=0,
        )
        ax.scatter(xy[occluded, 0], xy[occluded, 1], s=3, c="red", linewidths=0)
        ax.set_title(
            f"KITTI {frame.name}: {int(occluded.sum())} of {len(occluded)} correspondences hidden from the "
            "camera (red; others coloured by depth)"
        )
        ax.set_axis_off()
    ax = fig.add_subplot(3, 2, 5)
    ax2 = fig.add_subplot(3, 2, 6)
    for config in CONFIGS:
        median = [table[(n, config, "input")][0] for n in NUM_CONTROL_POINTS]
        edge = [table[(n, config, "input")][2] for n in NUM_CONTROL_POINTS]
        style = "-" if config[2] == "hybrid" else "--"
        label = "/".join(config) + (" (paper)" if config == PAPER else "")
        ax.plot(NUM_CONTROL_POINTS, median, style, marker="o", ms=3, label=label)
        ax2.plot(NUM_CONTROL_POINTS, edge, style, marker="o", ms=3, label=label)
    for axis, what in ((ax, "median"), (ax2, "p90 next to discontinuities")):
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xticks(NUM_CONTROL_POINTS, [str(n) for n in NUM_CONTROL_POINTS])
        axis.set_xlabel("control points N")
        axis.set_ylabel(f"held-out error, {what} (px)")
        axis.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=72)  # a photo in a PNG: keep the committed file small


def markdown(
    table: dict,
    blocks: dict,
    floors: dict,
    facts: dict,
    occluded: dict,
    synthetic: dict,
    command: str,
    seconds: float,
    splits: int,
) -> str:
    def cell(key: tuple, source: dict | None = None) -> str:
        median, p90, edge = (table if source is None else source)[key]
        return f"{median:.2f} / {p90:.2f} / {edge:.2f}"

    strides = [level for level in LEVELS if level != "input"]

    def name(config: tuple) -> str:
        return "/".join(config) + (" **(paper)**" if config == PAPER else "")

    lines = [
        "# Feature-warp cross-validation on the bundled KITTI frames",
        "",
        f"Made by `{command}` ({seconds:.0f} s, torch {torch.__version__}, {torch.get_num_threads()} thread(s)).",
        "",
        f"Protocol: per frame (000000, 000001) and split ({splits} random splits each), hold out 20% of the "
        "in-image correspondences, fit on the rest, measure the image-position error (px) at the held-out ones; "
        "pooled over frames and splits. Cells are **median / p90 / p90 next to a depth discontinuity** (a "
        "4-neighbour range pixel more than 1 m nearer or farther). At the strides, the error of a feature pixel is "
        "the distance between the position the module samples at and the mean true position of the held-out range "
        "pixels it covers. Configurations are sampler / occlusion / mode.",
        "",
        "## N = 48 (the paper's choice), every configuration",
        "",
        "| configuration | " + " | ".join(LEVELS) + " |",
        "|---|" + "---|" * len(LEVELS),
    ]
    for config in CONFIGS:
        lines.append(f"| {name(config)} | " + " | ".join(cell((48, config, level)) for level in LEVELS) + " |")
    paper, best = table[(48, PAPER, "input")], table[(48, ("fps", "keep", "hybrid"), "input")]
    lines += [
        "",
        f"Targets at N = 48, input resolution: best configuration (fps/keep/hybrid) median {best[0]:.2f} px (target "
        f"< 1.5), discontinuity p90 {best[2]:.2f} px vs the paper's {paper[2]:.2f} px: "
        f"{100 * (1 - best[2] / paper[2]):.0f}% lower (target >= 30%).",
        "",
        "The floor of the stride metric: even the mean of *all* covered correspondences (held-out ones included) "
        "is this far from the mean of the held-out ones, because the held-out pixels of a footprint are a random "
        "subset of it (median / p90): "
        + ", ".join(f"{level} {m:.2f} / {p:.2f}" for level, (m, p) in floors.items())
        + ". Below about that, no warp can score at the strides; the input resolution has no such floor.",
        "",
        "Reading the stride columns: with single range pixels held out, a feature pixel's held-out pixels are a "
        "random part of its footprint and its training pixels the rest, so the hybrid's mean of the training "
        "pixels is biased *away* from the held-out mean (with one of four pixels held out, by 4/3 of the floor, "
        "before any error of its own), while a spline that is right at the footprint's centre is not. That is why "
        "at the strides the hybrid sits at 1.3-1.5 times the floor and a 192- or 384-point spline can beat it. "
        "Deployed, nothing is held out: the hybrid then returns exactly the mean position of the range pixels a "
        "fully covered feature pixel covers (tested in `tests/geo/test_hybrid.py`), the quantity this metric "
        "approximates. The next table holds out whole footprints instead, which measures what the strides do "
        "depend on: filling feature pixels without "
        "correspondences from their neighbours.",
        "",
        "## Strides with whole footprints held out, N = 48",
        "",
        "Per level, 20% of the feature pixels that hold correspondences lose all of them (a hole of one feature "
        "pixel); error at those feature pixels against the mean true position of the range pixels they cover.",
        "",
        "| configuration | " + " | ".join(strides) + " |",
        "|---|" + "---|" * len(strides),
    ]
    for config in CONFIGS:
        lines.append(f"| {name(config)} | " + " | ".join(cell((48, config, lv), blocks) for lv in strides) + " |")
    lines += [
        "",
        "All N, the paper's configuration and the hybrid (fps/keep/hybrid):",
        "",
        "| N | configuration | " + " | ".join(strides) + " |",
        "|---|---|" + "---|" * len(strides),
    ]
    for num in NUM_CONTROL_POINTS:
        for config in (PAPER, ("fps", "keep", "hybrid")):
            lines.append(
                f"| {num} | {name(config)} | " + " | ".join(cell((num, config, lv), blocks) for lv in strides) + " |"
            )
    lines += [
        "",
        "## All N",
        "",
        "| N | configuration | " + " | ".join(LEVELS) + " |",
        "|---|---|" + "---|" * len(LEVELS),
    ]
    for num in NUM_CONTROL_POINTS:
        for config in CONFIGS:
            lines.append(f"| {num} | {name(config)} | " + " | ".join(cell((num, config, lv)) for lv in LEVELS) + " |")
    lines += [
        "",
        '## The paper\'s configuration fitted on all correspondences (docs/paper.md "The feature warp")',
        "",
        "| N | median | p90 | paper median |",
        "|---|---|---|---|",
    ]
    facts_median = {4: 22, 24: 9, 48: 3.4, 96: 2.0, 192: 1.4, 384: 1.2}
    for num, (median, p90) in facts.items():
        lines.append(f"| {num} | {median:.2f} | {p90:.2f} | {facts_median[num]} |")
    lines += [
        "",
        "## Occluded correspondences (`camera_occlusion_mask`, defaults: footprint (rx, ry) = (1, 2) px, bracket "
        "(sx, sy) = (8, 10) px, hidden when > 1.2 x nearer + 0.3 m)",
        "",
        "| frame | correspondences | occluded |",
        "|---|---|---|",
    ]
    for frame_name, (total, count) in occluded.items():
        lines.append(f"| {frame_name} | {total} | {count} |")
    lines += [
        "",
        "Figure: `experiments/warp_cross_validation.png` (occluded correspondences in red on both frames; held-out "
        "error against N for every configuration).",
        "",
        "## `camera_occlusion_mask` on synthetic scenes (true visibility from the generator)",
        "",
        "| scenes | occluded per frame | rule | precision | recall | recall, occluders the LiDAR returns from |",
        "|---|---|---|---|---|---|",
    ]
    for set_name, result in synthetic.items():
        summary = result["summary"]
        for rule in OCCLUSION_RULES:
            r = result[rule]
            lines.append(
                f"| {set_name}, {summary['frames']} frames | {summary['occluded_per_frame']:.0f} | {rule} | "
                f"{r['precision']:.3f} | {r['recall']:.3f} | {r['recall_lidar_visible_occluders']:.3f} |"
            )
    held_out = synthetic["seed 23 (held out)"]["summary"]
    tripled = synthetic["seed 23, camera-LiDAR offset x3"][next(iter(OCCLUSION_RULES))]
    lines += [
        "",
        '"Occluders the LiDAR returns from": material dropout < 0.8; the others are bicycle tubes and tyres '
        f"({100 * held_out['share_lidar_invisible_occluders']:.0f}% of the occluded correspondences on the held-out "
        "set), which leave almost no LiDAR trace. The defaults' misses among the rest lie at a median "
        f"{held_out['misses_seen_median_distance_px']:.1f} px (Chebyshev) from the nearest point that hides them, "
        f"{100 * held_out['misses_seen_within_6px']:.0f}% within 6 px, one beam spacing: in the band between the "
        "last foreground sample and the first background one, where the samples cannot tell where the silhouette "
        "falls; the others have no such point within 6 px (a sparse or missed occluder). With the camera-LiDAR "
        f"offset tripled (three times the parallax, the same sampling) precision {tripled['precision']:.2f}, "
        f"recall {tripled['recall']:.2f}. 0.9 for both is not reached.",
    ]
    return "\n".join(lines) + "\n"


def cost_table(path: Path) -> list[str]:
    """The benchmark's result (``benchmarks/test_bench_warp_modes.py --benchmark-json PATH``) as markdown lines."""
    data = json.loads(path.read_text())
    groups: dict[str, dict[str, dict]] = {}
    for entry in data["benchmarks"]:
        groups.setdefault(entry["group"], {})[entry["param"]] = entry["stats"]
    threads = {entry["extra_info"].get("threads") for entry in data["benchmarks"]}
    lines = [
        "## Cost (pytest-benchmark, one run, every option beside the paper's configuration)",
        "",
        f"`OMP_NUM_THREADS=1 python -m pytest benchmarks/test_bench_warp_modes.py --benchmark-enable "
        f"--benchmark-only --benchmark-json=...` on {data['machine_info']['cpu'].get('brand_raw', 'a CPU')}, "
        f"{'/'.join(map(str, sorted(threads)))} thread(s), {data['datetime'][:16]}; on a shared 2-core machine "
        "single rounds vary by up to 2x in the short fit+positions group (compare min and median). B = 8 copies "
        "of frame 000000, N = 48. Cells: median ms (min ms), ratio of medians to the paper's.",
        "",
        "| option | " + " | ".join(groups) + " |",
        "|---|" + "---|" * len(groups),
    ]
    params = list(next(iter(groups.values())))
    for param in params:
        cells = []
        for stats in groups.values():
            ratio = stats[param]["median"] / stats["paper"]["median"]
            cells.append(f"{1000 * stats[param]['median']:.0f} ({1000 * stats[param]['min']:.0f}), x{ratio:.2f}")
        lines.append(f"| {param} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--splits", type=int, default=3, help="random 80/20 splits per frame")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=HERE / "warp_cross_validation")
    parser.add_argument("--benchmark-json", type=Path, help="add the cost table of benchmarks/test_bench_warp_modes.py")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    frames = [load_frame(name) for name in samples.KITTI_OBJECT_FRAMES]
    table, floors = cross_validate(frames, args.splits)
    blocks = cross_validate_footprints(frames, args.splits)
    facts = fit_on_all(frames)
    warp = SplineWarp(occlusion="drop")
    occluded = {f.name: (f.target_xy.shape[1], int(warp.occluded(f.source_xy, f.depth).sum())) for f in frames}
    synthetic = {name: synthetic_occlusion(*spec) for name, spec in SYNTHETIC_SETS.items()}
    figure(frames, table, args.out.with_suffix(".png"))
    seconds = time.perf_counter() - start
    command = "python experiments/warp_cross_validation.py" + (f" --splits {args.splits}" if args.splits != 3 else "")
    if args.benchmark_json is not None:
        command += f" --benchmark-json {args.benchmark_json.name} (the benchmark's JSON)"
    text = markdown(table, blocks, floors, facts, occluded, synthetic, command, seconds, args.splits)
    if args.benchmark_json is not None:
        text = text.replace("## All N\n", "\n".join(cost_table(args.benchmark_json)) + "\n## All N\n", 1)
    args.out.with_suffix(".md").write_text(text)
    raw = {"/".join(map(str, (n, *c, lv))): v for (n, c, lv), v in table.items()}
    raw.update({"/".join(map(str, (n, *c, lv, "footprints"))): v for (n, c, lv), v in blocks.items()})
    args.out.with_suffix(".json").write_text(
        json.dumps(
            {"table": raw, "floors": floors, "facts": facts, "occluded": occluded, "synthetic": synthetic}, indent=1
        )
    )
    print(args.out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
