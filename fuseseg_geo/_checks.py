"""Argument validation shared by the public entries of :mod:`fuseseg_geo`.

Every public function checks its tensors here so that a wrong input fails at the boundary with a message that
names the argument, what was expected and what was given, instead of deep inside torch.

Checks of shapes, dtypes and devices read metadata only and always run. Checks of *values* (:func:`check_finite`)
need the data on the host, which costs a device synchronisation and breaks a ``torch.compile`` graph; they run
while :func:`checks_enabled` is true, as kornia's ``KORNIA_CHECKS``: by default, unless the environment sets
``FUSESEG_GEO_CHECKS=0`` or :func:`set_checks_enabled` turns them off, and never inside a graph that
``torch.compile`` traces (a compiled graph cannot raise on data: validate the input eagerly once).
"""

from __future__ import annotations

import operator
import os
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "as_tensor",
    "check_finite",
    "check_floating",
    "check_mask",
    "check_same_device",
    "check_shape",
    "check_size",
    "checks_enabled",
    "numpy_xyz",
    "on_host",
    "opaque_ops",
    "set_checks_enabled",
]


_CHECKS = os.environ.get("FUSESEG_GEO_CHECKS", "1").strip().lower() not in ("0", "false", "no", "off")


def checks_enabled() -> bool:
    """Whether value checks run (module docstring): ``FUSESEG_GEO_CHECKS`` / :func:`set_checks_enabled`, and not
    while ``torch.compile`` traces."""
    return _CHECKS and not torch.compiler.is_compiling()


def opaque_ops() -> bool:
    """Whether ``torch.compile`` is tracing, not ``torch.export``: where the library calls its eager kernels as
    opaque custom ops (farthest point sampling, ``grid_sample``, the level positions, the occlusion test), which
    run faster than inductor's versions of them; an exported graph keeps the plain ops, so it runs without them."""
    return torch.compiler.is_compiling() and not torch.compiler.is_exporting()


def on_host(tensor: Tensor) -> bool:
    """Whether passes over ``tensor`` run in numpy on its views: on the CPU, where numpy's comparisons, nonzero,
    scans and small reductions cost a quarter to a fifth of torch's per-call and per-pass cost on one thread;
    accelerators keep torch."""
    return tensor.device.type == "cpu"


@contextmanager
def _restoring(previous: bool) -> Iterator[None]:
    global _CHECKS
    try:
        yield
    finally:
        _CHECKS = previous


def set_checks_enabled(enabled: bool) -> AbstractContextManager[None]:
    """Turn value checks on or off; usable as a context manager that restores the previous setting.

    Example:
        >>> with set_checks_enabled(False):
        ...     checks_enabled()
        False
        >>> checks_enabled()
        True
    """
    global _CHECKS
    if not isinstance(enabled, bool):
        raise TypeError(f"enabled must be a bool, got {enabled!r}")
    previous, _CHECKS = _CHECKS, enabled
    return _restoring(previous)


def as_tensor(value: Tensor | np.ndarray, name: str, dtype: torch.dtype | None = None) -> Tensor:
    """Return ``value`` as a tensor (numpy arrays are accepted at the edges of the library)."""
    if isinstance(value, Tensor):
        return value if dtype is None else value.to(dtype)
    if isinstance(value, np.ndarray):
        tensor = torch.from_numpy(np.ascontiguousarray(value))
        return tensor if dtype is None else tensor.to(dtype)
    raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(value).__name__}")


def check_size(value: Sequence[int], name: str) -> tuple[int, int]:
    """``value`` as ``(H, W)``; raises naming ``name`` unless it is a pair of positive integers (Python, numpy or
    torch integer scalars; not bools, not floats)."""
    try:
        if len(value) != 2 or any(isinstance(v, bool) for v in value):
            raise TypeError
        height, width = (operator.index(v) for v in value)  # type: ignore[call-overload]
    except TypeError:
        raise ValueError(f"{name} must be (H, W) with positive ints, got {value!r}") from None
    if height <= 0 or width <= 0:
        raise ValueError(f"{name} must be (H, W) with positive ints, got {value!r}")
    return height, width


def numpy_xyz(points: Tensor | np.ndarray, name: str = "points") -> np.ndarray:
    """The x, y, z columns of an ``(N, C >= 3)`` tensor or array as a float64 numpy array (for numpy-side fits)."""
    if isinstance(points, Tensor):
        # numpy has no bfloat16: half-precision tensors go through float32 (the fits run in float64 anyway)
        tensor = points.detach().cpu()
        array = (tensor.float() if tensor.dtype in (torch.float16, torch.bfloat16) else tensor).numpy()
    elif isinstance(points, np.ndarray):
        array = points
    else:
        raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(points).__name__}")
    if array.ndim != 2 or array.shape[1] < 3:
        raise ValueError(f"Invalid shape for {name}, expected Nx3 or wider (x, y, z, ...). Got {array.shape}")
    return np.asarray(array[:, :3], dtype=np.float64)


def check_shape(tensor: Tensor, name: str, shape: Sequence[int | str | None]) -> None:
    """Check ``tensor`` against a pattern such as ``("B", "N", 2)``.

    Integers must match exactly, strings name a free dimension (equal strings must agree), ``None`` is free.
    """
    if not isinstance(tensor, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")

    def fail() -> ValueError:  # the message is built only on failure: symbolic sizes of a traced graph have no str
        expected = "x".join(str(s) if s is not None else "*" for s in shape)
        return ValueError(f"Invalid shape for {name}, expected {expected}. Got {tuple(tensor.shape)}")

    if tensor.ndim != len(shape):
        raise fail()
    bound: dict[str, int] = {}
    for dim, want in zip(tensor.shape, shape):
        if isinstance(want, int) and dim != want:
            raise fail()
        if isinstance(want, str) and bound.setdefault(want, dim) != dim:
            raise fail()


def check_floating(tensor: Tensor, name: str) -> None:
    if not tensor.is_floating_point():
        raise TypeError(f"{name} must be a floating point tensor, got dtype {tensor.dtype}")


def check_finite(tensor: Tensor, name: str, mask: Tensor | None = None) -> None:
    """Raise if ``tensor`` holds NaN or inf (only where ``mask`` is true, if given); a no-op while
    :func:`checks_enabled` is false."""
    if not checks_enabled():
        return
    if tensor.is_floating_point():
        # One pass in the common case: a finite sum proves every entry finite (NaN and inf propagate); an
        # overflowing sum or masked-out NaN padding falls through to the entry-wise test.
        with torch.no_grad():
            total = tensor.sum(dtype=torch.float64 if tensor.dtype == torch.float64 else torch.float32)
        if bool(torch.isfinite(total)):
            return
    bad = ~torch.isfinite(tensor)
    if mask is not None:
        bad = bad & mask.reshape(mask.shape + (1,) * (bad.ndim - mask.ndim))
    if bool(bad.any()):
        raise ValueError(f"{name} holds {int(bad.sum())} non-finite values (NaN or inf); mask them out instead")


def check_mask(mask: Tensor | None, name: str, shape: tuple[int, ...], device: torch.device) -> Tensor:
    """Return a bool mask of ``shape`` (all true when ``mask`` is None)."""
    if mask is None:
        return torch.ones(shape, dtype=torch.bool, device=device)
    if not isinstance(mask, Tensor):
        raise TypeError(f"{name} must be a bool torch.Tensor, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must have dtype torch.bool, got {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"Invalid shape for {name}, expected {tuple(shape)}. Got {tuple(mask.shape)}")
    if mask.device != device:
        raise ValueError(f"{name} is on {mask.device}, expected {device}")
    return mask


def check_same_device(tensors: dict[str, Tensor]) -> None:
    devices = {name: t.device for name, t in tensors.items()}
    if len(set(devices.values())) > 1:
        raise ValueError(f"Tensors must share one device, got {devices}")
