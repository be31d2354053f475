"""Generation time of one synthetic sample (budget: well under a second on this CPU), whole and by stage.

Run with ``make bench`` (or ``pytest benchmarks/test_bench_synthetic.py --benchmark-enable``). Every round
generates a *new* index, so nothing is cached between rounds; the stages run on one fixed scene.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from fuseseg.data import SyntheticScenes
from fuseseg.data.synthetic.raycast import scan
from fuseseg.data.synthetic.render import camera_visibility, render
from fuseseg.data.synthetic.scene import sample_scene


@pytest.fixture(scope="module")
def data() -> SyntheticScenes:
    torch.set_num_threads(1)  # a data-loader worker's setting; generation is numpy-bound anyway
    return SyntheticScenes(10_000, seed=0)


def test_bench_sample(benchmark, data: SyntheticScenes) -> None:
    """A complete sample: scene, sweep, image, visibility, range image and correspondences (fuseseg_geo)."""
    indices = itertools.count()
    sample = benchmark.pedantic(lambda: data[next(indices)], rounds=15, iterations=1, warmup_rounds=1)
    assert sample["range_image"].shape == (5, 64, 512)


@pytest.mark.parametrize("stage", ["scene", "lidar", "camera", "visibility"])
def test_bench_stage(benchmark, data: SyntheticScenes, stage: str) -> None:
    """Each stage on one scene, to see where the time goes."""
    rng = np.random.default_rng(0)
    scene = sample_scene(rng, data.config.scene)
    spec = data.sensor
    sweep = scan(scene, spec.inclinations_deg, spec.heights_m, rng, data.config.lidar)
    run = {
        "scene": lambda: sample_scene(np.random.default_rng(1), data.config.scene),
        "lidar": lambda: scan(scene, spec.inclinations_deg, spec.heights_m, np.random.default_rng(1)),
        "camera": lambda: render(scene, data.camera, np.random.default_rng(1), data.render_scale),
        "visibility": lambda: camera_visibility(scene, data.camera, sweep.surface, sweep.points[:, :3]),
    }[stage]
    benchmark.pedantic(run, rounds=10, iterations=1, warmup_rounds=1)


def test_bench_full_resolution_camera(benchmark, data: SyntheticScenes) -> None:
    """The camera ray cast at every pixel of 1242 x 375 (``render_scale=1.0``) instead of half resolution."""
    scene = sample_scene(np.random.default_rng(0), data.config.scene)
    benchmark.pedantic(lambda: render(scene, data.camera, np.random.default_rng(1), 1.0), rounds=5, iterations=1)


def test_bench_sample_half_size_image(benchmark) -> None:
    """A sample with ``image_scale=0.5`` (188 x 621 image, as a CPU demo might train on)."""
    data = SyntheticScenes(10_000, seed=0, image_scale=0.5)
    indices = itertools.count()
    sample = benchmark.pedantic(lambda: data[next(indices)], rounds=10, iterations=1, warmup_rounds=1)
    assert sample["image"].shape == (3, 188, 621)
