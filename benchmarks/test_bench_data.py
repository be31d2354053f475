"""Data pipeline cost per sample beside the I/O floor, both measured in the same run, one torch thread.

    .venv/bin/pytest benchmarks/test_bench_data.py --benchmark-enable --benchmark-only \
        --benchmark-json=benchmarks/data.json

The I/O floor of a KITTI object frame is what no loader can skip: reading its ``.bin`` (``np.fromfile``) and
decoding its PNG (``cv2.imread``). Groups:

- ``kitti object <frame>``: the floor, then ``KittiObjectDataset[i]`` (read, labels from the boxes, range
  projection, correspondences); ``extra_info["ratio_to_io_floor"]`` is the ratio of the sample's median to the
  median of the floor re-read before each of its rounds (untimed by the benchmark, timed by the test): floor and
  sample alternate, so a machine shared with other jobs loads both alike and the ratio holds where the absolute
  times drift (``ratio_to_floor_test`` is the ratio to the separate floor test, measured before);
- ``kitti object stages``: each stage of frame 000001 alone (sweep, image, box labels, ``build_sample``), with its
  ratio to that frame's floor;
- ``synthetic``: one ``SyntheticScenes`` sample (a new index every round, nothing cached but the per-camera pixel
  rays), with its ratio to the mean KITTI floor as a common yardstick (a synthetic sample reads no file).

Run the file in order (the default): the ratios read the floors measured before them.
"""

from __future__ import annotations

import itertools
import time

import cv2
import numpy as np
import pytest
import torch

from fuseseg.data import KittiObjectDataset, SyntheticScenes
from fuseseg.data.boxes import label_points
from fuseseg.data.kitti_io import read_image, read_velodyne
from fuseseg.data.sample import build_sample
from fuseseg_geo import samples

ROOT = samples.kitti_object_root()
FRAMES = tuple(samples.KITTI_OBJECT_FRAMES)
FLOORS: dict[str, float] = {}


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def _median(benchmark) -> float | None:
    return None if benchmark.stats is None else benchmark.stats.stats.median  # None: --benchmark-disable


def _ratio(benchmark, floor: float | None) -> None:
    median = _median(benchmark)
    if median is not None and floor:
        benchmark.extra_info["ratio_to_io_floor"] = round(median / floor, 3)
        benchmark.extra_info["ms_per_sample"] = round(median * 1e3, 2)


def _paths(frame: str) -> tuple[str, str]:
    base = ROOT / "training"
    return str(base / "velodyne" / f"{frame}.bin"), str(base / "image_2" / f"{frame}.png")


def _floor_reader(frame: str):
    """What no loader can skip: the sweep's float32 rows and the decoded PNG."""
    sweep, image = _paths(frame)
    return lambda: (np.fromfile(sweep, dtype=np.float32), cv2.imread(image, cv2.IMREAD_UNCHANGED))


@pytest.mark.parametrize("frame", FRAMES)
def test_io_floor(benchmark, frame):
    benchmark.group = f"kitti object {frame}"
    points, pixels = benchmark.pedantic(_floor_reader(frame), rounds=20, warmup_rounds=2)
    assert points.size % 4 == 0 and pixels.ndim == 3
    median = _median(benchmark)
    if median is not None:
        FLOORS[frame] = median
        benchmark.extra_info["ms_per_sample"] = round(median * 1e3, 2)


@pytest.mark.parametrize("frame", FRAMES)
def test_kitti_object_sample(benchmark, frame):
    benchmark.group = f"kitti object {frame}"
    data = KittiObjectDataset(ROOT, [frame])
    read_floor, floors = _floor_reader(frame), []

    def floor_before_round():  # pedantic's setup: run before every round, outside the sample's timing
        start = time.perf_counter()
        read_floor()
        floors.append(time.perf_counter() - start)

    rounds, warmup = 30, 2
    sample = benchmark.pedantic(lambda: data[0], setup=floor_before_round, rounds=rounds, warmup_rounds=warmup)
    assert sample["range_image"].shape == (5, 64, 512)
    median = _median(benchmark)
    if median is not None:
        floor = float(np.median(floors[warmup : warmup + rounds]))
        _ratio(benchmark, floor)
        benchmark.extra_info["io_floor_ms"] = round(floor * 1e3, 2)
        if FLOORS.get(frame):
            benchmark.extra_info["ratio_to_floor_test"] = round(median / FLOORS[frame], 3)


@pytest.mark.parametrize("stage", ["sweep", "image", "box labels", "build_sample"])
def test_kitti_object_stage(benchmark, stage):
    benchmark.group = "kitti object stages"
    frame = "000001"
    data = KittiObjectDataset(ROOT, [frame])
    sweep_path, image_path = _paths(frame)
    points, image = read_velodyne(sweep_path), read_image(image_path)
    calibration = data.calibration(0)
    labels = torch.zeros(points.shape[0], dtype=torch.int64)
    run = {
        "sweep": lambda: read_velodyne(sweep_path),
        "image": lambda: read_image(image_path),
        "box labels": lambda: label_points(points, data.boxes(0, calibration), data.class_map),
        "build_sample": lambda: build_sample(points, labels, image, calibration, projector=data.projector, name=frame),
    }[stage]
    benchmark.pedantic(run, rounds=20, warmup_rounds=2)
    _ratio(benchmark, FLOORS.get(frame))


def test_synthetic_sample(benchmark):
    benchmark.group = "synthetic"
    data = SyntheticScenes(10_000, seed=0)
    indices = itertools.count()
    sample = benchmark.pedantic(lambda: data[next(indices)], rounds=10, warmup_rounds=1)
    assert sample["range_image"].shape == (5, 64, 512)
    _ratio(benchmark, float(np.mean(list(FLOORS.values()))) if FLOORS else None)
