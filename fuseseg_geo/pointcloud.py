"""Point cloud files by field name: KITTI ``.bin``, nuScenes ``.pcd.bin`` and PCD (ascii, binary, binary_compressed).

Convention:
    :func:`read_point_cloud` returns one ``(N,)`` numpy array per field (``(N, count)`` for a PCD field with
    ``COUNT > 1``), in the file's point order, under the names ``"x"``, ``"y"``, ``"z"``, ``"intensity"`` and,
    where the file has them, ``"ring"`` and ``"timestamp"``; other PCD fields keep their own names. The arrays keep
    the file's dtypes, except nuScenes' ring column, stored as float32, which is returned as int64 (it holds beam
    numbers). PCD padding fields (named ``_``) are skipped. No point is dropped: NaN points stay NaN.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fuseseg_geo.lzf import lzf_decompress

__all__ = ["read_float32_rows", "read_point_cloud"]

# Float32 rows of the two raw formats: KITTI Velodyne (.bin) and nuScenes LIDAR_TOP (.pcd.bin).
_KITTI_FIELDS = ("x", "y", "z", "intensity")
_NUSCENES_FIELDS = ("x", "y", "z", "intensity", "ring")
# PCD field types: TYPE letter and SIZE in bytes -> numpy dtype (little endian, as PCL writes them).
_PCD_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "<i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "<u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}
# Common aliases of the intensity field in PCD files written by other tools.
_ALIASES = {"reflectance": "intensity", "i": "intensity", "t": "timestamp", "time": "timestamp"}


def read_point_cloud(path: str | Path) -> dict[str, np.ndarray]:
    """Read a point cloud file into its fields by name.

    Args:
        path: a KITTI Velodyne ``.bin`` (float32 x, y, z, reflectance rows), a nuScenes ``.pcd.bin`` (float32
            x, y, z, intensity, ring rows) or a ``.pcd`` file (``DATA ascii``, ``binary`` or ``binary_compressed``).

    Returns:
        ``{"x": (N,), "y": (N,), "z": (N,), "intensity": (N,), ...}`` numpy arrays (see the module convention).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: an unknown suffix, a malformed PCD header, an unsupported field type, or a body that is
            truncated or does not hold whole points; the message names the file.

    Example:
        >>> from fuseseg_geo import samples
        >>> cloud = read_point_cloud(samples.nuscenes_lidar_path())
        >>> sorted(cloud), cloud["x"].shape, cloud["ring"].dtype
        (['intensity', 'ring', 'x', 'y', 'z'], (34688,), dtype('int64'))
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cloud file not found: {path}")
    name = path.name.lower()
    if name.endswith(".pcd.bin"):
        cloud = _read_float_rows(path, _NUSCENES_FIELDS)
        ring = cloud["ring"]
        if not np.all(ring == np.round(ring)):
            raise ValueError(f"{path}: the ring column (5th) holds non-integer values; not a nuScenes .pcd.bin sweep")
        cloud["ring"] = ring.astype(np.int64)
        return cloud
    if name.endswith(".bin"):
        return _read_float_rows(path, _KITTI_FIELDS)
    if name.endswith(".pcd"):
        return _read_pcd(path)
    raise ValueError(f"{path}: unknown point cloud format; expected a .bin (KITTI), .pcd.bin (nuScenes) or .pcd file")


def read_float32_rows(path: str | Path, fields: Sequence[str]) -> np.ndarray:
    """The ``(N, F)`` rows of a headerless file of little-endian float32 records with ``fields`` (KITTI's ``.bin``,
    nuScenes' ``.pcd.bin``), as a fresh writable array.

    Raises:
        ValueError: the file's size is not a whole number of records, naming the file, its size and the record.
            Checked on the size, not on the array: ``np.fromfile`` drops a trailing partial float32 without a word.
    """
    record = 4 * len(fields)
    size = Path(path).stat().st_size
    if size % record:
        raise ValueError(
            f"{path}: {size} bytes is not a multiple of {record}, so not whole rows of {len(fields)} float32 "
            f"({', '.join(fields)}) of {record} bytes each; the file is truncated or not in this format"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, len(fields))


def _read_float_rows(path: Path, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    rows = read_float32_rows(path, fields)
    return {field: rows[:, i].copy() for i, field in enumerate(fields)}


def _read_pcd(path: Path) -> dict[str, np.ndarray]:
    blob = path.read_bytes()
    header, body_start = _pcd_header(blob, path)
    fields, dtypes, counts = header["fields"], header["dtypes"], header["counts"]
    num = header["points"]
    kind = header["data"]
    if kind == "ascii":
        columns = _pcd_ascii(blob[body_start:], path, fields, dtypes, counts, num)
    elif kind == "binary":
        record = np.dtype([(f"f{i}", d, (c,)) for i, (d, c) in enumerate(zip(dtypes, counts))])
        need = record.itemsize * num
        if len(blob) - body_start < need:
            raise ValueError(
                f"{path}: truncated PCD body: {num} points of {record.itemsize} bytes need {need} bytes, "
                f"the file holds {len(blob) - body_start}"
            )
        table = np.frombuffer(blob, dtype=record, count=num, offset=body_start)
        columns = [table[f"f{i}"] for i in range(len(fields))]
    else:  # binary_compressed: two uint32 sizes, then LZF of the field-major body
        if len(blob) - body_start < 8:
            raise ValueError(f"{path}: truncated PCD body: the binary_compressed size header is missing")
        compressed, size = struct.unpack_from("<II", blob, body_start)
        stream = blob[body_start + 8 : body_start + 8 + compressed]
        if len(stream) < compressed:
            raise ValueError(
                f"{path}: truncated PCD body: {compressed} compressed bytes announced, the file holds {len(stream)}"
            )
        need = sum(np.dtype(d).itemsize * c for d, c in zip(dtypes, counts)) * num
        if size != need:
            raise ValueError(f"{path}: binary_compressed body decompresses to {size} bytes, {num} points need {need}")
        try:
            body = lzf_decompress(stream, size)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None
        columns, offset = [], 0
        for d, c in zip(dtypes, counts):
            count = num * c
            columns.append(np.frombuffer(body, dtype=d, count=count, offset=offset).reshape(num, c))
            offset += count * np.dtype(d).itemsize
    cloud: dict[str, np.ndarray] = {}
    for field, column, count in zip(fields, columns, counts):
        if field == "_":
            continue
        key = _ALIASES.get(field.lower(), field)
        if key in cloud:
            raise ValueError(f"{path}: field {key!r} appears twice in FIELDS")
        column = np.asarray(column)
        cloud[key] = (column.reshape(num) if count == 1 else column.reshape(num, count)).copy()
    return cloud


def _pcd_header(blob: bytes, path: Path) -> tuple[dict, int]:
    entries: dict[str, list[str]] = {}
    position = 0
    while True:
        end = blob.find(b"\n", position)
        if end < 0:
            raise ValueError(f"{path}: PCD header ends before its DATA line")
        line = blob[position:end].decode("ascii", errors="replace").strip()
        position = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in entries:
            raise ValueError(f"{path}: PCD header lacks {key}")
    fields = entries["FIELDS"]
    counts_text = entries.get("COUNT", ["1"] * len(fields))
    if not (len(entries["SIZE"]) == len(entries["TYPE"]) == len(counts_text) == len(fields)):
        raise ValueError(
            f"{path}: PCD header: FIELDS ({len(fields)}), SIZE ({len(entries['SIZE'])}), TYPE "
            f"({len(entries['TYPE'])}) and COUNT ({len(counts_text)}) must have one entry per field"
        )
    try:
        sizes = [int(v) for v in entries["SIZE"]]
        counts = [int(v) for v in counts_text]
        width = int(entries.get("WIDTH", ["0"])[0])
        height = int(entries.get("HEIGHT", ["1"])[0])
        points = int(entries["POINTS"][0]) if "POINTS" in entries else width * height
    except (ValueError, IndexError):
        raise ValueError(f"{path}: PCD header: SIZE, COUNT, WIDTH, HEIGHT and POINTS must be integers") from None
    dtypes = []
    for field, kind, size in zip(fields, entries["TYPE"], sizes):
        dtype = _PCD_TYPES.get((kind.upper(), size))
        if dtype is None:
            raise ValueError(
                f"{path}: unsupported PCD field type for {field!r}: TYPE {kind} SIZE {size} "
                "(supported: F 4/8, I 1/2/4/8, U 1/2/4/8)"
            )
        dtypes.append(dtype)
    if any(c < 1 for c in counts) or points < 0:
        raise ValueError(f"{path}: PCD header: COUNT must be >= 1 and POINTS >= 0")
    data = entries["DATA"][0].lower() if entries["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ValueError(f"{path}: unsupported PCD DATA {data!r} (ascii, binary or binary_compressed)")
    header = {"fields": fields, "dtypes": dtypes, "counts": counts, "points": points, "data": data}
    return header, position


def _pcd_ascii(
    body: bytes, path: Path, fields: list[str], dtypes: list[str], counts: list[int], num: int
) -> list[np.ndarray]:
    tokens = body.split()
    width = sum(counts)
    if len(tokens) < width * num:
        raise ValueError(
            f"{path}: truncated PCD body: {num} points of {width} values need {width * num} values, "
            f"the file holds {len(tokens)}"
        )
    table = np.array(tokens[: width * num], dtype=object).reshape(num, width)
    columns, start = [], 0
    for field, dtype, count in zip(fields, dtypes, counts):
        text = table[:, start : start + count].astype(str)
        try:
            column = text.astype(np.float64) if dtype[1] == "f" else _parse_integers(text, dtype)
        except ValueError:
            raise ValueError(
                f"{path}: PCD ascii body holds a value of field {field!r} that is not a number of type "
                f"{np.dtype(dtype).name}"
            ) from None
        if dtype[1] != "f" and column.size:
            # The cast to the field's type would wrap an out-of-range value silently (-1 -> 255 in U 1).
            info = np.iinfo(dtype)
            outside = ((column < info.min) | (column > info.max)).astype(bool)
            if outside.any():
                raise ValueError(
                    f"{path}: PCD ascii value {column[outside].flat[0]} of field {field!r} is out of the range of "
                    f"its type {np.dtype(dtype).name}, [{info.min}, {info.max}]"
                )
        columns.append(column.astype(dtype))
        start += count
    return columns


def _parse_integers(text: np.ndarray, dtype: str) -> np.ndarray:
    """Integer text as integers (a float round trip would round 64-bit values): uint64 for unsigned fields (U 8
    values >= 2^63 do not fit int64), int64 for signed ones, Python ints where a value fits neither."""
    try:
        return text.astype(np.uint64 if np.dtype(dtype).kind == "u" else np.int64)
    except OverflowError:  # negative for uint64, or beyond 64 bits: left to the range check, value by value
        return np.array([int(token) for token in text.ravel()], dtype=object).reshape(text.shape)
