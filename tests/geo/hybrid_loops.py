"""The level positions of :class:`~fuseseg_geo.HybridField` by the algorithm of :mod:`fuseseg_geo.hybrid`'s
docstring, in float64 numpy loops: the reference the hybrid tests compare against (importable from their folder)."""

from __future__ import annotations

import math

import numpy as np

from fuseseg_geo.hybrid import FILL_KERNEL, FILL_TRUST


def level_positions_loops(exact: np.ndarray, cover: np.ndarray, spline: np.ndarray) -> np.ndarray:
    """Positions ``(h, w, 2)`` of one sample's level.

    Args:
        exact: ``(H, W, 2)`` the mean exact position of each target pixel's correspondences, 0 where it has none.
        cover: ``(H, W)`` 1 where a target pixel has a correspondence, else 0.
        spline: ``(h, w, 2)`` the spline at the level's pixel centres.

    Footprints ``floor(i H / h) .. ceil((i + 1) H / h) - 1``; the fill by explicit sums over :data:`FILL_KERNEL`.
    """
    (height, width), (h, w) = cover.shape, spline.shape[:2]
    share, own = np.zeros((h, w)), np.zeros((h, w, 2))
    for i in range(h):
        r0, r1 = math.floor(i * height / h), math.ceil((i + 1) * height / h)
        for j in range(w):
            c0, c1 = math.floor(j * width / w), math.ceil((j + 1) * width / w)
            share[i, j] = cover[r0:r1, c0:c1].mean()
            own[i, j] = exact[r0:r1, c0:c1].reshape(-1, 2).mean(0) - share[i, j] * spline[i, j]
    kernel = np.array(FILL_KERNEL)
    kh, kw = kernel.shape
    positions = np.zeros((h, w, 2))
    for i in range(h):
        for j in range(w):
            num, den = np.zeros(2), 0.0
            for di in range(kh):
                for dj in range(kw):
                    y, x = i + di - kh // 2, j + dj - kw // 2
                    if 0 <= y < h and 0 <= x < w:
                        num += kernel[di, dj] * own[y, x]
                        den += kernel[di, dj] * share[y, x]
            trust = min(1.0, den / (FILL_TRUST * kernel.sum()))
            neighbours = num / den if den > 0 else np.zeros(2)
            positions[i, j] = spline[i, j] + own[i, j] + (1 - share[i, j]) * trust * neighbours
    return positions
