"""Kernels of the input boundary (:func:`pcground.cloud.as_cloud`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def copy_xyz(a: np.ndarray) -> np.ndarray:
    """A C-contiguous float32 (N, 3) copy of the float32 (N, 3) view ``a`` (any strides)."""
    n = a.shape[0]
    out = np.empty(n * 3, dtype=np.float32).reshape((n, 3))
    for i in range(n):
        out[i, 0] = a[i, 0]
        out[i, 1] = a[i, 1]
        out[i, 2] = a[i, 2]
    return out


@njit(cache=True, nogil=True)
def valid_rows(xyz: np.ndarray, intensity: np.ndarray, use_intensity: bool) -> np.ndarray:
    """Rows with finite, not all-zero coordinates (and a finite intensity where
    ``use_intensity``): bool (N,)."""
    n = xyz.shape[0]
    out = np.empty(n, dtype=np.bool_)
    for i in range(n):
        x = xyz[i, 0]
        y = xyz[i, 1]
        z = xyz[i, 2]
        ok = math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
        ok = ok and (x != 0 or y != 0 or z != 0)
        if use_intensity:
            ok = ok and math.isfinite(intensity[i])
        out[i] = ok
    return out


@njit(cache=True, nogil=True)
def row_valid(x, y, z, v) -> bool:
    """Whether a row of an (N, K >= 4) point array is valid: finite, not all-zero coordinates
    and a finite intensity (the rule of :func:`split_points`; the detection's plane sample read
    straight from the rows, :func:`pcground._kernels.mount.plane_sample_rows`, applies it
    too)."""
    return (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            and (x != 0 or y != 0 or z != 0) and math.isfinite(v))


@njit(cache=True, nogil=True)
def split_points(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One pass over a float32 (N, K >= 4) point array (any strides; columns x, y, z,
    intensity, ...): a C-contiguous float32 (N, 3) copy of x, y, z, a float32 (N,) copy of the
    intensity, the valid rows (finite, not all-zero coordinates and a finite intensity, as
    :func:`valid_rows`): bool (N,), and the largest finite intensity of every row, float
    (-inf where none is finite), from which :func:`pcground.cloud.intensity_scale`'s rule
    takes the scale without a pass of its own."""
    n = a.shape[0]
    xyz = np.empty(n * 3, dtype=np.float32).reshape((n, 3))
    inten = np.empty(n, dtype=np.float32)
    valid = np.empty(n, dtype=np.bool_)
    top = np.float32(-np.inf)
    for i in range(n):
        x = a[i, 0]
        y = a[i, 1]
        z = a[i, 2]
        v = a[i, 3]
        xyz[i, 0] = x
        xyz[i, 1] = y
        xyz[i, 2] = z
        inten[i] = v
        valid[i] = row_valid(x, y, z, v)
        # +inf is not finite (NaN compares False): a select, so the copy stays branch-free
        top = v if (v > top and v < np.float32(np.inf)) else top
    return xyz, inten, valid, np.float64(top)
