"""KITTI raw ``tracklet_labels.xml``: object tracks in the Velodyne frame, and their boxes at one frame.

Format (the KITTI raw devkit's boost-serialisation XML)::

    <boost_serialization ...><tracklets ...>
      <count>K</count> <item_version>1</item_version>
      <item>                                   one tracklet
        <objectType>Car</objectType> <h>1.6</h> <w>1.7</w> <l>4.2</l>
        <first_frame>12</first_frame>
        <poses><count>F</count> <item_version>2</item_version>
          <item><tx/><ty/><tz/><rx/><ry/><rz/><state/>...<truncation/>...</item>   frames 12, 13, ...
        </poses>
        <finished>1</finished>
      </item>
    </tracklets></boost_serialization>

Convention:
    Pose ``f`` of a tracklet belongs to frame ``first_frame + f``. ``(tx, ty, tz)`` is the box's *bottom*
    centre in the Velodyne frame (``tz`` is the bottom face, the box spans ``tz .. tz + h``), ``rz`` the yaw
    about z; the box rotation is ``Rz(rz) @ Ry(ry) @ Rx(rx)`` (KITTI's ``rx``, ``ry`` are zero in practice).
    Length runs along the box's x axis, width along y: the :class:`~fuseseg.data.boxes.Boxes3D` convention.
    All poses are used whatever their occlusion or truncation flags, as SqueezeSeg labelled every point in a
    box.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from fuseseg.data.boxes import Boxes3D

__all__ = [
    "POSE_FIELDS",
    "Tracklet",
    "boxes_at_frame",
    "parse_tracklets",
    "read_tracklets",
    "write_tracklets",
]

POSE_FIELDS = ("tx", "ty", "tz", "rx", "ry", "rz")


@dataclass(frozen=True)
class Tracklet:
    """One object track.

    Attributes:
        object_type: KITTI type (``Car``, ``Van``, ``Pedestrian``, ...).
        size: (height, width, length) in metres.
        first_frame: frame of the first pose.
        poses: (F, 6) float64 ``tx, ty, tz, rx, ry, rz`` per frame from ``first_frame`` on.
    """

    object_type: str
    size: tuple[float, float, float]
    first_frame: int
    poses: Tensor

    def pose_at(self, frame: int) -> Tensor | None:
        """(6,) pose at ``frame``, or None where the track does not cover it."""
        f = frame - self.first_frame
        return self.poses[f] if 0 <= f < self.poses.shape[0] else None


def _child(element: ET.Element, tag: str, where: str) -> ET.Element:
    found = element.find(tag)
    if found is None:
        raise ValueError(f"{where}: missing <{tag}> (expected a KITTI tracklet_labels.xml)")
    return found


def _number(element: ET.Element, tag: str, where: str) -> float:
    text = (_child(element, tag, where).text or "").strip()
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{where}: <{tag}> must hold a number, got {text!r}") from None


def parse_tracklets(text: str, source: str = "<string>") -> list[Tracklet]:
    """Parse the text of a ``tracklet_labels.xml``.

    Raises:
        ValueError: the text is not XML, lacks an element, a ``<count>`` disagrees with its items, a size is not
            finite and positive or a pose not finite; the message names ``source`` and the tracklet.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as error:
        raise ValueError(f"{source}: not valid XML ({error}); expected a KITTI tracklet_labels.xml") from None
    container = root if root.tag == "tracklets" else root.find("tracklets")
    if container is None:
        raise ValueError(f"{source}: no <tracklets> element; expected a KITTI tracklet_labels.xml")
    items = container.findall("item")
    declared = int(_number(container, "count", source))
    if declared != len(items):
        raise ValueError(f"{source}: <count> says {declared} tracklets but {len(items)} <item>s follow")
    tracklets = []
    for k, item in enumerate(items):
        where = f"{source}, tracklet {k}"
        object_type = (_child(item, "objectType", where).text or "").strip()
        size = (_number(item, "h", where), _number(item, "w", where), _number(item, "l", where))
        if not all(math.isfinite(v) and v > 0 for v in size):
            raise ValueError(f"{where}: box size (h, w, l) must be finite and > 0, got {size}")
        first_frame = int(_number(item, "first_frame", where))
        poses_element = _child(item, "poses", where)
        pose_items = poses_element.findall("item")
        pose_count = int(_number(poses_element, "count", where))
        if pose_count != len(pose_items):
            raise ValueError(f"{where}: <poses><count> says {pose_count} but {len(pose_items)} poses follow")
        poses = torch.tensor(
            [[_number(p, f, f"{where}, pose {i}") for f in POSE_FIELDS] for i, p in enumerate(pose_items)],
            dtype=torch.float64,
        ).reshape(-1, 6)
        if not bool(torch.isfinite(poses).all()):
            bad = int(torch.nonzero(~torch.isfinite(poses).all(1))[0, 0])
            raise ValueError(f"{where}, pose {bad}: {POSE_FIELDS} must be finite, got {poses[bad].tolist()}")
        tracklets.append(Tracklet(object_type, size, first_frame, poses))
    return tracklets


def read_tracklets(path: str | Path) -> list[Tracklet]:
    """Read a ``tracklet_labels.xml``; see :func:`parse_tracklets`.

    Raises:
        FileNotFoundError: the file does not exist.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"tracklet file not found: {path} (expected the drive's tracklet_labels.xml)")
    return parse_tracklets(path.read_text(), source=str(path))


def boxes_at_frame(tracklets: Sequence[Tracklet], frame: int) -> Boxes3D:
    """The boxes of every tracklet that covers ``frame``, in the Velodyne frame."""
    covering = [(t, pose) for t in tracklets if (pose := t.pose_at(frame)) is not None]
    if not covering:
        return Boxes3D.empty()
    poses = torch.stack([pose for _, pose in covering])  # (K, 6)
    hwl = torch.tensor([t.size for t, _ in covering], dtype=torch.float64)  # (K, 3)
    return Boxes3D.from_euler(
        center=poses[:, :3],
        size=hwl[:, [2, 1, 0]],  # (length, width, height)
        rx=poses[:, 3],
        ry=poses[:, 4],
        rz=poses[:, 5],
        types=[t.object_type for t, _ in covering],
    )


def write_tracklets(path: str | Path, tracklets: Sequence[Tracklet]) -> None:
    """Write tracklets in KITTI's ``tracklet_labels.xml`` format (flags written as "unset"/visible)."""
    lines = [
        '<?xml version="1.0" encoding="UTF-8" standalone="yes" ?>',
        "<!DOCTYPE boost_serialization>",
        '<boost_serialization signature="serialization::archive" version="9">',
        '<tracklets class_id="0" tracking_level="0" version="0">',
        f"\t<count>{len(tracklets)}</count>",
        "\t<item_version>1</item_version>",
    ]
    for t in tracklets:
        h, w, length = t.size
        lines += [
            '\t<item class_id="1" tracking_level="0" version="1">',
            f"\t\t<objectType>{t.object_type}</objectType>",
            f"\t\t<h>{h!r}</h>",
            f"\t\t<w>{w!r}</w>",
            f"\t\t<l>{length!r}</l>",
            f"\t\t<first_frame>{t.first_frame}</first_frame>",
            '\t\t<poses class_id="2" tracking_level="0" version="0">',
            f"\t\t\t<count>{t.poses.shape[0]}</count>",
            "\t\t\t<item_version>2</item_version>",
        ]
        for pose in t.poses.tolist():
            fields = "".join(f"<{name}>{value!r}</{name}>" for name, value in zip(POSE_FIELDS, pose))
            flags = (
                "<state>1</state><occlusion>0</occlusion><occlusion_kf>0</occlusion_kf>"
                "<truncation>0</truncation><amt_occlusion>0.0</amt_occlusion>"
                "<amt_occlusion_kf>-1</amt_occlusion_kf><amt_border_l>0.0</amt_border_l>"
                "<amt_border_r>0.0</amt_border_r><amt_border_kf>-1</amt_border_kf>"
            )
            lines.append(f'\t\t\t<item class_id="3" tracking_level="0" version="2">{fields}{flags}</item>')
        lines += ["\t\t</poses>", "\t\t<finished>1</finished>", "\t</item>"]
    lines += ["</tracklets>", "</boost_serialization>", ""]
    Path(path).write_text("\n".join(lines))
