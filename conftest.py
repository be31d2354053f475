"""Doctests of the two libraries, collected here instead of by ``--doctest-modules``.

``--doctest-modules`` imports every ``.py`` file it meets, the test folders' ``conftest.py`` files too, each as a
top-level module named ``conftest``: ``pytest tests/models tests/data`` then stopped with "import file mismatch".
Only the modules of ``fuseseg_geo`` and ``fuseseg/models`` carry examples, so only they are collected.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from _pytest.doctest import DoctestModule

DOCTEST_ROOTS = tuple((Path(__file__).parent / name).resolve() for name in ("fuseseg_geo", "fuseseg/models"))


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    if file_path.suffix == ".py" and any(file_path.resolve().is_relative_to(root) for root in DOCTEST_ROOTS):
        return DoctestModule.from_parent(parent, path=file_path)
    return None
