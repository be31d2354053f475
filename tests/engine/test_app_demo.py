"""The demo end to end in its tiny smoke mode (the full run is measured by hand: see .notes/app_readme.md)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fuseseg.engine.demo import run_demo


def test_quick_demo_writes_the_table_and_pictures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    summary = run_demo(tmp_path, quick=True)
    out = capsys.readouterr().out
    assert "under 10 minutes on 2 CPU cores" in out.splitlines()[1]  # said up front
    assert "| sqseg |" in out and "| fuseseg |" in out
    assert [r["method"] for r in summary["rows"]] == ["sqseg", "fuseseg"]
    for name in ("comparison.md", "comparison.json", "loss_curve.png", "sample_0_range.png", "sample_0_camera.png",
                 "demo.json"):  # fmt: skip
        assert (tmp_path / name).stat().st_size > 0, name
    assert json.loads((tmp_path / "demo.json").read_text())["wall_s"] > 0
    assert summary["geometry"] is not None and list((tmp_path / "geometry").glob("*.png"))
