"""LZF decompression (liblzf's format), the compression of PCD's ``DATA binary_compressed`` bodies.

The format, from liblzf's ``lzf_d.c``: a stream of runs, each opened by a control byte ``c``.
``c < 32``: a literal run of ``c + 1`` bytes follows. Otherwise a back reference: length ``c >> 5`` (7 means "read
one more byte and add it"), plus 2; distance ``((c & 31) << 8) + next byte + 1`` back from the current output end.
A back reference may overlap the bytes it produces (distance < length), which repeats a pattern.

Written here rather than taken from a package: the decoder is thirty lines of Python (about 0.1 s for the 2.6 MB
body of a 100k-point PCD), while the PyPI bindings (``lzf``, ``python-lzf``, ``lzf-python``) are compiled
extensions that would add a build dependency for it.
"""

from __future__ import annotations

__all__ = ["lzf_decompress"]


def lzf_decompress(data: bytes | bytearray | memoryview, size: int) -> bytes:
    """Decompress an LZF stream whose decompressed size is known (PCD stores it beside the stream).

    Args:
        data: the compressed bytes.
        size: the decompressed size in bytes.

    Returns:
        ``size`` bytes.

    Raises:
        ValueError: the stream is corrupt: it is truncated inside a run, refers before the start of the output,
            or does not decompress to exactly ``size`` bytes.

    Example:
        >>> lzf_decompress(bytes([2]) + b"abc" + bytes([0x20, 0x02]), 6)  # "abc", then 3 bytes from 3 back
        b'abcabc'
    """
    src = bytes(data)
    if size < 0:
        raise ValueError(f"size must be >= 0, got {size}")
    out = bytearray(size)
    ip, op, end = 0, 0, len(src)
    while ip < end:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:  # literal run
            length = ctrl + 1
            if ip + length > end:
                raise ValueError(f"corrupt LZF stream: literal run of {length} bytes at input byte {ip - 1} is cut off")
            if op + length > size:
                raise ValueError(f"corrupt LZF stream: output exceeds the stated size {size}")
            out[op : op + length] = src[ip : ip + length]
            ip += length
            op += length
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= end:
                raise ValueError(f"corrupt LZF stream: back reference at input byte {ip - 1} is cut off")
            length += src[ip]
            ip += 1
        if ip >= end:
            raise ValueError(f"corrupt LZF stream: back reference at input byte {ip - 1} is cut off")
        distance = ((ctrl & 0x1F) << 8) + src[ip] + 1
        ip += 1
        length += 2
        ref = op - distance
        if ref < 0:
            raise ValueError(f"corrupt LZF stream: back reference {distance} bytes before output byte {op}")
        if op + length > size:
            raise ValueError(f"corrupt LZF stream: output exceeds the stated size {size}")
        if distance >= length:
            out[op : op + length] = out[ref : ref + length]
        else:  # overlapping: the reference repeats the last `distance` bytes
            pattern = out[ref:op]
            reps = -(-length // distance)
            out[op : op + length] = (pattern * reps)[:length]
        op += length
    if op != size:
        raise ValueError(f"corrupt LZF stream: decompressed to {op} bytes, expected {size}")
    return bytes(out)
