"""Shared fixtures of the model tests: devices and seeding."""

from __future__ import annotations

import pytest
import torch

CUDA = torch.cuda.is_available()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # Models are built without ImageNet weights on purpose; the warning itself is tested explicitly.
    for item in items:
        if "tests/models" in str(item.fspath):
            item.add_marker(pytest.mark.filterwarnings("ignore::fuseseg.models.mobilenetv2.RandomInitWarning"))


@pytest.fixture(
    params=["cpu", pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not CUDA, reason="needs CUDA")])]
)
def device(request: pytest.FixtureRequest) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def kitti_samples() -> list[dict]:
    """The two bundled KITTI object frames as data-pipeline samples (range image 64 x 512, image 375 x 1242)."""
    from fuseseg.data import KittiObjectDataset
    from fuseseg_geo import samples

    data = KittiObjectDataset(samples.kitti_object_root())
    return [data[0], data[1]]


@pytest.fixture(scope="session")
def kitti_batch(kitti_samples: list[dict]) -> dict:
    """Frame 000001 (cars and a cyclist in its boxes) as a batch of one."""
    from fuseseg.data import collate

    return collate([kitti_samples[1]])


def calibrate_batchnorm(model: torch.nn.Module, *args: torch.Tensor, **kwargs: torch.Tensor) -> torch.nn.Module:
    """Give every BatchNorm the statistics of one batch, then switch the model to eval().

    Randomly initialised BatchNorm layers hold mean 0 / variance 1, so in eval() MobileNetV2's activations shrink
    block by block (features[18] ends near 1e-7): the RGB path would then hardly move the logits and a test of it
    would see nothing. One train-mode pass with a cumulative average gives O(1) features, as trained weights do.
    """
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average: after one pass, the running stats are that batch's
    model.train()
    with torch.no_grad():
        model(*args, **kwargs)
    for m in norms:
        m.momentum = 0.1
    return model.eval()


@pytest.fixture(scope="session")
def calibrate():
    return calibrate_batchnorm
