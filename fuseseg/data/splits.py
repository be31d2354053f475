"""SqueezeSeg's train / val split of KITTI raw frames (which FuseSeg reuses), shipped as package data.

Names are ``<date>_<drive>_<frame>``, e.g. ``2011_09_26_0001_0000000010``: recording date ``2011_09_26``,
drive ``0001`` (folder ``2011_09_26_drive_0001_sync``), frame ``0000000010`` (file ``0000000010.bin`` /
``.png``). ``train`` holds 8057 names, ``val`` 2791, ``all`` both (10848).
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path
from typing import NamedTuple

__all__ = ["SPLITS", "RawFrameId", "parse_frame_name", "read_split_file", "split_names"]

SPLITS = ("train", "val", "all")

_NAME = re.compile(r"^(\d{4}_\d{2}_\d{2})_(\d{4})_(\d{10})$")


class RawFrameId(NamedTuple):
    """One KITTI raw frame: ``date`` ``2011_09_26``, ``drive`` ``0001``, ``frame`` ``0000000010``."""

    date: str
    drive: str
    frame: str

    @property
    def name(self) -> str:
        """The split's name of the frame, ``2011_09_26_0001_0000000010``."""
        return f"{self.date}_{self.drive}_{self.frame}"

    @property
    def drive_folder(self) -> str:
        """``2011_09_26_drive_0001_sync``."""
        return f"{self.date}_drive_{self.drive}_sync"


def parse_frame_name(name: str) -> RawFrameId:
    """Split ``2011_09_26_0001_0000000010`` into date, drive and frame.

    Raises:
        ValueError: the name does not have that form.
    """
    match = _NAME.match(name.strip())
    if match is None:
        raise ValueError(
            f"malformed KITTI raw frame name {name!r}; expected <date>_<drive>_<frame> such as "
            "'2011_09_26_0001_0000000010' (4-digit drive, 10-digit frame)"
        )
    return RawFrameId(*match.groups())


def read_split_file(path: str | Path) -> list[str]:
    """Read a split file (one frame name per line, blank lines ignored), checking every name.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a line is not a frame name (the message gives the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"split file not found: {path} (expected one frame name per line)")
    return _parse(path.read_text(), str(path))


def split_names(split: str) -> list[str]:
    """The frame names of the bundled split ``"train"``, ``"val"`` or ``"all"``, in file order."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS} or a path to a split file")
    text = resources.files("fuseseg.data").joinpath("splits", f"{split}.txt").read_text()
    return _parse(text, f"fuseseg/data/splits/{split}.txt")


def _parse(text: str, source: str) -> list[str]:
    names = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            names.append(parse_frame_name(line).name)
        except ValueError as error:
            raise ValueError(f"{source}, line {number}: {error}") from None
    return names
