"""The on-disk sample cache: keyed on its files (a changed or now-corrupt frame is never served from it), killed
or size-limited writes, a damaged cache file."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch
from faultkit import run_child, sha

from fuseseg.config import load_config
from fuseseg.engine import data as data_module
from fuseseg.engine.data import build_dataset
from fuseseg_geo import samples

KITTI = samples.kitti_object_root() / "training"


@pytest.fixture
def kitti(tmp_path: Path) -> Path:
    """A copy of the two bundled KITTI object frames (so that a test may change them)."""
    root = tmp_path / "kitti"
    shutil.copytree(KITTI, root / "training")
    return root


@pytest.fixture
def kitti_one(kitti: Path) -> Path:
    """The copy with frame 000000 only (the cheaper setting for tests that do not compare frames)."""
    for path in (kitti / "training").rglob("000001.*"):
        path.unlink()
    return kitti


def _config(root: Path, cache: Path) -> object:
    sets = ["data.source=kitti-object", f"data.root={root}", "data.train_split=all", f"data.cache_dir={cache}",
            "data.range_width=64", "data.image_scale=0.25"]  # fmt: skip
    return load_config(overrides=sets).data


def _cache_file(cache: Path) -> Path:
    (found,) = [p for p in cache.iterdir() if p.suffix == ".pt"]
    return found


def test_a_changed_frame_is_prepared_afresh_and_an_unchanged_one_is_not(
    kitti: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    cfg = _config(kitti, cache)
    first = build_dataset(cfg, "train", train=False)
    stored = sha(_cache_file(cache))
    capsys.readouterr()

    # Same content, new modification time: served from the cache (which records the new time).
    bin0 = kitti / "training" / "velodyne" / "000000.bin"
    os.utime(bin0, ns=(1_000_000_000, 1_000_000_000))
    again = build_dataset(cfg, "train", train=False)
    assert "prepared afresh" not in capsys.readouterr().err
    assert torch.equal(again[0]["range_image"], first[0]["range_image"])

    # Other content (one point fewer): that frame is prepared from its file; the other frame is kept.
    bin0.write_bytes(bin0.read_bytes()[:-16])
    hashed: list[Path] = []
    real_sha256 = data_module._sha256
    monkeypatch.setattr(data_module, "_sha256", lambda path: hashed.append(Path(path)) or real_sha256(path))
    changed = build_dataset(cfg, "train", train=False)
    monkeypatch.setattr(data_module, "_sha256", real_sha256)
    assert hashed == [bin0]  # the changed file, read once: for the check, the note and the new manifest
    err = capsys.readouterr().err
    assert f"1 of 2 frames changed on disk ({bin0} changed); prepared afresh" in err
    assert not torch.equal(changed[0]["range_image"], first[0]["range_image"])
    assert torch.equal(changed[1]["range_image"], first[1]["range_image"])
    assert sha(_cache_file(cache)) != stored

    # A now-corrupt sweep is the loader's error naming the file, not a stale sample from the cache.
    bin0.write_bytes(bin0.read_bytes()[:-3])
    with pytest.raises(ValueError, match=f"{bin0}: .* is not a multiple of 16"):
        build_dataset(cfg, "train", train=False)
    (kitti / "training" / "label_2" / "000001.txt").unlink()
    with pytest.raises(FileNotFoundError, match="000001.txt"):
        build_dataset(cfg, "train", train=False)


def test_a_damaged_cache_file_is_rebuilt(kitti_one: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "cache"
    cfg = _config(kitti_one, cache)
    first = build_dataset(cfg, "train", train=False)
    path = _cache_file(cache)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    capsys.readouterr()
    again = build_dataset(cfg, "train", train=False)
    assert f"cache {path} is not usable" in capsys.readouterr().err
    assert torch.equal(again[0]["image"], first[0]["image"])
    assert build_dataset(cfg, "train", train=False) is not None and "not usable" not in capsys.readouterr().err


@pytest.mark.parametrize("point", ["mid-write", "before-rename"])
def test_kill_9_during_the_cache_write_leaves_no_cache_and_the_next_run_builds_it(
    kitti_one: Path, tmp_path: Path, point: str
) -> None:
    kitti = kitti_one
    cache = tmp_path / "cache"
    script = f"""
        from fuseseg.config import load_config
        from fuseseg.engine.data import build_dataset
        sets = ["data.source=kitti-object", "data.root={kitti}", "data.train_split=all", "data.cache_dir={cache}",
                "data.range_width=64", "data.image_scale=0.25"]
        build_dataset(load_config(overrides=sets).data, "train", train=False)
        print("not reached")
        """
    proc = run_child(script, kill_at=point)
    assert proc.returncode == -9 and "not reached" not in proc.stdout, proc.stderr
    assert [p.suffix for p in cache.iterdir()] == [".tmp"]  # no cache file, only the dead writer's temporary file
    data = build_dataset(_config(kitti, cache), "train", train=False)
    assert len(data) == 1  # type: ignore[arg-type]
    assert [p.suffix for p in cache.iterdir()] == [".pt"]  # built, and the leftover cleaned


def test_a_cache_that_cannot_be_written_is_skipped(kitti_one: Path, tmp_path: Path) -> None:
    kitti, cache = kitti_one, tmp_path / "cache"
    script = f"""
        from fuseseg.config import load_config
        from fuseseg.engine.data import build_dataset
        sets = ["data.source=kitti-object", "data.root={kitti}", "data.train_split=all", "data.cache_dir={cache}",
                "data.range_width=64", "data.image_scale=0.25"]
        data = build_dataset(load_config(overrides=sets).data, "train", train=False)
        print(len(data), tuple(data[0]["range_image"].shape))
        """
    proc = run_child(script, fsize=100_000)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["1", "(5,", "64,", "64)"]
    assert "the file size limit" in proc.stderr and "continuing without the disk cache" in proc.stderr
    assert not list(cache.iterdir())
