"""Argument validation of :mod:`fuseseg_geo`, public for the packages built on it.

The library's own entries check their inputs with these functions; a consumer (the fuseseg models) uses the same
ones, so that a wrong tensor gets the same message everywhere: the argument's name, what was expected and what
was given (``Invalid shape for points_src, expected BxNx2. Got (1, 5)``).

Example:
    >>> import torch
    >>> check_shape(torch.zeros(2, 5, 2), "target_xy", ("B", "N", 2))
    >>> check_mask(None, "mask", (2, 5), torch.device("cpu")).all().item()
    True
"""

from __future__ import annotations

from fuseseg_geo._checks import (
    check_finite,
    check_floating,
    check_mask,
    check_same_device,
    check_shape,
    check_size,
)

__all__ = ["check_finite", "check_floating", "check_mask", "check_same_device", "check_shape", "check_size"]
