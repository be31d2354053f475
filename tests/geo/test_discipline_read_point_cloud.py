"""read_point_cloud: smoke, exceptions, shapes, values against numpy parsing, gradients (none), torch.compile.

References: ``np.fromfile`` for the raw float32 rows (KITTI ``.bin``: x, y, z, reflectance; nuScenes ``.pcd.bin``:
x, y, z, intensity, ring), and a PCD reader written here from the format's description: header lines up to
``DATA``, then whitespace-separated text (``ascii``), packed little-endian records (``binary``) or two ``uint32``
sizes and an LZF stream of the field-major body (``binary_compressed``), decoded by a plain Python LZF loop. The
synthetic files are written here too (compressed ones as literal runs, a valid LZF stream that needs no
compressor); the bundled OpenCalib ``calib.pcd`` files are real ``binary_compressed`` clouds.

There is no gradient: the reader returns numpy arrays. It does file I/O, which ``torch.compile`` runs outside its
graphs (graph breaks); the compiled caller must give the same arrays.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from fuseseg_geo import read_point_cloud, samples

VELODYNE = samples.kitti_object_root() / "training" / "velodyne"
TYPES = {"F": "f", "I": "i", "U": "u"}


def _lzf_decompress(stream: bytes, size: int) -> bytes:
    """liblzf's format: a control byte < 32 starts a literal run of ctrl + 1 bytes; otherwise a back reference of
    length (ctrl >> 5) + 2 (7: plus the next byte) at distance ((ctrl & 31) << 8 | next byte) + 1."""
    out = bytearray()
    i = 0
    while i < len(stream):
        ctrl = stream[i]
        i += 1
        if ctrl < 32:
            out += stream[i : i + ctrl + 1]
            i += ctrl + 1
            continue
        length = ctrl >> 5
        if length == 7:
            length += stream[i]
            i += 1
        start = len(out) - ((ctrl & 31) << 8) - stream[i] - 1
        i += 1
        length += 2
        if start + length <= len(out):
            out += out[start : start + length]
        else:  # an overlapping reference repeats what it is writing
            for j in range(length):
                out.append(out[start + j])
    assert len(out) == size
    return bytes(out)


def _literal_lzf(data: bytes) -> bytes:
    return b"".join(bytes([len(data[i : i + 32]) - 1]) + data[i : i + 32] for i in range(0, len(data), 32))


def _numpy_pcd(path: Path) -> dict[str, np.ndarray]:
    """The reference reader: fields by their own names (padding ``_`` skipped), ``(N,)`` or ``(N, count)``."""
    blob = path.read_bytes()
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = blob.index(b"\n", offset)
        line, offset = blob[offset:end].decode().strip(), end + 1
        if line and not line.startswith("#"):
            key, *values = line.split()
            header[key] = values
            if key == "DATA":
                break
    fields = header["FIELDS"]
    dtypes = [np.dtype(f"<{TYPES[t]}{s}") for t, s in zip(header["TYPE"], header["SIZE"])]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    num = int(header["POINTS"][0])
    kind = header["DATA"][0]
    if kind == "ascii":
        table = np.array(blob[offset:].split()[: num * sum(counts)], dtype=str).reshape(num, sum(counts))
        starts = np.cumsum([0, *counts])
        columns = [
            table[:, a:b].astype({"f": np.float64, "i": np.int64, "u": np.uint64}[d.kind]).astype(d)
            for a, b, d in zip(starts, starts[1:], dtypes)
        ]
    elif kind == "binary":
        record = np.dtype([(f"f{i}", d, (c,)) for i, (d, c) in enumerate(zip(dtypes, counts))])
        table = np.frombuffer(blob, record, num, offset)
        columns = [table[f"f{i}"] for i in range(len(fields))]
    else:
        compressed, size = struct.unpack_from("<II", blob, offset)
        body = _lzf_decompress(blob[offset + 8 : offset + 8 + compressed], size)
        columns, start = [], 0
        for d, c in zip(dtypes, counts):
            columns.append(np.frombuffer(body, d, num * c, start).reshape(num, c))
            start += num * c * d.itemsize
    shaped = {f: col.reshape(num, c) for f, col, c in zip(fields, columns, counts) if f != "_"}
    return {f: col[:, 0] if col.shape[1] == 1 else col for f, col in shaped.items()}


def _write_pcd(path: Path, fields: list[tuple[str, str, int, int]], values: dict[str, np.ndarray], data: str) -> Path:
    """Write a PCD file: ``fields`` as (name, TYPE, SIZE, COUNT); ``values[name]`` ``(N,)`` or ``(N, COUNT)``."""
    num = len(next(iter(values.values())))
    dtypes = [np.dtype(f"<{TYPES[t]}{s}") for _, t, s, _ in fields]
    columns = [np.asarray(values[f]).astype(d).reshape(num, c) for (f, _, _, c), d in zip(fields, dtypes)]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\nSIZE {' '.join(str(f[2]) for f in fields)}\n"
        f"TYPE {' '.join(f[1] for f in fields)}\nCOUNT {' '.join(str(f[3]) for f in fields)}\n"
        f"WIDTH {num}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {num}\nDATA {data}\n"
    ).encode()
    if data == "ascii":
        rows = np.concatenate([c.astype(object) for c in columns], 1) if columns else np.zeros((num, 0))
        body = "".join(" ".join(repr(float(v)) if isinstance(v, float) else str(v) for v in row) + "\n" for row in rows)
        path.write_bytes(header + body.encode())
    elif data == "binary":
        record = np.dtype([(f"f{i}", d, (c,)) for i, (d, (_, _, _, c)) in enumerate(zip(dtypes, fields))])
        table = np.zeros(num, record)
        for i, column in enumerate(columns):
            table[f"f{i}"] = column
        path.write_bytes(header + table.tobytes())
    else:
        body = b"".join(c.tobytes() for c in columns)
        stream = _literal_lzf(body)
        path.write_bytes(header + struct.pack("<II", len(stream), len(body)) + stream)
    return path


# Every TYPE / SIZE the format allows, and a field with COUNT 3: (name, TYPE, SIZE, COUNT).
ALL_TYPES = [
    *[(name, "F", 4, 1) for name in ("x", "y", "z", "intensity")],
    ("ring", "U", 2, 1),
    ("timestamp", "F", 8, 1),
    *[(f"i{size}", "I", size, 1) for size in (1, 2, 4, 8)],
    *[(f"u{size}", "U", size, 1) for size in (1, 4, 8)],
    ("normal", "F", 4, 3),
]


def _values(num: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for name, kind, size, count in ALL_TYPES:
        dtype = np.dtype(f"<{TYPES[kind]}{size}")
        shape = (num,) if count == 1 else (num, count)
        if kind == "F":
            out[name] = rng.normal(0, 20, shape).astype(dtype)
        else:
            info = np.iinfo(dtype)
            out[name] = rng.integers(info.min, info.max, shape, dtype=dtype, endpoint=True)
    if num > 2:
        out["x"][1] = np.nan  # NaN points stay
        out["i8"][2] = 2**62 + 1  # beyond float64's integers: parsed as an integer
        out["u8"][2] = 2**63 + 1  # beyond int64: parsed as uint64
    return out


class TestReadPointCloud:
    def test_smoke(self) -> None:
        cloud = read_point_cloud(VELODYNE / "000000.bin")
        assert list(cloud) == ["x", "y", "z", "intensity"]
        assert all(v.dtype == np.float32 and v.shape == cloud["x"].shape for v in cloud.values())
        assert cloud["x"].shape[0] > 100000

    @pytest.mark.parametrize(
        ("name", "content", "match"),
        [
            ("cloud.ply", b"ply\n", "unknown point cloud format"),
            ("cloud.xyz", b"1 2 3\n", "unknown point cloud format"),
            ("short.bin", np.zeros(5, np.float32).tobytes(), "not whole rows of 4 float32"),
            ("short.pcd.bin", np.zeros(7, np.float32).tobytes(), "not whole rows of 5 float32"),
            ("ring.pcd.bin", np.array([1, 2, 3, 4, 0.5], np.float32).tobytes(), "ring column"),
            ("nodata.pcd", b"VERSION 0.7\nFIELDS x\nSIZE 4\nTYPE F\nPOINTS 0\n", "DATA line"),
            ("nofields.pcd", b"SIZE 4\nTYPE F\nPOINTS 0\nDATA ascii\n", "lacks FIELDS"),
            ("nosize.pcd", b"FIELDS x\nTYPE F\nPOINTS 0\nDATA ascii\n", "lacks SIZE"),
            ("notype.pcd", b"FIELDS x\nSIZE 4\nPOINTS 0\nDATA ascii\n", "lacks TYPE"),
            ("counts.pcd", b"FIELDS x y\nSIZE 4 4\nTYPE F\nPOINTS 0\nDATA ascii\n", "one entry per field"),
            ("size.pcd", b"FIELDS x\nSIZE four\nTYPE F\nPOINTS 0\nDATA ascii\n", "must be integers"),
            ("points.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS\nDATA ascii\n", "must be integers"),
            ("half.pcd", b"FIELDS x\nSIZE 2\nTYPE F\nPOINTS 0\nDATA ascii\n", "field type for 'x': TYPE F SIZE 2"),
            ("char.pcd", b"FIELDS c\nSIZE 1\nTYPE C\nPOINTS 0\nDATA ascii\n", "field type for 'c'"),
            ("count0.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nCOUNT 0\nPOINTS 0\nDATA ascii\n", "COUNT must be >= 1"),
            ("negative.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS -1\nDATA ascii\n", "POINTS >= 0"),
            ("lzma.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 0\nDATA lzma\n", "unsupported PCD DATA 'lzma'"),
            ("twice.pcd", b"FIELDS intensity i\nSIZE 4 4\nTYPE F F\nPOINTS 0\nDATA ascii\n", "'intensity' appears"),
            ("cut.pcd", b"FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 2\nDATA ascii\n1 2\n3\n", "truncated PCD body"),
            ("word.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 1\nDATA ascii\nnear\n", "not a number"),
            ("intword.pcd", b"FIELDS r\nSIZE 2\nTYPE U\nPOINTS 1\nDATA ascii\n1.5\n", "not a number"),
            ("cutbin.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 2\nDATA binary\n" + b"\x00" * 7, "truncated PCD body"),
            ("nosizes.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 1\nDATA binary_compressed\n\x04\x00", "size header"),
            ("cutlzf.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 1\nDATA binary_compressed\n"
             + struct.pack("<II", 5, 4) + b"\x03ab", "truncated PCD body"),
            ("wrongsize.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 2\nDATA binary_compressed\n"
             + struct.pack("<II", 5, 4) + b"\x03abcd", "decompresses to 4 bytes, 2 points need 8"),
            ("badref.pcd", b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 1\nDATA binary_compressed\n"
             + struct.pack("<II", 2, 4) + b"\x20\x05", "corrupt LZF stream"),
        ],
    )  # fmt: skip
    def test_exception(self, name: str, content: bytes, match: str, tmp_path: Path) -> None:
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(ValueError, match=f"{name.replace('.', '[.]')}: .*{match}"):
            read_point_cloud(path)

    @pytest.mark.parametrize(("name", "size"), [("odd.bin", 17), ("odd.pcd.bin", 22)])
    def test_exception_partial_float(self, name: str, size: int, tmp_path: Path) -> None:
        (tmp_path / name).write_bytes(b"\x00" * size)
        with pytest.raises(ValueError, match=name.replace(".", "[.]")):
            read_point_cloud(tmp_path / name)

    @pytest.mark.parametrize(("kind", "value"), [("U", "-1"), ("U", "300"), ("I", "200")])
    def test_exception_ascii_integer_out_of_range(self, kind: str, value: str, tmp_path: Path) -> None:
        path = tmp_path / "range.pcd"
        path.write_bytes(f"FIELDS v\nSIZE 1\nTYPE {kind}\nPOINTS 1\nDATA ascii\n{value}\n".encode())
        with pytest.raises(ValueError, match="range[.]pcd"):
            read_point_cloud(path)

    def test_feature_ascii_uint64_above_int64(self, tmp_path: Path) -> None:
        path = tmp_path / "u8.pcd"
        path.write_bytes(f"FIELDS v\nSIZE 8\nTYPE U\nPOINTS 2\nDATA ascii\n{2**63 + 5}\n{2**64 - 1}\n".encode())
        assert read_point_cloud(path)["v"].tolist() == [2**63 + 5, 2**64 - 1]

    @pytest.mark.parametrize(
        ("kind", "size", "values", "bad", "low", "high"),
        [
            ("U", 1, ["0", "255", "-1"], -1, 0, 255),
            ("I", 2, ["-32768", "32768", "5"], 32768, -32768, 32767),
            ("U", 8, [str(2**64 - 1), str(2**64)], 2**64, 0, 2**64 - 1),
            ("I", 8, [str(-(2**63)), str(-(2**63) - 1)], -(2**63) - 1, -(2**63), 2**63 - 1),
        ],
    )
    def test_exception_ascii_integer_out_of_range_names_field_value_and_range(
        self, kind: str, size: int, values: list[str], bad: int, low: int, high: int, tmp_path: Path
    ) -> None:
        # in the second field, after a legal first one: the message names the field, the value and the range
        path = tmp_path / "range.pcd"
        body = "".join(f"1 {v}\n" for v in values)
        header = f"FIELDS x ring\nSIZE 4 {size}\nTYPE F {kind}\nPOINTS {len(values)}\nDATA ascii\n"
        path.write_bytes((header + body).encode())
        with pytest.raises(ValueError, match=rf"range[.]pcd: .*value {bad} of field 'ring' .*\[{low}, {high}\]"):
            read_point_cloud(path)
        # the same values inside the range are read exactly (as Python ints: no float round trip)
        legal = [v for v in values if low <= int(v) <= high]
        path.write_bytes((header.replace(f"POINTS {len(values)}", f"POINTS {len(legal)}")
                          + "".join(f"1 {v}\n" for v in legal)).encode())  # fmt: skip
        assert read_point_cloud(path)["ring"].tolist() == [int(v) for v in legal]

    @pytest.mark.parametrize(("name", "size", "record"), [("odd.bin", 20, 16), ("odd.pcd.bin", 24, 20)])
    def test_exception_partial_row_names_size_and_record(
        self, name: str, size: int, record: int, tmp_path: Path
    ) -> None:
        (tmp_path / name).write_bytes(b"\x00" * size)  # whole float32, but not whole rows
        with pytest.raises(ValueError, match=rf"{name.replace('.', '[.]')}: {size} bytes .* multiple of {record}"):
            read_point_cloud(tmp_path / name)

    def test_exception_missing(self, tmp_path: Path) -> None:
        for name in ("absent.bin", "absent.pcd.bin", "absent.pcd"):
            with pytest.raises(FileNotFoundError, match=name.replace(".", "[.]")):
                read_point_cloud(tmp_path / name)
        (tmp_path / "folder.pcd").mkdir()
        with pytest.raises(FileNotFoundError, match="folder[.]pcd"):
            read_point_cloud(tmp_path / "folder.pcd")

    @pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
    @pytest.mark.parametrize("num", [0, 1, 7])
    def test_cardinality_pcd(self, data: str, num: int, tmp_path: Path) -> None:
        cloud = read_point_cloud(_write_pcd(tmp_path / "c.pcd", ALL_TYPES, _values(num), data))
        assert list(cloud) == [f[0] for f in ALL_TYPES]
        for name, _, _, count in ALL_TYPES:
            assert cloud[name].shape == ((num,) if count == 1 else (num, count)), name

    @pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
    def test_cardinality_padding_aliases_and_organised_clouds(self, data: str, tmp_path: Path) -> None:
        # padding fields "_" are skipped; reflectance / i / t / time are the conventional names' aliases; a cloud
        # of HEIGHT x WIDTH without POINTS has HEIGHT * WIDTH points in the file's order
        fields = [("x", "F", 4, 1), ("_", "U", 1, 4), ("reflectance", "F", 4, 1), ("t", "F", 8, 1), ("y", "F", 4, 1)]
        index = np.arange(6.0)
        values = {"x": index, "_": np.zeros((6, 4)), "reflectance": index / 10, "t": index * 1e-3, "y": -index}
        path = _write_pcd(tmp_path / "o.pcd", fields, values, data)
        text = path.read_bytes().replace(b"WIDTH 6\nHEIGHT 1\n", b"WIDTH 3\nHEIGHT 2\n").replace(b"POINTS 6\n", b"")
        path.write_bytes(text)
        cloud = read_point_cloud(path)
        assert list(cloud) == ["x", "intensity", "timestamp", "y"]
        np.testing.assert_array_equal(cloud["intensity"], (np.arange(6.0) / 10).astype(np.float32))
        assert cloud["timestamp"].dtype == np.float64 and cloud["y"].tolist() == [0, -1, -2, -3, -4, -5]

    @pytest.mark.parametrize("suffix", [".bin", ".pcd.bin"])
    @pytest.mark.parametrize("num", [0, 1, 5])
    def test_cardinality_raw(self, suffix: str, num: int, tmp_path: Path) -> None:
        columns = 4 if suffix == ".bin" else 5
        rows = np.arange(num * columns, dtype=np.float32).reshape(num, columns)
        if num:
            rows[0, :3] = np.nan  # no point is dropped, NaN ones included
        path = tmp_path / f"sweep{suffix.upper() if num == 1 else suffix}"  # the suffix is case-insensitive
        rows.tofile(path)
        cloud = read_point_cloud(path)
        assert len(cloud) == columns and all(v.shape == (num,) for v in cloud.values())
        assert np.isnan(cloud["x"][:1]).all()

    @pytest.mark.parametrize("name", samples.KITTI_OBJECT_FRAMES)
    def test_feature_kitti_bin(self, name: str) -> None:
        raw = np.fromfile(VELODYNE / f"{name}.bin", dtype="<f4").reshape(-1, 4)
        cloud = read_point_cloud(VELODYNE / f"{name}.bin")
        for i, field in enumerate(("x", "y", "z", "intensity")):
            np.testing.assert_array_equal(cloud[field], raw[:, i])
            assert cloud[field].flags.c_contiguous and cloud[field].flags.writeable

    def test_feature_nuscenes_pcd_bin(self) -> None:
        raw = np.fromfile(samples.nuscenes_lidar_path(), dtype="<f4").reshape(-1, 5)
        cloud = read_point_cloud(samples.nuscenes_lidar_path())
        for i, field in enumerate(("x", "y", "z", "intensity")):
            np.testing.assert_array_equal(cloud[field], raw[:, i])
        assert cloud["ring"].dtype == np.int64  # documented: beam numbers, stored as float32
        np.testing.assert_array_equal(cloud["ring"], raw[:, 4].astype(np.int64))

    @pytest.mark.parametrize("frame", ["1", pytest.param("2", marks=pytest.mark.slow)])
    def test_feature_real_pcd(self, frame: str) -> None:
        path = samples.opencalib_frame_dir(frame) / "calib.pcd"
        assert b"DATA binary_compressed" in path.read_bytes()[:400]
        cloud, expected = read_point_cloud(path), _numpy_pcd(path)
        assert list(cloud) == list(expected) == ["x", "y", "z", "intensity", "ring", "timestamp"]
        for field, values in expected.items():
            assert cloud[field].dtype == values.dtype, field
            np.testing.assert_array_equal(cloud[field], values, err_msg=field)

    @pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
    def test_feature_pcd_against_numpy(self, data: str, tmp_path: Path) -> None:
        path = _write_pcd(tmp_path / f"all_{data}.pcd", ALL_TYPES, _values(40, seed=3), data)
        cloud, expected = read_point_cloud(path), _numpy_pcd(path)
        assert list(cloud) == list(expected)
        for field, values in expected.items():
            assert cloud[field].dtype == values.dtype, field
            np.testing.assert_array_equal(cloud[field], values, err_msg=field)
        assert cloud["i8"][2] == 2**62 + 1 and np.isnan(cloud["x"][1])

    def test_feature_compressed_back_references(self, tmp_path: Path) -> None:
        # a literal "\x07" then a reference of 7 bytes at distance 1: the run that LZF writes for a constant field
        stream = bytes([0x00, 0x07, (5 << 5) | 0, 0x00])
        path = tmp_path / "run.pcd"
        header = b"FIELDS ring\nSIZE 1\nTYPE U\nCOUNT 1\nWIDTH 8\nHEIGHT 1\nPOINTS 8\nDATA binary_compressed\n"
        path.write_bytes(header + struct.pack("<II", len(stream), 8) + stream)
        assert read_point_cloud(path)["ring"].tolist() == [7] * 8 == _numpy_pcd(path)["ring"].tolist()

    def test_gradcheck_not_differentiable(self) -> None:
        # A file reader: numpy arrays, no autograd graph to check.
        cloud = read_point_cloud(samples.nuscenes_lidar_path())
        assert all(isinstance(v, np.ndarray) for v in cloud.values())

    @pytest.mark.slow  # dynamo walks into pathlib and numpy before each graph break: seconds, not milliseconds
    def test_dynamo(self) -> None:
        # File I/O is not traced (graph breaks, as expected): the compiled caller still gets the same arrays.
        def load(path: Path) -> torch.Tensor:
            cloud = read_point_cloud(path)
            return torch.from_numpy(np.stack([cloud["x"], cloud["y"], cloud["z"]], 1)) * 2.0

        torch._dynamo.reset()
        compiled = torch.compile(load, backend="eager")
        path = samples.nuscenes_lidar_path()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # dynamo's note on the untraceable builtins
            got = compiled(path)
        assert torch.equal(got, load(path))
