"""Kernels of sensor / mounting detection (:mod:`pcground.autodetect`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def near_sample(xyz: np.ndarray, valid: np.ndarray, step: int, r_min: float, r_max: float,
                ) -> np.ndarray:
    """Indices (int64, ascending) of every ``step``-th point that is valid with horizontal
    range in [r_min, r_max]."""
    n = xyz.shape[0]
    step = max(1, step)
    out = np.empty(n // step + 1, dtype=np.int64)
    k = 0
    for i in range(0, n, step):
        if not valid[i]:
            continue
        d = math.sqrt(float(xyz[i, 0]) ** 2 + float(xyz[i, 1]) ** 2)
        if r_min <= d <= r_max:
            out[k] = i
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def lowest_two(xyz: np.ndarray, idx: np.ndarray, r_min: float, r_cell: float, n_rad: int,
               n_sec: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per polar cell (``n_rad`` rings of ``r_cell`` from ``r_min`` x ``n_sec`` sectors) of
    the points ``idx``: the index of the lowest and of the second-lowest point (-1 where
    none) and the point count."""
    n_cells = n_rad * n_sec
    low1 = np.full(n_cells, -1, dtype=np.int64)
    low2 = np.full(n_cells, -1, dtype=np.int64)
    count = np.zeros(n_cells, dtype=np.int64)
    two_pi = 2.0 * math.pi
    for j in range(idx.shape[0]):
        i = idx[j]
        x = float(xyz[i, 0])
        y = float(xyz[i, 1])
        ri = int((math.sqrt(x * x + y * y) - r_min) / r_cell)
        if ri < 0 or ri >= n_rad:
            continue
        si = int((math.atan2(y, x) + math.pi) / two_pi * n_sec)
        if si >= n_sec:
            si = n_sec - 1
        if si < 0:
            si = 0
        c = ri * n_sec + si
        count[c] += 1
        z = xyz[i, 2]
        a = low1[c]
        if a < 0 or z < xyz[a, 2]:
            low2[c] = a
            low1[c] = i
        else:
            b = low2[c]
            if b < 0 or z < xyz[b, 2]:
                low2[c] = i
    return low1, low2, count


@njit(cache=True, nogil=True)
def map_rings(raw: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``table[raw[i]]`` for every point (int64), -1 where ``raw[i]`` is outside the table."""
    n = raw.shape[0]
    m = table.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        r = raw[i]
        out[i] = table[r] if 0 <= r < m else -1
    return out
