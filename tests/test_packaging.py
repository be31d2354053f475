"""The wheel builds, installs into a fresh virtual environment and imports with its package data."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHECK = """
import fuseseg, fuseseg_geo, fuseseg.data
from fuseseg_geo import RangeProjector, samples
import numpy as np
root = samples.kitti_object_root()
assert str(root).startswith(SITE), root
points = np.fromfile(root / "training/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
assert RangeProjector()(points).mask.float().mean() > 0.85
assert len(fuseseg.data.split_names("val")) == 2791
print(fuseseg_geo.__version__)
"""


def test_wheel_installs_into_a_fresh_venv(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
    )
    (wheel,) = tmp_path.glob("fuseseg-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for required in (
        "fuseseg_geo/py.typed",
        "fuseseg/py.typed",
        "fuseseg_geo/samples/kitti_object/training/velodyne/000001.bin",
        "fuseseg_geo/samples/squeezeseg_npy/2011_09_26_0001_0000000010.npy",
        "fuseseg/data/splits/train.txt",
    ):
        assert required in names, required

    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    # the dependencies (torch, kornia, ...) come from the test environment; the project itself only from the wheel
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)], check=True
    )
    out = subprocess.run(
        [str(python), "-c", f"SITE = {str(site)!r}\n" + CHECK], cwd=tmp_path, check=True, capture_output=True, text=True
    )
    assert out.stdout.strip() == "0.1.0"
