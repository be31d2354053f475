"""The two wheels build, install into a clean virtual environment and work with only what they declare.

``fuseseg`` (the application: fuseseg and fuseseg_geo, with opencv, pyyaml, tqdm) is built from the repository's
root; ``fuseseg-geo`` (the geometry library alone: torch, numpy, kornia) from ``packaging/fuseseg-geo``. Each is
installed with ``--no-deps`` into a fresh ``python -m venv`` (no system site packages); its declared requirements
and theirs, read from the wheel's METADATA, are the only packages the environment sees: they are linked one by
one from the test environment (no download, no index), so an undeclared import fails here as it would for a user.
"""

from __future__ import annotations

import importlib.metadata as metadata
import re
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]

APP_CHECK = """
import fuseseg, fuseseg_geo, fuseseg.data
from fuseseg_geo import RangeProjector, samples
import numpy as np
root = samples.kitti_object_root()
assert str(root).startswith(SITE), root
points = np.fromfile(root / "training/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
assert RangeProjector()(points).mask.float().mean() > 0.85
assert len(fuseseg.data.split_names("val")) == 2791
from fuseseg.cli import main
assert main(["train", "--print-config", "--set", "model.variant=sqseg"]) == 0
print(fuseseg_geo.__version__)
"""

GEO_CHECK = """
import importlib.util
import numpy as np
import fuseseg_geo
from fuseseg_geo import LidarCameraCalibration, RangeProjector, SplineWarp, samples
root = samples.kitti_object_root() / "training"
assert str(root).startswith(SITE), root
points = np.fromfile(root / "velodyne/000001.bin", dtype=np.float32).reshape(-1, 4)
calib = LidarCameraCalibration.from_kitti_object(root / "calib/000001.txt")
range_image = RangeProjector(64, 512)(points)
corr = calib.correspondences(range_image, image_size=(375, 1242))
target, source = corr.range_xy[corr.valid][None], corr.image_xy[corr.valid][None]
warp = SplineWarp(num_control_points=48)
error = (warp.positions(warp.fit(target, source), target) - source).norm(dim=-1).median()
assert 2.5 < float(error) < 4.5, float(error)
absent = [m for m in ("fuseseg", "cv2", "yaml", "tqdm", "scipy") if importlib.util.find_spec(m) is not None]
assert not absent, absent
print(fuseseg_geo.__version__)
"""


def _key(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _build(project: Path, out: Path) -> Path:
    flags = ["-q", "--no-deps", "--no-build-isolation", "-w", str(out)]
    subprocess.run([sys.executable, "-m", "pip", "wheel", *flags, str(project)], check=True)
    (wheel,) = out.glob("*.whl")
    return wheel


def _requirements(wheel: Path) -> list[str]:
    """The wheel's own ``Requires-Dist`` lines without extras (what ``pip install wheel`` would pull)."""
    with zipfile.ZipFile(wheel) as archive:
        (name,) = [n for n in archive.namelist() if n.endswith(".dist-info/METADATA")]
        lines = archive.read(name).decode().splitlines()
    reqs = [Requirement(line.split(":", 1)[1].strip()) for line in lines if line.startswith("Requires-Dist:")]
    return [r.name for r in reqs if r.marker is None or r.marker.evaluate({"extra": ""})]


def _closure(names: list[str]) -> dict[str, metadata.Distribution]:
    """The installed distributions of ``names`` and of everything they require (markers evaluated here)."""
    found: dict[str, metadata.Distribution] = {}
    todo = list(names)
    while todo:
        name = todo.pop()
        if _key(name) in found:
            continue
        dist = metadata.distribution(name)
        found[_key(name)] = dist
        for line in dist.requires or []:
            req = Requirement(line)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return found


def _clean_venv(tmp_path: Path, wheel: Path) -> tuple[Path, Path]:
    """A fresh venv holding ``wheel`` and links to its declared requirements only; returns (python, site)."""
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False, system_site_packages=False)
    python = env_dir / "bin" / "python"
    query = [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]
    site = Path(subprocess.run(query, check=True, capture_output=True, text=True).stdout.strip())
    deps = tmp_path / "deps"
    deps.mkdir()
    source = Path(sysconfig.get_paths()["purelib"])
    for dist in _closure(_requirements(wheel)).values():
        tops = {Path(str(f)).parts[0] for f in dist.files or []} - {"..", "__pycache__"}
        for top in tops:
            if (source / top).exists() and not top.endswith(".pth") and not (deps / top).exists():
                (deps / top).symlink_to(source / top)
    (site / "declared_deps.pth").write_text(f"{deps}\n")
    install = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)]
    subprocess.run(install, check=True)
    return python, site


def _run(python: Path, site: Path, check: str, cwd: Path) -> str:
    # -I: isolated mode (no user site, no PYTHON* variables, not the current folder): only the venv counts.
    cmd = [str(python), "-I", "-c", f"SITE = {str(site)!r}\n" + check]
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_geometry_library_installs_with_torch_numpy_kornia_only(tmp_path: Path) -> None:
    wheel = _build(ROOT / "packaging" / "fuseseg-geo", tmp_path / "dist")
    assert sorted(_key(r) for r in _requirements(wheel)) == ["kornia", "numpy", "torch"]
    names = zipfile.ZipFile(wheel).namelist()
    assert "fuseseg_geo/samples/kitti_object/training/velodyne/000001.bin" in names
    assert not any(n.startswith("fuseseg/") for n in names) and not any(n.endswith(".pyc") for n in names)
    python, site = _clean_venv(tmp_path, wheel)
    assert _run(python, site, GEO_CHECK, tmp_path) == "0.1.0"


def test_application_wheel_installs_with_what_it_declares(tmp_path: Path) -> None:
    wheel = _build(ROOT, tmp_path / "dist")
    declared = sorted(_key(r) for r in _requirements(wheel))
    assert declared == ["kornia", "numpy", "opencv-python-headless", "pyyaml", "torch", "tqdm"]
    names = zipfile.ZipFile(wheel).namelist()
    for required in (
        "fuseseg_geo/py.typed",
        "fuseseg/py.typed",
        "fuseseg_geo/samples/kitti_object/training/velodyne/000001.bin",
        "fuseseg_geo/samples/squeezeseg_npy/2011_09_26_0001_0000000010.npy",
        "fuseseg/data/splits/train.txt",
        "fuseseg/configs/default.yaml",
    ):
        assert required in names, required
    python, site = _clean_venv(tmp_path, wheel)
    assert _run(python, site, APP_CHECK, tmp_path).splitlines()[-1] == "0.1.0"
