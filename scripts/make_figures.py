"""Execute the notebooks at full size and write their key figures into docs/figures/ as PNGs.

Usage (from the repository root)::

    .venv/bin/python scripts/make_figures.py                  # all notebooks, full size, into docs/figures/
    .venv/bin/python scripts/make_figures.py 02 04            # only the notebooks whose names start so
    .venv/bin/python scripts/make_figures.py --scale small --out /tmp/figures   # a quick look

The figures are the ones the notebooks pass to ``save_figure`` (``notebooks/_config.py``); the notebooks
themselves are executed in memory and left untouched (they are committed without outputs). Each PNG is kept under
300 KB (``_config.MAX_FIGURE_BYTES``). ``--keep-executed DIR`` also writes the executed notebooks there.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
MAX_FIGURE_BYTES = 300_000


def notebook_paths(prefixes: list[str] | None = None) -> list[Path]:
    """The notebooks of ``notebooks/`` in order, optionally only those whose names start with a prefix."""
    paths = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))
    if prefixes:
        paths = [p for p in paths if any(p.name.startswith(prefix) for prefix in prefixes)]
    return paths


def run_notebook(
    path: Path,
    scale: str = "full",
    figures_dir: Path | None = None,
    timeout: int = 1800,
    kernel_name: str = "python3",
) -> tuple[object, float]:
    """Execute the notebook ``path`` top to bottom in a fresh kernel (working directory ``notebooks/``).

    Args:
        path: the ``.ipynb`` file.
        scale: ``FUSESEG_NOTEBOOK_SCALE`` for the kernel (``"full"`` or ``"small"``).
        figures_dir: ``FUSESEG_FIGURES_DIR`` for the kernel (where ``save_figure`` writes), None for no figures.
        timeout: seconds allowed per cell.
        kernel_name: the Jupyter kernel to run.

    Returns:
        the executed notebook (an ``nbformat`` node) and the wall time in seconds.

    Raises:
        nbclient.exceptions.CellExecutionError: a cell failed (the message names the cell and the error).
    """
    import nbformat
    from nbclient import NotebookClient

    notebook = nbformat.read(path, as_version=4)
    saved = {key: os.environ.get(key) for key in ("FUSESEG_NOTEBOOK_SCALE", "FUSESEG_FIGURES_DIR", "MPLBACKEND")}
    os.environ["FUSESEG_NOTEBOOK_SCALE"] = scale
    os.environ.pop("MPLBACKEND", None)  # the kernel's inline backend (Agg underneath), never a GUI
    if figures_dir is None:
        os.environ.pop("FUSESEG_FIGURES_DIR", None)
    else:
        os.environ["FUSESEG_FIGURES_DIR"] = str(figures_dir)
    start = time.perf_counter()
    try:
        client = NotebookClient(
            notebook, timeout=timeout, kernel_name=kernel_name, resources={"metadata": {"path": str(path.parent)}}
        )
        client.execute()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return notebook, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("only", nargs="*", help="notebook name prefixes (default: all), e.g. 01 03")
    parser.add_argument("--scale", default="full", choices=("full", "small", "long"), help="notebook sizes (full)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures", help="figure folder (docs/figures)")
    parser.add_argument("--keep-executed", type=Path, default=None, help="also write the executed notebooks here")
    args = parser.parse_args(argv)

    paths = notebook_paths(args.only)
    if not paths:
        print(f"no notebook matches {args.only} in {NOTEBOOKS}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    before = {p: p.stat().st_mtime for p in args.out.glob("*.png")}
    for path in paths:
        print(f"{path.name}: running ({args.scale}) ...", flush=True)
        notebook, seconds = run_notebook(path, args.scale, args.out.resolve())
        print(f"{path.name}: {seconds:.0f} s", flush=True)
        if args.keep_executed is not None:
            import nbformat

            args.keep_executed.mkdir(parents=True, exist_ok=True)
            nbformat.write(notebook, args.keep_executed / path.name)
    written = sorted(p for p in args.out.glob("*.png") if before.get(p) != p.stat().st_mtime)
    too_big = [p for p in written if p.stat().st_size > MAX_FIGURE_BYTES]
    for p in written:
        print(f"  {p.relative_to(ROOT) if p.is_relative_to(ROOT) else p}  {p.stat().st_size / 1000:.0f} KB")
    if too_big:
        print(f"figures over {MAX_FIGURE_BYTES // 1000} KB: {[p.name for p in too_big]}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
