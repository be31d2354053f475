"""The building blocks on their own: atomic writes, the tensor file format, the run lock, the frame checks."""

from __future__ import annotations

import errno
import json
import math
import os
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from faultkit import dead_pid

from fuseseg.data.validation import check_calibration, check_frame
from fuseseg.engine.atomic import OutputError, atomic_write, write_bytes, write_text
from fuseseg.engine.run_folder import RunFolderError, RunLock
from fuseseg.engine.tensorfile import (
    TensorFileError,
    UnsafeFileError,
    decode,
    encode,
    load_tensor_file,
    save_tensor_file,
)
from fuseseg_geo import LidarCameraCalibration, samples

KITTI = samples.kitti_object_root() / "training"


# ------------------------------------------------------------------------------------------------ atomic
def test_atomic_write_replaces_in_one_step(tmp_path: Path) -> None:
    target = write_text(tmp_path / "sub" / "a.txt", "one")  # the folder is created
    with pytest.raises(RuntimeError), atomic_write(target, "w") as f:
        f.write("two, half")
        raise RuntimeError("stopped")
    assert target.read_text() == "one" and sorted(p.name for p in target.parent.iterdir()) == ["a.txt"]
    write_bytes(target, b"three")
    assert target.read_bytes() == b"three"
    with pytest.raises(ValueError, match="mode must be"), atomic_write(target, "a"):
        pass


def test_refused_writes_name_the_path_and_the_reason(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match=r"cannot write .*file/out.txt: a file stands where its folder") as e:
        write_text(blocker / "out.txt", "y")
    assert e.value.errno == errno.EEXIST and e.value.filename == str(blocker / "out.txt")
    with pytest.raises(OutputError, match=r"cannot write .*: it is a folder \(EISDIR\). Nothing was lost"):
        write_text(tmp_path, "y")
    assert str(e.value).count("\n") == 0 and not str(e.value).startswith("[Errno")


# ------------------------------------------------------------------------------------------------ tensorfile
def test_encode_decode_round_trip_is_exact() -> None:
    value = {
        "t": torch.randn(3, 4)[:, 1],  # a strided view: stored as its own values
        "b": torch.tensor([True, False]),
        "half": torch.randn(5, dtype=torch.bfloat16),
        "empty": np.zeros((0, 3), dtype=np.float32),
        "arr": np.arange(6, dtype=np.uint32).reshape(2, 3),
        "nested": [1, 2.5, None, "s", (1, (2, 3)), {"x": math.inf, 3: "int key", "$odd": -math.inf}],
        "nan": math.nan,
        "np_scalar": np.float64(0.25),
    }
    structure, tensors = encode(value)
    back = decode(json.loads(json.dumps(structure, allow_nan=False)), tensors)
    assert torch.equal(back["t"], value["t"]) and torch.equal(back["half"], value["half"])
    assert torch.equal(back["b"], value["b"]) and back["empty"].shape == (0, 3)
    assert back["arr"].dtype == np.uint32 and np.array_equal(back["arr"], value["arr"])
    assert back["nested"][:4] == [1, 2.5, None, "s"] and back["nested"][4] == (1, (2, 3))
    assert back["nested"][5] == {"x": math.inf, 3: "int key", "$odd": -math.inf}
    assert math.isnan(back["nan"]) and back["np_scalar"] == 0.25
    with pytest.raises(TypeError, match="cannot store set at nested/0"):
        encode({"nested": [{1, 2}]})


def test_rng_states_survive_the_file(tmp_path: Path) -> None:
    state = {"numpy": np.random.get_state(), "python": random.getstate(), "torch": torch.get_rng_state()}
    a = (np.random.rand(3), random.random(), torch.rand(2))
    back = load_tensor_file(save_tensor_file(tmp_path / "r.pt", state, "rng"), "rng")
    np.random.set_state(back["numpy"])
    random.setstate(back["python"])
    torch.set_rng_state(back["torch"])
    assert np.array_equal(np.random.rand(3), a[0]) and random.random() == a[1] and torch.equal(torch.rand(2), a[2])


def test_tensor_files_of_another_kind_or_foreign_files_are_refused(tmp_path: Path) -> None:
    path = save_tensor_file(tmp_path / "a.pt", {"x": torch.ones(1)}, "cache")
    with pytest.raises(TensorFileError, match="holds a 'cache', expected 'checkpoint'"):
        load_tensor_file(path, "checkpoint")
    torch.save({"state_dict": {"w": torch.ones(1)}}, tmp_path / "plain.pt")
    with pytest.raises(TensorFileError, match="not a fuseseg tensor file"):
        load_tensor_file(tmp_path / "plain.pt", "checkpoint")
    torch.save({"a": np.ones(2)}, tmp_path / "numpy.pt")  # safe here, but not a tensor: refused, not unpickled
    with pytest.raises(UnsafeFileError, match="numpy"):
        load_tensor_file(tmp_path / "numpy.pt", "checkpoint")
    with pytest.raises(FileNotFoundError):
        load_tensor_file(tmp_path / "absent.pt", "checkpoint")


# ------------------------------------------------------------------------------------------------ run lock
def test_the_lock_keeps_a_second_owner_out_and_is_released(tmp_path: Path) -> None:
    first = RunLock(tmp_path).acquire()
    info = json.loads((tmp_path / ".lock").read_text())
    assert info["pid"] == os.getpid()
    # flock belongs to the open file: a second lock (another trainer, of this or any process) cannot take it.
    with pytest.raises(RunFolderError, match=f"is being written by process {os.getpid()}"):
        RunLock(tmp_path).acquire()
    first.release()
    assert not (tmp_path / ".lock").exists()
    with RunLock(tmp_path) as second:
        assert second.held and second.took_over is None
    assert not (tmp_path / ".lock").exists()


def test_a_stale_lock_is_taken_over(tmp_path: Path) -> None:
    pid = dead_pid()
    (tmp_path / ".lock").write_text(json.dumps({"pid": pid, "host": "here", "started": 0}))
    lock = RunLock(tmp_path).acquire()
    assert lock.took_over is not None and lock.took_over["pid"] == pid
    with pytest.raises(RunFolderError):  # a second trainer of this process is refused too
        RunLock(tmp_path).acquire()
    lock.release()


# ------------------------------------------------------------------------------------------------ frame checks
def test_the_bundled_frames_pass_and_degenerate_calibrations_do_not() -> None:
    from fuseseg.data.kitti_io import read_image

    calib = LidarCameraCalibration.from_kitti_object(KITTI / "calib" / "000000.txt")
    image = read_image(KITTI / "image_2" / "000000.png")
    check_frame(image, calib, "img.png", "calib.txt")
    p, r, t = calib.p_rect.clone(), calib.r_rect.clone(), calib.velo_to_cam.clone()
    with pytest.raises(ValueError, match=r"calib.txt: the rectified projection P_rect \(KITTI P2\) is degenerate"):
        check_calibration(LidarCameraCalibration(torch.zeros(3, 4), r, t), "calib.txt")
    flipped = p.clone()
    flipped[0, 0] *= -1
    with pytest.raises(ValueError, match="fx = -"):
        check_calibration(LidarCameraCalibration(flipped, r, t), "calib.txt")
    with pytest.raises(ValueError, match=r"R0_rect\) is not a rotation \(all zeros\)"):
        check_calibration(LidarCameraCalibration(p, torch.zeros(3, 3), t), "calib.txt")
    with pytest.raises(ValueError, match=r"R0_rect\) is not a rotation: .* det = -1"):
        check_calibration(LidarCameraCalibration(p, -r, t), "calib.txt")  # a reflection
    scaled = t.clone()
    scaled[:, :3] *= 2
    with pytest.raises(ValueError, match="rotation of Tr_velo_to_cam is not a rotation"):
        check_calibration(LidarCameraCalibration(p, r, scaled), "calib.txt")
    h, w = image.shape[-2:]
    with pytest.raises(ValueError, match=rf"img.png: image is {(h + 1) // 2} x {(w + 1) // 2} \(H x W\) but"):
        check_frame(image[:, ::2, ::2], calib, "img.png", "calib.txt")
    with pytest.raises(ValueError, match=f"image is {h} x {w} .* but the calibration states 376 x 1241"):
        check_frame(image, calib, "img.png", "calib.txt", expected_size=(376, 1241))


def test_non_finite_predictions_are_an_error_not_a_score(tiny_config: Path) -> None:
    from fuseseg.config import load_config
    from fuseseg.engine.data import build_dataset
    from fuseseg.engine.evaluate import evaluate_model

    class Broken(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(()))

        def forward(self, range_image: torch.Tensor, **_: object) -> torch.Tensor:
            b, _, h, w = range_image.shape
            return torch.full((b, 4, h, w), math.nan) * self.w

    data = build_dataset(load_config(tiny_config).data, "val", train=False)
    with pytest.raises(ValueError, match="NaN / infinite values on frames"):
        evaluate_model(Broken(), data, batch_size=2)


def test_tensors_move_to_map_location_after_the_check(tmp_path: Path) -> None:
    path = save_tensor_file(tmp_path / "a.pt", {"x": torch.arange(4.0)}, "k")
    moved = load_tensor_file(path, "k", map_location="meta")  # any device: verified on the host first
    assert moved["x"].device.type == "meta" and moved["x"].shape == (4,)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_refused_log_append_is_a_clear_error() -> None:
    from fuseseg.engine.atomic import append_line

    with pytest.raises(OutputError, match=r"cannot append to /dev/full: no space left on the device\. Its earlier"):
        append_line("/dev/full", json.dumps({"step": 1}))
