"""Point labels from 3D boxes: KITTI ``label_2`` files, the class mapping, oriented boxes in the LiDAR frame.

Convention:
    A box is given in the LiDAR frame (x forward, y left, z up) by its *bottom* centre ``c``, its size
    ``(length, width, height)`` and the rotation ``R`` from the box frame to the LiDAR frame. The box frame
    has x along the length, y along the width and z up, with its origin at the bottom centre, so a point ``p``
    lies in the box iff ``q = R^T (p - c)`` has ``|q_x| <= l / 2``, ``|q_y| <= w / 2`` and ``0 <= q_z <= h``.

    KITTI ``label_2`` boxes are in rectified camera coordinates (x right, y down, z forward): dimensions
    ``h, w, l``, bottom centre ``x, y, z`` and ``rotation_y`` about the camera's y axis. They are moved into
    the LiDAR frame with the inverse of ``R0_rect @ Tr_velo_to_cam`` (both padded to 4 x 4); since those
    matrices are rotations only to about 1e-6, the box axes are re-orthonormalised (polar decomposition),
    which moves a box corner by well under a millimetre.

Class mapping (:data:`KITTI_CLASS_MAP`, configurable with ``class_map=``): Car and Van -> car (1);
Pedestrian and Person_sitting -> pedestrian (2); Cyclist -> cyclist (3); Truck, Tram, Misc and DontCare ->
background (0). A type missing from the mapping is an error (a typo or another data set, not something to
label silently); add it to ``class_map`` to accept it. DontCare entries have no 3D extent (their size is -1)
and never label points. A point inside several boxes takes the class of the smallest of them (the most
specific box: a pedestrian standing against a van); every other point is background.

Box sizes: every label line other than DontCare must carry a 3D box, with finite positive dimensions and a finite
location and rotation_y; a line that does not is an error naming the file and the line (not a dropped box).
:class:`Boxes3D` refuses non-finite or non-positive sizes and non-finite poses the same way.

Cost: the points-in-box test runs only on the points of the 2 m ground cells that a box's axis-aligned bound
touches (one binning pass over the sweep), then rotates those into the box frames; the other points are in no box.
The binning has a 1 mm margin and the exact test is the same float64 test on every candidate, so the labels are
those of testing every point.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fuseseg.data.sample import CLASS_NAMES

__all__ = [
    "KITTI_CLASS_MAP",
    "Boxes3D",
    "ObjectLabel",
    "label_points",
    "map_classes",
    "parse_kitti_labels",
    "read_kitti_labels",
    "yaw_of",
]

KITTI_CLASS_MAP: Mapping[str, int] = {
    "Car": 1,
    "Van": 1,
    "Pedestrian": 2,
    "Person_sitting": 2,
    "Cyclist": 3,
    "Truck": 0,
    "Tram": 0,
    "Misc": 0,
    "DontCare": 0,
}
"""KITTI object types -> class ids of :data:`fuseseg.data.CLASS_NAMES` (SqueezeSeg's mapping)."""

# The points-in-box prefilter: ground cells of 2 m (a car covers a few), a 1 mm margin around each box's bound
# (far above float64 rounding), and past a million cells (boxes kilometres apart) every point is a candidate.
_CELL_M = 2.0
_MARGIN_M = 1e-3
_MAX_CELLS = 1_000_000

# Box frame (x along l, y along w, z up) -> KITTI camera-object frame (x along l, y down, z along w).
_BOX_TO_CAMERA_OBJECT = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)


@dataclass(frozen=True)
class ObjectLabel:
    """One line of a KITTI object ``label_2`` file (camera coordinates, metres and radians)."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]  # left, top, right, bottom in image pixels
    dimensions: tuple[float, float, float]  # height, width, length
    location: tuple[float, float, float]  # bottom centre x, y, z in rectified camera coordinates
    rotation_y: float

    @property
    def has_box(self) -> bool:
        """Whether the label carries a 3D box (DontCare regions hold -1 sizes and -1000 positions)."""
        return all(d > 0 for d in self.dimensions)


def parse_kitti_labels(text: str, source: str = "<string>") -> list[ObjectLabel]:
    """Parse the text of a KITTI object label file.

    Args:
        text: the file's content: one object per line, 15 fields (16 with a detection score, ignored).
        source: the file name used in error messages.

    Raises:
        ValueError: a line with another number of fields or a field that is not a number, or (except for
            DontCare) a box size that is not finite and positive or a non-finite location / rotation_y; the
            message names ``source`` and the line.
    """
    labels = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (15, 16):
            raise ValueError(
                f"{source}, line {number}: expected 15 fields (type, truncated, occluded, alpha, 4 bbox, "
                f"h w l, x y z, rotation_y), got {len(fields)}: {line!r}"
            )
        try:
            values = [float(v) for v in fields[1:15]]
        except ValueError:
            raise ValueError(f"{source}, line {number}: expected numbers after the type, got {line!r}") from None
        if fields[0] != "DontCare":
            _check_box_fields(values, source, number, line)
        labels.append(
            ObjectLabel(
                type=fields[0],
                truncated=values[0],
                occluded=int(values[1]),
                alpha=values[2],
                bbox=(values[3], values[4], values[5], values[6]),
                dimensions=(values[7], values[8], values[9]),
                location=(values[10], values[11], values[12]),
                rotation_y=values[13],
            )
        )
    return labels


def _check_box_fields(values: list[float], source: str, number: int, line: str) -> None:
    """The 3D part of a label line (values after the type): positive finite h, w, l; finite x, y, z, rotation_y."""
    dimensions, pose = values[7:10], values[10:14]
    if not all(math.isfinite(d) and d > 0 for d in dimensions):
        raise ValueError(
            f"{source}, line {number}: box dimensions (h, w, l) must be finite and > 0, got {dimensions} in "
            f"{line!r} (only DontCare regions may lack a 3D box)"
        )
    if not all(math.isfinite(v) for v in pose):
        raise ValueError(f"{source}, line {number}: box location and rotation_y must be finite, got {pose} in {line!r}")


def read_kitti_labels(path: str | Path) -> list[ObjectLabel]:
    """Read a KITTI object ``label_2/*.txt`` file; see :func:`parse_kitti_labels`.

    Raises:
        FileNotFoundError: the file does not exist (naming it).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"label file not found: {path} (expected a KITTI label_2 text file)")
    return parse_kitti_labels(path.read_text(), source=str(path))


def map_classes(types: Sequence[str], class_map: Mapping[str, int] | None = None, source: str = "") -> Tensor:
    """Class ids of object types.

    Args:
        types: K object type names.
        class_map: type -> class id; :data:`KITTI_CLASS_MAP` by default.
        source: the file the types come from, for error messages.

    Returns:
        (K,) int64 class ids.

    Raises:
        ValueError: a type is not in ``class_map``, or ``class_map`` maps to an id outside the classes.
    """
    class_map = KITTI_CLASS_MAP if class_map is None else class_map
    unknown = sorted({t for t in types if t not in class_map})
    where = f" in {source}" if source else ""
    if unknown:
        raise ValueError(
            f"unknown object type(s) {unknown}{where}; expected one of {sorted(class_map)} "
            "(pass class_map= to map more types)"
        )
    ids = torch.tensor([int(class_map[t]) for t in types], dtype=torch.int64)
    if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= len(CLASS_NAMES)):
        raise ValueError(f"class_map must map to ids in [0, {len(CLASS_NAMES)}), got {sorted(set(ids.tolist()))}")
    return ids


@dataclass(frozen=True)
class Boxes3D:
    """K oriented boxes in the LiDAR frame (see the module's convention).

    Attributes:
        center: (K, 3) float64 bottom centres.
        size: (K, 3) float64 length, width, height.
        rotation: (K, 3, 3) float64 rotations from the box frame to the LiDAR frame.
        types: K object type names.
    """

    center: Tensor
    size: Tensor
    rotation: Tensor
    types: tuple[str, ...]

    def __post_init__(self) -> None:
        k = len(self.types)
        for name, shape in (("center", (k, 3)), ("size", (k, 3)), ("rotation", (k, 3, 3))):
            value = getattr(self, name)
            if tuple(value.shape) != shape:
                raise ValueError(f"Invalid shape for {name}, expected {shape}. Got {tuple(value.shape)}")
        # numpy on host copies of the K boxes: the checks' dozen operations cost it a microsecond each, torch several
        size, center, rotation = (
            v.detach().cpu().to(torch.float64).numpy() for v in (self.size, self.center, self.rotation)
        )
        bad = ~(np.isfinite(size).all(1) & (size > 0).all(1))
        bad |= ~(np.isfinite(center).all(1) & np.isfinite(rotation).reshape(k, 9).all(1))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"box {k} ({self.types[k]}) must have a finite size > 0 and a finite centre and rotation, got size "
                f"{self.size[k].tolist()}, centre {self.center[k].tolist()}"
            )

    def __len__(self) -> int:
        return len(self.types)

    @classmethod
    def from_yaw(cls, center: Tensor, size: Tensor, yaw: Tensor, types: Sequence[str]) -> Boxes3D:
        """Boxes rotated about the LiDAR z axis by ``yaw`` (K,) radians (KITTI tracklets' rz)."""
        return cls.from_euler(center, size, torch.zeros_like(yaw), torch.zeros_like(yaw), yaw, types)

    @classmethod
    def from_euler(
        cls, center: Tensor, size: Tensor, rx: Tensor, ry: Tensor, rz: Tensor, types: Sequence[str]
    ) -> Boxes3D:
        """Boxes rotated by ``Rz(rz) @ Ry(ry) @ Rx(rx)``, (K,) radians each, as KITTI's tracklet poses."""
        rotation = _rot_z(rz.to(torch.float64)) @ _rot_y(ry.to(torch.float64)) @ _rot_x(rx.to(torch.float64))
        return cls(center.to(torch.float64), size.to(torch.float64), rotation, tuple(types))

    @classmethod
    def from_camera_labels(cls, labels: Sequence[ObjectLabel], lidar_to_rect: Tensor) -> Boxes3D:
        """Move the 3D boxes of KITTI object labels into the LiDAR frame; labels without a box are dropped.

        Args:
            labels: parsed ``label_2`` entries.
            lidar_to_rect: (4, 4) LiDAR -> rectified camera transform ``R0_rect @ Tr_velo_to_cam``
                (see :func:`fuseseg.data.kitti_object.lidar_to_rect`).
        """
        if tuple(lidar_to_rect.shape) != (4, 4):
            raise ValueError(f"Invalid shape for lidar_to_rect, expected (4, 4). Got {tuple(lidar_to_rect.shape)}")
        boxed = [lab for lab in labels if lab.has_box]
        if not boxed:
            return cls.empty()
        rect_to_lidar = torch.linalg.inv(lidar_to_rect.to(torch.float64))
        # one (K, 7) table of location, h w l, rotation_y: a tensor per field costs a few microseconds more each
        fields = torch.tensor([(*lab.location, *lab.dimensions, lab.rotation_y) for lab in boxed], dtype=torch.float64)
        location, hwl, ry = fields[:, :3], fields[:, 3:6], fields[:, 6]
        center = location @ rect_to_lidar[:3, :3].T + rect_to_lidar[:3, 3]
        # KITTI's rotation_y turns the object about the camera's (downward) y axis.
        rot_cam = _rot_y(ry)
        rotation = _orthonormalise(rect_to_lidar[:3, :3] @ rot_cam @ _BOX_TO_CAMERA_OBJECT)
        size = hwl.flip(1)  # (length, width, height)
        return cls(center, size, rotation, tuple(lab.type for lab in boxed))

    @classmethod
    def empty(cls) -> Boxes3D:
        """No boxes."""
        return cls(
            torch.zeros(0, 3, dtype=torch.float64),
            torch.zeros(0, 3, dtype=torch.float64),
            torch.zeros(0, 3, 3, dtype=torch.float64),
            (),
        )

    def to_local(self, points: Tensor) -> Tensor:
        """Points in every box's frame.

        Args:
            points: (N, >=3) LiDAR points (only x, y, z are used).

        Returns:
            (N, K, 3) float64 coordinates ``R_k^T (p - c_k)``.
        """
        xyz = points[:, :3].to(torch.float64)
        return torch.einsum("nkj,kji->nki", xyz[:, None, :] - self.center[None], self.rotation)

    def contains(self, points: Tensor) -> Tensor:
        """(N, K) bool: point n lies in box k (boundaries included); see the module's convention."""
        inside = torch.zeros(points.shape[0], len(self), dtype=torch.bool)
        candidates, near = self._candidate_test(points)
        inside[candidates] = near
        return inside

    def corners(self) -> Tensor:
        """(K, 8, 3) float64 box corners in the LiDAR frame."""
        half_l, half_w, height = self.size[:, 0] / 2, self.size[:, 1] / 2, self.size[:, 2]
        signs = torch.tensor(
            [[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (0.0, 1.0)], dtype=torch.float64
        )
        local = signs[None] * torch.stack([half_l, half_w, height], -1)[:, None]  # (K, 8, 3)
        return torch.einsum("kij,kcj->kci", self.rotation, local) + self.center[:, None]

    def _candidate_test(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """The exact test on the points near some box: their indices ``(P,)`` and ``(P, K)`` bool inside flags."""
        candidates = self._candidates(points)
        local = self.to_local(points.index_select(0, candidates))
        half = self.size[None, :, :2] / 2
        inside_xy = (local[..., 0].abs() <= half[..., 0]) & (local[..., 1].abs() <= half[..., 1])
        return candidates, inside_xy & (local[..., 2] >= 0) & (local[..., 2] <= self.size[None, :, 2])

    def _candidates(self, points: Tensor) -> Tensor:
        """Indices of the points in a ground cell (``_CELL_M``) that some box's axis-aligned bound touches.

        One pass over the points bins x, y into a grid spanning the boxes' bounds (plus a rim of unmarked cells
        that everything outside clamps to); the boxes mark their cells in a small table.
        Deliberately not ``torch.bucketize``: its binary search costs several times these few arithmetic passes.
        In numpy: a sweep's comparisons and nonzero cost it a fraction of torch's, and the dozens of operations on
        the K boxes' bounds cost it a microsecond each instead of torch's several (the arrays are views).
        """
        num = points.shape[0]
        if num == 0 or len(self) == 0:
            return torch.zeros(0, dtype=torch.int64)
        # The boxes' x-y bounds, the extremes of their corners c + R (+-l/2, +-w/2, 0..h) taken axis by axis.
        rotation, size = self.rotation.numpy()[:, :2], self.size.numpy()  # (K, 2, 3), (K, 3)
        reach = np.abs(rotation[..., 0]) * (size[:, None, 0] / 2) + np.abs(rotation[..., 1]) * (size[:, None, 1] / 2)
        lift = rotation[..., 2] * size[:, None, 2]  # the top face's offset from the bottom one
        centre = self.center.numpy()[:, :2]
        low, high = centre - reach + np.minimum(lift, 0.0), centre + reach + np.maximum(lift, 0.0)  # (K, 2)
        # float32 binning of float32 points rounds by a few ulps of the coordinates: the margin grows with them.
        margin = _MARGIN_M + 1e-6 * float(max(np.abs(low).max(), np.abs(high).max()))
        low, high = low - margin, high + margin
        origin = low.min(0)
        cells = np.floor((high.max(0) - origin) / _CELL_M).astype(np.int64) + 1  # (2,) cells along x, y
        if int(cells.prod()) > _MAX_CELLS:  # boxes kilometres apart: a dense table would not pay, test all points
            return torch.arange(num)
        width = int(cells[0]) + 2  # with the rim
        table = np.zeros((int(cells[1]) + 2, width), dtype=bool)
        first = np.floor((low - origin) / _CELL_M).astype(np.int64) + 1
        last = np.floor((high - origin) / _CELL_M).astype(np.int64) + 1
        for (x0, y0), (x1, y1) in zip(first.tolist(), last.tolist()):
            table[y0 : y1 + 1, x0 : x1 + 1] = True
        # Four comparisons against the boxes' joint bound first (NaN fails them): most of a sweep lies far from
        # every box, and only the points inside the bound are binned.
        (x_low, y_low), (x_high, y_high) = low.min(0).tolist(), high.max(0).tolist()
        xy = points[:, :2].detach()
        xy = (xy if xy.dtype == torch.float64 else xy.to(torch.float32)).numpy()
        x, y = np.ascontiguousarray(xy.T)  # contiguous planes: the passes over a strided column cost several times
        near = np.flatnonzero((x >= x_low) & (x <= x_high) & (y >= y_low) & (y <= y_high))
        axes = []
        for axis, coordinate in enumerate((x[near], y[near])):
            step = coordinate.dtype.type(1.0 / _CELL_M)
            cell = np.floor((coordinate - origin[axis].astype(coordinate.dtype)) * step)
            axes.append(np.clip(cell, -1, int(cells[axis])) + 1)
        flat = (axes[1] * width + axes[0]).astype(np.int64)
        return torch.from_numpy(near[table.reshape(-1)[flat]])

    def volume(self) -> Tensor:
        """(K,) float64 box volumes."""
        return self.size.prod(dim=-1)


def label_points(
    points: Tensor, boxes: Boxes3D, class_map: Mapping[str, int] | None = None, source: str = ""
) -> Tensor:
    """Class id of every point: the class of the smallest box holding it, background (0) elsewhere.

    Args:
        points: (N, >=3) LiDAR points; non-finite points are in no box.
        boxes: K boxes in the LiDAR frame.
        class_map: type -> class id; :data:`KITTI_CLASS_MAP` by default.
        source: the label file, for error messages about unknown types.

    Returns:
        (N,) int64 class ids.
    """
    classes = map_classes(boxes.types, class_map, source)
    labels = torch.zeros(points.shape[0], dtype=torch.int64)
    if len(boxes) == 0 or points.shape[0] == 0:
        return labels
    candidates, inside = boxes._candidate_test(points)  # (P, K); NaN points are no candidates, in no box
    near = torch.zeros(candidates.shape[0], dtype=torch.int64)
    # Paint from the largest box to the smallest, so the smallest box containing a point decides.
    for k in torch.argsort(boxes.volume(), descending=True, stable=True).tolist():
        near[inside[:, k]] = classes[k]
    labels[candidates] = near
    return labels


def _matrices(rows: list[list[Tensor]]) -> Tensor:
    """(K, 3, 3) matrices from a 3 x 3 nested list of (K,) entries (one stack of the 9: tiny ops cost their call)."""
    return torch.stack([entry for row in rows for entry in row], dim=-1).unflatten(-1, (3, 3))


def _rot_x(angle: Tensor) -> Tensor:
    c, s, z, o = torch.cos(angle), torch.sin(angle), torch.zeros_like(angle), torch.ones_like(angle)
    return _matrices([[o, z, z], [z, c, -s], [z, s, c]])


def _rot_y(angle: Tensor) -> Tensor:
    c, s, z, o = torch.cos(angle), torch.sin(angle), torch.zeros_like(angle), torch.ones_like(angle)
    return _matrices([[c, z, s], [z, o, z], [-s, z, c]])


def _rot_z(angle: Tensor) -> Tensor:
    c, s, z, o = torch.cos(angle), torch.sin(angle), torch.zeros_like(angle), torch.ones_like(angle)
    return _matrices([[c, -s, z], [s, c, z], [z, z, o]])


def _orthonormalise(matrices: Tensor) -> Tensor:
    """Nearest rotations (K, 3, 3) to nearly orthonormal matrices (polar decomposition via SVD)."""
    u, _, vh = torch.linalg.svd(matrices)
    return u @ vh


def yaw_of(rotation: Tensor) -> Tensor:
    """(K,) heading about z of (K, 3, 3) box rotations (angle of the box's length axis in the x-y plane)."""
    return torch.atan2(rotation[:, 1, 0], rotation[:, 0, 0])
