"""A file format for nested data with tensors that cannot run code on load and verifies itself.

A payload (nested dicts, lists and tuples of tensors, numpy arrays, numbers, strings, booleans and None) is
split into a flat ``{name: tensor}`` table and a JSON text that holds everything else, with references to the
tensors by name. The file is ``torch.save`` of ``{"format", "kind", "meta", "tensors", "sha256"}``: only
strings and tensors, so it loads with ``torch.load(weights_only=True)``, torch's restricted unpickler that
builds tensors and plain containers and refuses every other Python object (a pickle payload that would call a
function is rejected before anything runs). ``sha256`` covers the JSON and every tensor's name, dtype, shape
and bytes: a flipped bit anywhere in the data is an error naming the file, not a silently different model.

Writes go through :mod:`fuseseg.engine.atomic`: the bytes are serialised in memory first, so a full disk or a
file-size limit is an :class:`~fuseseg.engine.atomic.OutputError` naming the path, and the previous file stays.

Why not safetensors: it would need one more dependency and stores only a flat ``str -> str`` metadata table; the
JSON part here carries the nested, typed metadata (optimiser state, RNG states) that a bit-exact resume needs.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fuseseg.engine.atomic import write_with

__all__ = [
    "CONTAINER",
    "ForeignFileError",
    "TensorFileError",
    "UnreadableFileError",
    "UnsafeFileError",
    "decode",
    "encode",
    "load_tensor_file",
    "save_tensor_file",
    "unsafe_globals",
]

#: Container version tag stored in every file.
CONTAINER = "fuseseg-tensorfile-v1"


class TensorFileError(ValueError):
    """A tensor file is missing, damaged, fails its checksum, or is of another kind."""


class UnsafeFileError(TensorFileError):
    """A file holds Python objects beyond tensors (loading it could run code); it was not loaded."""


class UnreadableFileError(TensorFileError):
    """``torch.load`` cannot read a file at all: it is truncated or corrupt."""


class ForeignFileError(TensorFileError):
    """A file that ``torch.load`` reads but that is not a fuseseg tensor file (another container or none)."""


# ------------------------------------------------------------------------------------------------ encoding
def _store(tensors: dict[str, Tensor], name: str, tensor: Tensor) -> str:
    base, n = name or "_", 1
    while name in tensors or not name:
        name, n = f"{base}#{n}", n + 1
    t = tensor.detach().cpu()
    if not t.is_contiguous() or t.untyped_storage().nbytes() != t.numel() * t.element_size():
        t = t.contiguous().clone()  # a view would save (and hash differently) its whole storage
    tensors[name] = t
    return name


def encode(obj: Any, tensors: dict[str, Tensor] | None = None, path: str = "") -> tuple[Any, dict[str, Tensor]]:
    """Split ``obj`` into a JSON-ready structure and a ``{name: tensor}`` table (names are the paths in ``obj``).

    Raises:
        TypeError: ``obj`` holds a value of another type (named with its path).
    """
    tensors = {} if tensors is None else tensors
    if isinstance(obj, Tensor):
        return {"$tensor": _store(tensors, path, obj)}, tensors
    if isinstance(obj, np.ndarray):
        data = np.ascontiguousarray(obj).tobytes()
        raw = torch.frombuffer(bytearray(data), dtype=torch.uint8) if data else torch.zeros(0, dtype=torch.uint8)
        return {"$ndarray": _store(tensors, path, raw), "dtype": obj.dtype.str, "shape": list(obj.shape)}, tensors
    if isinstance(obj, np.generic):
        return encode(obj.item(), tensors, path)
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj, tensors
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else {"$float": repr(obj)}, tensors
    if isinstance(obj, (list, tuple)):
        items = [encode(v, tensors, f"{path}/{i}")[0] for i, v in enumerate(obj)]
        return ({"$tuple": items} if isinstance(obj, tuple) else items), tensors
    if isinstance(obj, dict):
        if all(isinstance(k, str) and not k.startswith("$") for k in obj):
            return {k: encode(v, tensors, f"{path}/{k}" if path else k)[0] for k, v in obj.items()}, tensors
        pairs = [[encode(k, tensors)[0], encode(v, tensors, f"{path}/{k}")[0]] for k, v in obj.items()]
        return {"$items": pairs}, tensors
    raise TypeError(f"cannot store {type(obj).__name__} at {path or 'the top level'}: only tensors, arrays, numbers, "
                    "strings, booleans, None, lists, tuples and dicts")  # fmt: skip


def decode(obj: Any, tensors: dict[str, Tensor]) -> Any:
    """Inverse of :func:`encode`."""
    if isinstance(obj, list):
        return [decode(v, tensors) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "$tensor" in obj:
        return tensors[obj["$tensor"]]
    if "$ndarray" in obj:
        raw = tensors[obj["$ndarray"]].numpy().tobytes()
        return np.frombuffer(raw, dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
    if "$float" in obj:
        return float(obj["$float"])
    if "$tuple" in obj:
        return tuple(decode(v, tensors) for v in obj["$tuple"])
    if "$items" in obj:
        return {decode(k, tensors): decode(v, tensors) for k, v in obj["$items"]}
    return {k: decode(v, tensors) for k, v in obj.items()}


def _digest(meta: str, tensors: dict[str, Tensor]) -> str:
    h = hashlib.sha256(meta.encode())
    for name in sorted(tensors):
        t = tensors[name]
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        if t.numel():
            h.update(memoryview(t.contiguous().reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------ files
def save_tensor_file(path: str | Path, payload: Any, kind: str) -> Path:
    """Write ``payload`` as a tensor file of ``kind`` (e.g. a format tag) to ``path``, atomically.

    Raises:
        TypeError: the payload holds a value :func:`encode` cannot store.
        OutputError: the operating system refused the write (the previous file is unchanged).
    """
    structure, tensors = encode(payload)
    meta = json.dumps(structure, allow_nan=False, separators=(",", ":"))
    record = {"format": CONTAINER, "kind": kind, "meta": meta, "tensors": tensors, "sha256": _digest(meta, tensors)}
    return write_with(path, lambda f: torch.save(record, f))


def unsafe_globals(path: str | Path) -> list[str]:
    """The Python objects (``module.name``) a torch file refers to beyond tensors, found without running it."""
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(str(path)))
    except Exception:  # a damaged or non-zip file: there is nothing to list
        return []


def load_tensor_file(path: str | Path, kind: str | tuple[str, ...], map_location: Any = "cpu") -> Any:
    """Read, verify and decode a tensor file of ``kind``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        UnsafeFileError: the file refers to Python objects beyond tensors (nothing of it was run).
        UnreadableFileError: it is truncated or corrupt (``torch.load`` cannot read it).
        ForeignFileError: ``torch.load`` reads it, but it is not a fuseseg tensor file.
        TensorFileError: it is damaged, fails its checksum, or is a tensor file of another ``kind``.
    """
    path = Path(path)
    kinds = (kind,) if isinstance(kind, str) else kind
    if not path.is_file():
        raise FileNotFoundError(f"not found: {path}")
    size = path.stat().st_size
    try:
        # Read onto the CPU: the checksum hashes the bytes there; the tensors move to map_location afterwards.
        record = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        found = unsafe_globals(path)
        if found or "Weights only load failed" in str(error):
            shown = ", ".join(found[:4]) + (" ..." if len(found) > 4 else "")
            raise UnsafeFileError(
                f"{path} holds Python objects beyond tensors ({shown or 'see torch.load'}): loading it could run "
                "code, so it was not loaded (nothing of it ran)"
            ) from None
        raise UnreadableFileError(f"cannot read {path} ({size} bytes): it is truncated or corrupt ({error})") from None
    except Exception as error:  # torch raises RuntimeError / EOFError / ValueError for damaged files
        text = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise UnreadableFileError(f"cannot read {path} ({size} bytes): it is truncated or corrupt ({text})") from None
    if not isinstance(record, dict) or record.get("format") != CONTAINER:
        tag = record.get("format") if isinstance(record, dict) else None
        raise ForeignFileError(f"{path} is not a fuseseg tensor file (format {tag!r}, expected {CONTAINER!r})")
    if record.get("kind") not in kinds:
        raise TensorFileError(f"{path} holds a {record.get('kind')!r}, expected {' or '.join(map(repr, kinds))}")
    meta, tensors = record.get("meta"), record.get("tensors")
    if not isinstance(meta, str) or not isinstance(tensors, dict):
        raise TensorFileError(f"{path} is damaged: it lacks its metadata or its tensor table")
    if _digest(meta, tensors) != record.get("sha256"):
        raise TensorFileError(
            f"{path} fails its sha256 checksum: the file was changed or damaged after it was written (e.g. a "
            "flipped bit on disk or in a copy); its content is not used"
        )
    if str(map_location) != "cpu":
        tensors = {name: t.to(map_location) for name, t in tensors.items()}
    try:
        return decode(json.loads(meta), tensors)
    except (ValueError, KeyError, TypeError) as error:  # only a file written by other code gets here
        raise TensorFileError(f"{path} is damaged: its metadata does not decode ({error})") from None
