"""``fuseseg infer`` over a folder of good and bad frames: every good frame is written (the same bytes as alone),
every bad one is named with its reason, the exit status says some failed; killed and size-limited label writes
leave the previous labels intact."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from faultkit import remount_read_only, run_child, run_cli_limited, sha

from fuseseg.cli import main
from fuseseg_geo import samples

KITTI = samples.kitti_object_root() / "training"


def _frame(root: Path, name: str, source: str = "000000") -> dict[str, Path]:
    paths = {}
    for folder, ext in (("velodyne", "bin"), ("image_2", "png"), ("calib", "txt")):
        (root / folder).mkdir(parents=True, exist_ok=True)
        paths[folder] = shutil.copy(KITTI / folder / f"{source}.{ext}", root / folder / f"{name}.{ext}")
    return {k: Path(v) for k, v in paths.items()}


def _zero_entry(path: Path, key: str) -> None:
    lines = [f"{key}: " + " ".join(["0"] * len(ln.split()[1:])) if ln.startswith(f"{key}:") else ln
             for ln in path.read_text().splitlines()]  # fmt: skip
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """``--checkpoint`` of an (untrained) small sqseg: a 64 x 32 range image keeps each frame's prediction cheap."""
    import torch

    from fuseseg.config import config_to_dict, load_config
    from fuseseg.engine.checkpoint import save_checkpoint
    from fuseseg.engine.modeling import build_from_config

    cfg = load_config(overrides=["model.variant=sqseg", "model.crf=false", "data.range_width=32"])
    torch.manual_seed(0)
    state = build_from_config(cfg.model).state_dict()
    path = tmp_path_factory.mktemp("model") / "sqseg.pt"
    save_checkpoint(path, {"variant": "sqseg", "model": state, "config": config_to_dict(cfg)})
    return ["--checkpoint", str(path), "--no-pictures"]


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """A KITTI object folder: two good frames, one with NaN points (good), and bad frames with what they break."""
    root = tmp_path_factory.mktemp("mixed") / "training"
    _frame(root, "000000")
    _frame(root, "000001", "000001")
    f = _frame(root, "000002")
    points = np.fromfile(f["velodyne"], dtype=np.float32).reshape(-1, 4)
    points[::50] = np.nan  # no-return rows: predicted as unknown, the rest as usual
    points.tofile(f["velodyne"])
    bad = {}
    f = _frame(root, "000003")  # a half-size image
    image = cv2.imread(str(f["image_2"]))
    cv2.imwrite(str(f["image_2"]), cv2.resize(image, (621, 188), interpolation=cv2.INTER_AREA))
    bad["000003"] = "image is 188 x 621 (H x W) but the calibration's principal point"
    _zero_entry(_frame(root, "000004")["calib"], "P2")
    bad["000004"] = "P2) is degenerate (all zeros)"
    _zero_entry(_frame(root, "000005")["calib"], "R0_rect")
    bad["000005"] = "R0_rect) is not a rotation (all zeros)"
    f = _frame(root, "000006")
    f["velodyne"].write_bytes(f["velodyne"].read_bytes()[:-5])
    bad["000006"] = "is not a multiple of 16"
    _frame(root, "000007")["image_2"].unlink()
    bad["000007"] = "input not found"
    f = _frame(root, "000008")
    f["image_2"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8)
    bad["000008"] = "cannot be decoded as an image"
    f = _frame(root, "000009")
    np.random.default_rng(0).permutation(np.fromfile(f["velodyne"], dtype=np.float32).reshape(-1, 4)).tofile(
        f["velodyne"]
    )
    bad["000009"] = "points do not look like a sweep in scan order"
    f = _frame(root, "000010")
    text = f["calib"].read_text().splitlines()
    f["calib"].write_text(
        "\n".join(("P2: nan" + ln[ln.index(" ", 4) :]) if ln.startswith("P2:") else ln for ln in text)
    )
    bad["000010"] = "non-finite"
    return root, bad


def test_a_mixed_folder_writes_every_good_frame_and_names_every_bad_one(
    mixed: tuple[Path, dict[str, str]], model: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, bad = mixed
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["infer", "--input", str(root.parent), "--out", str(out), *model]) == 1
    captured = capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == [f"00000{i}.label.npy" for i in range(3)]
    for name, reason in bad.items():
        line = next(ln for ln in captured.err.splitlines() if f"failed: {root / 'velodyne' / name}.bin" in ln)
        assert reason in line, line
    assert f"{len(bad)} of {len(bad) + 3} frames failed" in captured.err
    # Each good frame has the labels it gets alone, bit for bit; the NaN rows are unknown.
    for name in ("000000", "000002"):
        alone = tmp_path / f"alone_{name}"
        args = ["--velodyne", str(root / "velodyne" / f"{name}.bin"), "--image", str(root / "image_2" / f"{name}.png"),
                "--calib", str(root / "calib" / f"{name}.txt")]  # fmt: skip
        assert main(["infer", *args, "--out", str(alone), *model]) == 0
        assert sha(alone / f"{name}.label.npy") == sha(out / f"{name}.label.npy")
    nan_labels = np.load(out / "000002.label.npy")
    n = (KITTI / "velodyne" / "000000.bin").stat().st_size // 16
    assert (nan_labels[::50] == 0).all() and nan_labels.shape == (n,)


def _single(root: Path, name: str = "000000") -> list[str]:
    return ["--velodyne", str(root / "velodyne" / f"{name}.bin"), "--image", str(root / "image_2" / f"{name}.png"),
            "--calib", str(root / "calib" / f"{name}.txt")]  # fmt: skip


def test_a_bad_single_frame_is_one_error_line(
    mixed: tuple[Path, dict[str, str]], model: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, bad = mixed
    capsys.readouterr()
    for name in ("000003", "000004", "000005", "000009", "000010"):
        assert main(["infer", *_single(root, name), "--out", str(tmp_path), *model]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and bad[name] in err and f"{root}/" in err and name in err, err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("point", ["mid-write", "before-rename"])
def test_kill_9_during_a_label_write_keeps_the_previous_labels(
    mixed: tuple[Path, dict[str, str]], model: list[str], tmp_path: Path, point: str
) -> None:
    root, _ = mixed
    out = tmp_path / "out"
    out.mkdir()
    label = out / "000000.label.npy"
    np.save(label, np.full(7, 3, dtype=np.int64))  # an earlier run's labels
    before = sha(label)
    proc = run_child(
        f"""
        from fuseseg.cli import main
        main(["infer", *{_single(root)!r}, "--out", {str(out)!r}, *{model!r}])
        print("not reached")
        """,
        kill_at=point,
    )
    assert proc.returncode == -9 and "not reached" not in proc.stdout, proc.stderr
    assert sha(label) == before  # the earlier labels, complete: never a 128-byte header
    assert len([p for p in out.iterdir() if p.name.endswith(".tmp")]) == 1
    # The next run (over the folder, or of one frame) removes the dead writer's temporary file.
    if point == "mid-write":
        assert main(["infer", "--input", str(root.parent), "--out", str(out), *model]) == 1
    else:
        assert main(["infer", *_single(root), "--out", str(out), *model]) == 0
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    assert sha(label) != before and np.load(label).dtype == np.int64


def test_a_file_size_limit_on_labels_is_a_clear_error(
    mixed: tuple[Path, dict[str, str]], model: list[str], tmp_path: Path
) -> None:
    root, _ = mixed
    out = tmp_path / "out"
    out.mkdir()
    label = out / "000000.label.npy"
    label.write_bytes(b"previous labels")
    proc = run_cli_limited("infer", *_single(root), "--out", str(out), *model,
                           fsize=100_000)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"fuseseg infer: error: cannot write {label}: the file size limit") and "unchanged" in last
    assert label.read_bytes() == b"previous labels" and sorted(p.name for p in out.iterdir()) == [label.name]


def test_a_read_only_output_folder_stops_at_once_with_one_line(
    mixed: tuple[Path, dict[str, str]], model: list[str], tmpfs: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, _ = mixed
    remount_read_only(tmpfs)
    capsys.readouterr()
    assert main(["infer", "--input", str(root.parent), "--out", str(tmpfs), *model]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"cannot write {tmpfs}/000000.label.npy: the file system is read-only" in err


def test_non_finite_output_writes_no_labels(mixed: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    import torch

    from fuseseg.config import load_config
    from fuseseg.engine.infer import Frame, infer_frames

    class Broken(torch.nn.Module):
        def forward(self, range_image: torch.Tensor, **_: object) -> torch.Tensor:
            b, _, h, w = range_image.shape
            return torch.full((b, 4, h, w), float("nan"))

    root, _ = mixed
    frame = Frame(root / "velodyne" / "000000.bin", root / "image_2" / "000000.png", root / "calib" / "000000.txt")
    cfg = load_config(overrides=["model.variant=sqseg"])
    failures = infer_frames(Broken(), cfg, [frame], tmp_path, torch.device("cpu"), pictures=False)
    assert [f.reason for f in failures] == [
        "the model's output holds 131072 NaN / infinite values for this frame; no labels written"
    ]
    assert not list(tmp_path.iterdir())
