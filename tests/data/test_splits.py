"""SqueezeSeg's split files, read as package data; frame-name parsing."""

from __future__ import annotations

from importlib import resources

import pytest

from fuseseg.data.splits import SPLITS, RawFrameId, parse_frame_name, read_split_file, split_names


def test_bundled_splits() -> None:
    train, val, everything = (split_names(s) for s in SPLITS)
    assert (len(train), len(val), len(everything)) == (8057, 2791, 10848)
    assert not set(train) & set(val) and sorted(train + val) == sorted(everything)
    assert len(set(everything)) == len(everything)
    assert train[10] == "2011_09_26_0001_0000000010"
    assert resources.files("fuseseg.data").joinpath("splits", "val.txt").is_file()  # shipped in the package


def test_parse_frame_name() -> None:
    frame = parse_frame_name("2011_09_26_0001_0000000010")
    assert frame == RawFrameId("2011_09_26", "0001", "0000000010")
    assert frame.name == "2011_09_26_0001_0000000010" and frame.drive_folder == "2011_09_26_drive_0001_sync"
    for bad in ("2011_09_26_1_10", "2011_09_26_drive_0001_0000000010", "000123", ""):
        with pytest.raises(ValueError, match="malformed KITTI raw frame name"):
            parse_frame_name(bad)


def test_split_errors(tmp_path) -> None:
    with pytest.raises(ValueError, match="unknown split 'test'"):
        split_names("test")
    with pytest.raises(FileNotFoundError, match="split file not found"):
        read_split_file(tmp_path / "none.txt")
    path = tmp_path / "s.txt"
    path.write_text("2011_09_26_0001_0000000010\nnot a name\n")
    with pytest.raises(ValueError, match=r"s\.txt, line 2"):
        read_split_file(path)
