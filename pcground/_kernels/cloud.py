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
    takes the scale without a pass of its own; a largest value of zero is +0.0. A
    C-contiguous (N, 4) array takes :func:`split_rows4`, which vectorises."""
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
    # + 0.0: a largest value of zero is +0.0 whatever the signs of the zeros (as split_rows4)
    return xyz, inten, valid, np.float64(top) + 0.0


#: float32 bit patterns: the exponent field (all ones: inf or NaN) and all but the sign
_EXP_BITS = np.uint32(0x7F800000)
_ABS_BITS = np.uint32(0x7FFFFFFF)
_SIGN_BIT = np.uint32(0x80000000)


@njit(cache=True, nogil=True)
def _split_rows4_loop(flat: np.ndarray, bits: np.ndarray, xyz: np.ndarray, inten: np.ndarray,
                      valid: np.ndarray) -> np.uint32:
    """The loop of :func:`split_rows4`: the rows' copies into ``xyz`` (flat, 3N) and
    ``inten`` (N), their valid flags into ``valid`` (N); returns the largest order key of the
    rows' finite intensities (a uint32 that orders as the values do), 0 where none is
    finite.

    Written on the bit patterns (``bits``: ``flat`` seen as uint32) with a constant row
    stride and no branch, so that LLVM vectorises it (about 3x faster than
    :func:`split_points`' scalar loop on the 2-core EPYC): a value is finite where its
    exponent field is not all ones, a coordinate is zero (either sign) where its bits but the
    sign are."""
    n = inten.shape[0]
    top = np.uint32(0)
    for i in range(n):
        b = 4 * i
        xyz[3 * i] = flat[b]
        xyz[3 * i + 1] = flat[b + 1]
        xyz[3 * i + 2] = flat[b + 2]
        inten[i] = flat[b + 3]
        bx = bits[b]
        by = bits[b + 1]
        bz = bits[b + 2]
        bv = bits[b + 3]
        fin = (((bx & _EXP_BITS) != _EXP_BITS) & ((by & _EXP_BITS) != _EXP_BITS)
               & ((bz & _EXP_BITS) != _EXP_BITS) & ((bv & _EXP_BITS) != _EXP_BITS))
        valid[i] = fin & (((bx | by | bz) & _ABS_BITS) != 0)
        # the order key: ~bits below zero, bits | sign from zero up (-0.0 just below +0.0),
        # in arithmetic (with selects here LLVM did not vectorise the loop); never 0 for a
        # finite value, 0 for inf and NaN
        key = bv ^ (np.uint32((bv >> np.uint32(31)) * np.uint32(0x7FFFFFFF)) | _SIGN_BIT)
        key = np.uint32(key * np.uint32((bv & _EXP_BITS) != _EXP_BITS))
        top = key if key > top else top   # (a select, not max(): nothing compiled per process)
    return top


@njit(cache=True, nogil=True)
def _float_of_bits(b: np.uint32) -> float:
    """The float32 value of the finite bit pattern ``b``, exactly, as float64: sign, exponent
    and mantissa taken apart (an array ``view`` would compile numba's implementation of it in
    every process with an empty cache, 0.24-0.84 s)."""
    e = np.int64((b >> np.uint32(23)) & np.uint32(0xFF))
    m = np.int64(b & np.uint32(0x7FFFFF))
    if e == 0:   # subnormal: m * 2**-149
        k = -149
    else:
        m = m + np.int64(0x800000)
        k = e - 150
    v = np.float64(m)
    while k > 0:   # powers of two: exact
        v *= 2.0
        k -= 1
    while k < 0:
        v *= 0.5
        k += 1
    return -v if b & _SIGN_BIT else v


@njit(cache=True, nogil=True)
def split_rows4(flat: np.ndarray, bits: np.ndarray,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """:func:`split_points` of a C-contiguous float32 (N, 4) point array given as its flat
    float32 (4N,) view ``flat`` (``a.reshape(-1)``) and that seen as uint32 ``bits``
    (``flat.view(np.uint32)``): the same four results, bit for bit, in a loop that vectorises
    (:func:`_split_rows4_loop`)."""
    n = flat.shape[0] // 4
    if bits.shape[0] != flat.shape[0]:
        raise ValueError("split rows: the bit patterns are of another array")
    xyz = np.empty(n * 3, dtype=np.float32)
    inten = np.empty(n, dtype=np.float32)
    valid = np.empty(n, dtype=np.bool_)
    key = _split_rows4_loop(flat, bits, xyz, inten, valid)
    if key == 0:
        return xyz.reshape((n, 3)), inten, valid, -np.inf
    top = np.uint32(key & _ABS_BITS) if key & _SIGN_BIT else np.uint32(~key)
    return xyz.reshape((n, 3)), inten, valid, _float_of_bits(top) + 0.0
