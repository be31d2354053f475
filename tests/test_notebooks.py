"""The notebooks: committed without outputs, and each one runs top to bottom (small mode, as CI runs them).

Execution uses the runner of ``scripts/make_figures.py`` (the command that makes the README's figures), in a
kernel of this interpreter, with ``FUSESEG_NOTEBOOK_SCALE=small`` and no figure folder, so nothing is written into
the repository.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
EXPECTED = ("01_range_image", "02_spline_warp", "03_fuseseg", "04_plug_in_your_model", "05_any_rig")


def _load_runner():
    spec = importlib.util.spec_from_file_location("make_figures", ROOT / "scripts" / "make_figures.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


runner = _load_runner()
NOTEBOOKS = runner.notebook_paths()


def test_every_notebook_is_there():
    assert tuple(p.stem for p in NOTEBOOKS) == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert code, f"{path.name} has no code cell"
    for number, cell in enumerate(code, 1):
        assert cell.get("outputs") == [], f"{path.name}: code cell {number} carries outputs; clear them"
        assert cell.get("execution_count") is None, f"{path.name}: code cell {number} has an execution count"
    assert notebook.metadata.get("kernelspec", {}).get("name") == "python3"


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory):
    """A kernelspec that runs this interpreter, found first on JUPYTER_PATH (a user's own ``python3`` spec may
    point at another Python)."""
    base = tmp_path_factory.mktemp("jupyter")
    spec = base / "kernels" / "fuseseg-notebook-test"
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec / "kernel.json").write_text(json.dumps({"argv": argv, "display_name": "fuseseg test", "language": "python"}))
    return base, "fuseseg-notebook-test"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_small_mode(path, kernel_name, monkeypatch):
    base, name = kernel_name
    monkeypatch.setenv("JUPYTER_PATH", str(base))
    monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")  # quiet the debugger's frozen-modules note
    notebook, seconds = runner.run_notebook(path, scale="small", figures_dir=None, timeout=300, kernel_name=name)
    errors = [out for cell in notebook.cells for out in cell.get("outputs", []) if out.get("output_type") == "error"]
    assert not errors, errors
    print(f"{path.name}: {seconds:.1f} s (small)")
