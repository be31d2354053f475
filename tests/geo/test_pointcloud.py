import struct

import numpy as np
import pytest

from fuseseg_geo import read_point_cloud, samples
from fuseseg_geo.lzf import lzf_decompress


def lzf_compress(data: bytes) -> bytes:
    """A greedy LZF compressor (liblzf's format), independent of the decoder under test: literal runs of up to 32
    bytes and back references of 3..264 bytes up to 8192 back, found with a 3-byte hash table."""
    out = bytearray()
    literal = bytearray()
    table: dict[bytes, int] = {}
    i, n = 0, len(data)

    def flush() -> None:
        for start in range(0, len(literal), 32):
            chunk = literal[start : start + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literal.clear()

    while i < n:
        ref = table.get(data[i : i + 3]) if i + 3 <= n else None
        if i + 3 <= n:
            table[data[i : i + 3]] = i
        if ref is not None and 0 < i - ref <= 8192:
            length = 0
            while i + length < n and length < 264 and data[ref + length] == data[i + length]:
                length += 1  # may run past i (an overlapping reference)
            if length >= 3:
                flush()
                distance = i - ref - 1
                code = length - 2
                if code < 7:
                    out.append((code << 5) | (distance >> 8))
                else:
                    out.append((7 << 5) | (distance >> 8))
                    out.append(code - 7)
                out.append(distance & 0xFF)
                i += length
                continue
        literal.append(data[i])
        i += 1
    flush()
    return bytes(out)


FIELDS = [  # name, TYPE, SIZE, COUNT, numpy dtype
    ("x", "F", 4, 1, "<f4"),
    ("y", "F", 4, 1, "<f4"),
    ("z", "F", 4, 1, "<f4"),
    ("intensity", "F", 4, 1, "<f4"),
    ("ring", "U", 2, 1, "<u2"),
    ("timestamp", "F", 8, 1, "<f8"),
    ("label", "I", 1, 1, "<i1"),
    ("normal", "F", 4, 2, "<f4"),
]


def _known_cloud(n: int = 300) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    cloud = {
        "x": rng.normal(size=n).astype(np.float32),
        "y": np.repeat(np.float32(1.5), n),  # runs that LZF compresses with overlapping references
        "z": rng.normal(size=n).astype(np.float32),
        "intensity": rng.uniform(0, 255, n).astype(np.float32),
        "ring": (np.arange(n) % 64).astype(np.uint16),
        "timestamp": 1.6e9 + np.arange(n) * 1e-5,
        "label": rng.integers(-5, 5, n).astype(np.int8),
        "normal": rng.normal(size=(n, 2)).astype(np.float32),
    }
    cloud["x"][7] = np.nan  # NaN points stay NaN
    return cloud


def _header(n: int, data: str) -> bytes:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in FIELDS)}\nSIZE {' '.join(str(f[2]) for f in FIELDS)}\n"
        f"TYPE {' '.join(f[1] for f in FIELDS)}\nCOUNT {' '.join(str(f[3]) for f in FIELDS)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def write_pcd(path, cloud: dict[str, np.ndarray], data: str) -> None:
    n = len(cloud["x"])
    if data == "ascii":
        columns = [np.asarray(cloud[f[0]], dtype=np.float64).reshape(n, f[3]) for f in FIELDS]
        lines = []
        for i in range(n):
            values = []
            for (_, kind, _, _, _), column in zip(FIELDS, columns):
                values += [repr(float(v)) if kind == "F" else str(int(v)) for v in column[i]]
            lines.append(" ".join(values))
        path.write_bytes(_header(n, data) + ("\n".join(lines) + "\n").encode())
        return
    if data == "binary":
        record = np.dtype([(f[0], f[4], (f[3],)) for f in FIELDS])
        table = np.zeros(n, dtype=record)
        for f in FIELDS:
            table[f[0]] = np.asarray(cloud[f[0]], dtype=f[4]).reshape(n, f[3])
        path.write_bytes(_header(n, data) + table.tobytes())
        return
    body = b"".join(np.asarray(cloud[f[0]], dtype=f[4]).tobytes() for f in FIELDS)  # field-major
    compressed = lzf_compress(body)
    path.write_bytes(_header(n, data) + struct.pack("<II", len(compressed), len(body)) + compressed)


def _assert_equal_clouds(got: dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> None:
    assert set(got) == set(expected)
    for name, value in expected.items():
        assert got[name].dtype == np.dtype(dict((f[0], f[4]) for f in FIELDS)[name]), name
        np.testing.assert_array_equal(got[name], value, err_msg=name)


class TestLzf:
    def test_round_trip_with_an_independent_compressor(self):
        rng = np.random.default_rng(1)
        data = bytes(rng.integers(0, 4, 5000, dtype=np.uint8)) + b"abc" * 400 + bytes(rng.bytes(3000))
        compressed = lzf_compress(data)
        assert len(compressed) < len(data)
        assert lzf_decompress(compressed, len(data)) == data

    def test_literal_only_and_overlapping_references(self):
        assert lzf_decompress(bytes([4]) + b"hello", 5) == b"hello"
        # "a", then a reference of 9 bytes starting 1 back: a run
        assert lzf_decompress(bytes([0]) + b"a" + bytes([(7 << 5) | 0, 0, 0]), 10) == b"a" * 10

    @pytest.mark.parametrize(
        ("stream", "size", "match"),
        [
            (bytes([4]) + b"hel", 5, "cut off"),
            (bytes([0x20, 0x05]), 3, "before output byte 0"),
            (bytes([1]) + b"ab", 5, "decompressed to 2 bytes, expected 5"),
            (bytes([4]) + b"hello", 3, "exceeds"),
        ],
    )
    def test_corrupt_streams(self, stream, size, match):
        with pytest.raises(ValueError, match=match):
            lzf_decompress(stream, size)


class TestPcd:
    @pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
    def test_round_trip(self, tmp_path, data):
        cloud = _known_cloud()
        path = tmp_path / f"cloud_{data}.pcd"
        write_pcd(path, cloud, data)
        _assert_equal_clouds(read_point_cloud(path), cloud)

    def test_empty_cloud(self, tmp_path):
        cloud = {k: v[:0] for k, v in _known_cloud().items()}
        for data in ("ascii", "binary", "binary_compressed"):
            write_pcd(tmp_path / f"e_{data}.pcd", cloud, data)
            assert read_point_cloud(tmp_path / f"e_{data}.pcd")["x"].shape == (0,)

    @pytest.mark.parametrize("frame", samples.OPENCALIB_FRAMES)
    def test_real_opencalib_pcd(self, frame, tmp_path):
        path = samples.opencalib_frame_dir(frame) / "calib.pcd"
        header = path.read_bytes()[:400].decode("ascii", errors="replace")
        points = int(header.split("POINTS ")[1].split()[0])
        cloud = read_point_cloud(path)
        assert list(cloud) == ["x", "y", "z", "intensity", "ring", "timestamp"]
        assert all(v.shape == (points,) for v in cloud.values())
        assert cloud["ring"].dtype == np.uint16 and cloud["ring"].min() == 0 and cloud["ring"].max() == 63
        assert cloud["timestamp"].dtype == np.float64
        assert all(np.isfinite(cloud[k]).all() for k in ("x", "y", "z", "intensity", "timestamp"))
        # one sweep: the timestamps span about 0.1 s (a 10 Hz LiDAR)
        assert 0.05 < cloud["timestamp"].max() - cloud["timestamp"].min() < 0.2
        # each ring is one cone: its elevations spread little around their median
        elevation = np.degrees(np.arctan2(cloud["z"], np.hypot(cloud["x"], cloud["y"])))
        spread = [np.percentile(np.abs(elevation[cloud["ring"] == r] - np.median(elevation[cloud["ring"] == r])), 90)
                  for r in range(64)]  # fmt: skip
        assert max(spread) < 0.5
        # re-written binary (uncompressed) by numpy reads back the same
        record = np.dtype([(k, v.dtype) for k, v in cloud.items()])
        table = np.zeros(points, dtype=record)
        for k, v in cloud.items():
            table[k] = v
        text = header.split("DATA")[0] + "DATA binary\n"
        (tmp_path / "plain.pcd").write_bytes(text.encode() + table.tobytes())
        again = read_point_cloud(tmp_path / "plain.pcd")
        for k, v in cloud.items():
            np.testing.assert_array_equal(again[k], v)

    def test_unsupported_type(self, tmp_path):
        path = tmp_path / "half.pcd"
        path.write_bytes(
            b"VERSION 0.7\nFIELDS x\nSIZE 2\nTYPE F\nCOUNT 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n\0\0"
        )
        with pytest.raises(ValueError, match=r"half.pcd.*unsupported PCD field type for 'x': TYPE F SIZE 2"):
            read_point_cloud(path)

    @pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
    def test_truncated_body(self, tmp_path, data):
        path = tmp_path / f"cut_{data}.pcd"
        write_pcd(path, _known_cloud(), data)
        blob = path.read_bytes()
        path.write_bytes(blob[: len(blob) - 40])
        with pytest.raises(ValueError, match=f"cut_{data}.pcd.*truncated"):
            read_point_cloud(path)

    def test_malformed_header(self, tmp_path):
        path = tmp_path / "bad.pcd"
        path.write_bytes(b"VERSION 0.7\nFIELDS x y\nSIZE 4\nTYPE F F\nDATA binary\n")
        with pytest.raises(ValueError, match="bad.pcd.*one entry per field"):
            read_point_cloud(path)
        path.write_bytes(b"VERSION 0.7\nFIELDS x\nSIZE 4\nTYPE F\nPOINTS 1\nDATA lzma\n")
        with pytest.raises(ValueError, match="bad.pcd.*unsupported PCD DATA 'lzma'"):
            read_point_cloud(path)
        path.write_bytes(b"VERSION 0.7\nFIELDS x\n")
        with pytest.raises(ValueError, match="bad.pcd.*DATA line"):
            read_point_cloud(path)


class TestRawFormats:
    def test_kitti_bin(self):
        path = samples.kitti_object_root() / "training" / "velodyne" / "000000.bin"
        raw = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        cloud = read_point_cloud(path)
        assert list(cloud) == ["x", "y", "z", "intensity"]
        np.testing.assert_array_equal(np.stack(list(cloud.values()), 1), raw)

    def test_nuscenes_pcd_bin(self):
        cloud = read_point_cloud(samples.nuscenes_lidar_path())
        raw = np.fromfile(samples.nuscenes_lidar_path(), dtype=np.float32).reshape(-1, 5)
        assert list(cloud) == ["x", "y", "z", "intensity", "ring"] and len(cloud["x"]) == 34688
        assert cloud["ring"].dtype == np.int64 and set(np.unique(cloud["ring"])) == set(range(32))
        np.testing.assert_array_equal(cloud["ring"], raw[:, 4].astype(np.int64))
        np.testing.assert_array_equal(cloud["y"], raw[:, 1])

    def test_errors(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nope.bin"):
            read_point_cloud(tmp_path / "nope.bin")
        (tmp_path / "short.bin").write_bytes(np.zeros(5, np.float32).tobytes())
        with pytest.raises(ValueError, match="short.bin.*not whole rows of 4 float32"):
            read_point_cloud(tmp_path / "short.bin")
        (tmp_path / "ring.pcd.bin").write_bytes(np.full(5, 0.5, np.float32).tobytes())
        with pytest.raises(ValueError, match="ring.pcd.bin.*non-integer"):
            read_point_cloud(tmp_path / "ring.pcd.bin")
        (tmp_path / "cloud.ply").write_bytes(b"ply\n")
        with pytest.raises(ValueError, match="cloud.ply.*unknown point cloud format"):
            read_point_cloud(tmp_path / "cloud.ply")
