"""Checkpoints under fire: killed writes, file-size limits, full and read-only disks, damaged and hostile files."""

from __future__ import annotations

import io
import os
import pickletools
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from faultkit import dead_pid, remount_read_only, run_child, run_cli_limited, sha

from fuseseg.cli import main
from fuseseg.config import Config, config_to_dict
from fuseseg.engine.atomic import OutputError, clean_stale_temporaries
from fuseseg.engine.checkpoint import (
    LEGACY_FORMAT,
    CheckpointError,
    capture_rng,
    convert_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from fuseseg_geo import samples


def _payload(value: float = 1.0, n: int = 50_000) -> dict:
    weight = torch.arange(n, dtype=torch.float32) * value
    return {"variant": "sqseg", "model": {"w": weight}, "config": config_to_dict(Config()), "step": int(value)}


# ------------------------------------------------------------------------------------------------ kill -9
@pytest.mark.parametrize("point", ["mid-write", "before-rename"])
def test_kill_9_during_a_checkpoint_write_keeps_the_previous_one(tmp_path: Path, point: str) -> None:
    target = save_checkpoint(tmp_path / "last.pt", _payload(1.0))
    before = sha(target)
    proc = run_child(
        f"""
        import torch
        from fuseseg.config import Config, config_to_dict
        from fuseseg.engine.checkpoint import save_checkpoint
        save_checkpoint({str(target)!r}, {{"variant": "sqseg", "model": {{"w": torch.zeros(50_000)}},
                                         "config": config_to_dict(Config())}})
        print("not reached")
        """,
        kill_at=point,
    )
    assert proc.returncode == -9 and "not reached" not in proc.stdout, proc.stderr
    assert sha(target) == before  # bit for bit the previous checkpoint
    leftovers = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert len(leftovers) == 1  # the killed writer's temporary file ...
    assert clean_stale_temporaries(tmp_path) == leftovers  # ... goes on the next run (its pid is dead)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
    assert torch.equal(load_checkpoint(target)["model"]["w"], _payload(1.0)["model"]["w"])


def test_a_live_writers_temporary_file_is_not_cleaned(tmp_path: Path) -> None:
    live = tmp_path / f".last.pt.{os.getpid()}.0123abcd.tmp"  # this process: alive
    live.write_bytes(b"partial")
    stale = tmp_path / f".last.pt.{dead_pid()}.0123abcd.tmp"
    stale.write_bytes(b"partial")
    other = tmp_path / ".notes.tmp"  # not one of ours: left alone
    other.write_bytes(b"x")
    assert clean_stale_temporaries(tmp_path) == [stale]
    assert live.exists() and other.exists()


# ------------------------------------------------------------------------------------------------ full disk
def test_file_size_limit_is_a_clear_error_and_loses_nothing(tmp_path: Path) -> None:
    target = save_checkpoint(tmp_path / "last.pt", _payload(1.0))
    before = sha(target)
    proc = run_child(
        f"""
        import torch
        from fuseseg.config import Config, config_to_dict
        from fuseseg.engine.atomic import OutputError
        from fuseseg.engine.checkpoint import save_checkpoint
        try:
            save_checkpoint({str(target)!r}, {{"variant": "sqseg", "model": {{"w": torch.zeros(50_000)}},
                                             "config": config_to_dict(Config())}})
        except OutputError as e:
            print(e)
            raise SystemExit(3)
        """,
        fsize=64 * 1024,
    )
    assert proc.returncode == 3, proc.stderr  # not killed by SIGXFSZ, not a torch "enforce fail"
    message = proc.stdout.strip()
    assert str(target) in message and "file size limit" in message and "Nothing was lost" in message
    assert "inline_container" not in message
    assert sha(target) == before and sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_training_on_a_file_size_limit_ends_with_one_line(tiny_config: Path, tmp_path: Path) -> None:
    proc = run_cli_limited("train", "--config", str(tiny_config), "--set", "model.variant=sqseg", fsize=200_000)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert re.match(r"fuseseg train: error: cannot write \S+/run/(last|best)\.pt: ", lines[-1]), lines[-1]
    assert "file size limit" in lines[-1] and "Traceback" not in proc.stderr
    assert not [p for p in (tmp_path / "run").iterdir() if p.name.endswith(".tmp")]


def test_full_disk_keeps_the_previous_checkpoint(tmpfs: Path) -> None:
    target = save_checkpoint(tmpfs / "last.pt", _payload(1.0, n=100_000))  # 400 kB of a 2 MB disk
    (tmpfs / "filler").write_bytes(b"\0" * (1_400_000))
    before = sha(target)
    with pytest.raises(OutputError, match=r"no space left on the device \(ENOSPC\). Nothing was lost") as info:
        save_checkpoint(target, _payload(2.0, n=200_000))
    assert str(target) in str(info.value)
    assert sha(target) == before and sorted(p.name for p in tmpfs.iterdir()) == ["filler", "last.pt"]


def test_read_only_folder_is_a_clear_error(tmpfs: Path) -> None:
    target = save_checkpoint(tmpfs / "last.pt", _payload(1.0))
    before = sha(target)
    remount_read_only(tmpfs)
    with pytest.raises(OutputError, match=r"read-only \(EROFS\)"):
        save_checkpoint(target, _payload(2.0))
    assert sha(target) == before


# ------------------------------------------------------------------------------------------------ damage
def test_a_flipped_bit_in_a_weight_is_refused(tmp_path: Path) -> None:
    target = save_checkpoint(tmp_path / "c.pt", _payload(1.0))
    data = bytearray(target.read_bytes())
    weight = _payload(1.0)["model"]["w"].numpy().tobytes()
    at = data.find(weight[4000:4064])  # inside the stored tensor's bytes
    assert at > 0
    data[at + 10] ^= 0x10
    target.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="fails its sha256 checksum") as info:
        load_checkpoint(target)
    assert str(target) in str(info.value)


@pytest.mark.parametrize("keep", [0, 100, 0.5, 0.99])
def test_truncated_checkpoints_are_named(tmp_path: Path, keep: float) -> None:
    target = save_checkpoint(tmp_path / "c.pt", _payload(1.0))
    data = target.read_bytes()
    target.write_bytes(data[: int(keep * len(data)) if isinstance(keep, float) else keep])
    with pytest.raises(CheckpointError, match="truncated or corrupt") as info:
        load_checkpoint(target)
    assert str(target) in str(info.value)


def test_nan_weights_are_refused(tmp_path: Path) -> None:
    payload = _payload(1.0)
    payload["model"]["w"][7] = float("nan")
    payload["model"]["b"] = torch.tensor([float("inf")])
    target = save_checkpoint(tmp_path / "c.pt", payload)
    with pytest.raises(CheckpointError, match=r"weight 'w' holds 1 NaN / infinite values \(of 50000\) and 1 more"):
        load_checkpoint(target)


# ------------------------------------------------------------------------------------------------ hostile files
class _Payload:
    """Pickles into a call that writes a marker file when unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


def _malicious(path: Path, marker: Path) -> Path:
    torch.save({"format": "fuseseg-checkpoint-v2", "variant": "sqseg", "model": {}, "x": _Payload(marker)}, path)
    return path


def test_a_pickle_payload_never_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "marker"
    evil = _malicious(tmp_path / "evil.pt", marker)
    # The payload is real: an unrestricted torch.load (in a child process) runs it.
    code = f"import torch; torch.load({str(evil)!r}, weights_only=False)"
    subprocess.run([sys.executable, "-c", code], capture_output=True, check=False, timeout=60)
    assert marker.read_text() == "ran"
    marker.unlink()

    with pytest.raises(CheckpointError, match=r"builtins.exec.*could run code, so it was not loaded"):
        load_checkpoint(evil)
    assert main(["evaluate", "--checkpoint", str(evil)]) == 2
    assert "not loaded" in capsys.readouterr().err
    kitti = samples.kitti_object_root() / "training"
    frame = ["--velodyne", str(kitti / "velodyne/000000.bin"), "--image", str(kitti / "image_2/000000.png"),
             "--calib", str(kitti / "calib/000000.txt")]  # fmt: skip
    assert main(["infer", *frame, "--checkpoint", str(evil), "--out", str(tmp_path / "out")]) == 2
    assert not marker.exists()


def test_a_hostile_data_cache_is_rebuilt_without_running(tmp_path: Path) -> None:
    from fuseseg.config import load_config
    from fuseseg.engine.data import _cache_key, build_dataset

    data_keys = {"synthetic_train_samples": 1, "range_width": 32, "image_scale": 0.125,
                 "synthetic_options": {"azimuth_steps": 128}, "cache_dir": str(tmp_path)}  # fmt: skip
    cfg = load_config(base={"data": data_keys})
    marker = tmp_path / "marker"
    cache = tmp_path / f"synthetic-train-{_cache_key(cfg.data, 'train')}.pt"
    _malicious(cache, marker)
    data = build_dataset(cfg.data, "train", train=False)
    assert len(data) == 1 and data[0]["range_image"].shape[-1] == 32  # type: ignore[arg-type]
    assert not marker.exists()


def test_legacy_checkpoints_are_refused_then_converted_without_running(tmp_path: Path) -> None:
    old = tmp_path / "old.pt"
    rng = capture_rng()
    model = {"w": torch.randn(10), "b": torch.arange(3)}
    torch.save({"format": LEGACY_FORMAT, "variant": "sqseg", "model": model, "config": config_to_dict(Config()),
                "rng": rng, "step": 7}, old)  # fmt: skip
    before = sha(old)
    with pytest.raises(CheckpointError, match=f"fuseseg convert-checkpoint {old} NEW.pt"):
        load_checkpoint(old)
    assert main(["convert-checkpoint", str(old), str(tmp_path / "new.pt")]) == 0
    new = load_checkpoint(tmp_path / "new.pt")
    assert sha(old) == before  # the original is kept
    assert new["step"] == 7 and all(torch.equal(new["model"][k], model[k]) for k in model)
    assert np.array_equal(new["rng"]["numpy"][1], rng["numpy"][1]) and new["rng"]["python"] == rng["python"]
    assert torch.equal(new["rng"]["torch"], rng["torch"])
    # A hostile file is not "converted" either.
    marker = tmp_path / "marker"
    with pytest.raises(CheckpointError, match="nothing converted"):
        convert_checkpoint(_malicious(tmp_path / "evil.pt", marker), tmp_path / "evil2.pt")
    assert not marker.exists() and not (tmp_path / "evil2.pt").exists()


def test_the_file_holds_only_tensors_and_strings(tmp_path: Path) -> None:
    """The container's pickle names no Python object beyond torch's tensor rebuilding (what weights_only allows)."""
    target = save_checkpoint(tmp_path / "c.pt", {**_payload(), "rng": capture_rng()})
    with zipfile.ZipFile(target) as z:
        pkl = z.read(next(n for n in z.namelist() if n.endswith("data.pkl")))
    found = set()
    for op, arg, _ in pickletools.genops(io.BytesIO(pkl)):
        if op.name == "GLOBAL":
            found.add(arg)
    assert found and all(g.startswith(("torch ", "torch._utils ", "collections OrderedDict")) for g in found), found
