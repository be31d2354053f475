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
