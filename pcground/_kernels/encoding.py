"""Range-image encoding kernels (paper Sec. III-A, eqs. 3-7) and back-projection."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_PI = math.pi
_TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True, inline="always")
def _fast_atan2(y: float, x: float) -> float:
    """atan2 to ~1e-5 rad with a degree-9 odd minimax polynomial on [0, 1]."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    a = min(ax, ay) / mx
    s = a * a
    r = ((((-0.0117212 * s + 0.05265332) * s - 0.11643287) * s + 0.19354346) * s
         - 0.33262347) * s * a + 0.99997726 * a
    if ay > ax:
        r = 1.5707963267948966 - r
    if x < 0.0:
        r = _PI - r
    if y < 0.0:
        r = -r
    return r


@njit(cache=True, nogil=True, inline="always")
def column_of(x: float, y: float, columns: int, inv_width: float) -> int:
    """Column ``floor((atan2(y, x) + pi) / (2 pi / C))`` clamped to [0, C-1].

    A fast polynomial atan2 (error < 2e-6 rad) decides the column; when it lands within 1e-5
    rad of a column edge the exact formula decides, so the result always equals the exact
    formula.
    """
    f = (_fast_atan2(y, x) + _PI) * inv_width
    c = int(f)
    frac = f - c
    margin = 1e-5 * inv_width
    if frac < margin or frac > 1.0 - margin:
        c = int(math.floor((math.atan2(y, x) + _PI) / (_TWO_PI / columns)))
    if c < 0:
        c = 0
    if c >= columns:
        c = columns - 1
    return c


@njit(cache=True, nogil=True)
def bin_points(xyz, inten, rings, valid, n_rings, columns):
    """Aggregate points into ring x column bins.

    Parameters
    ----------
    xyz : float32 (N, 3); inten : float32 (N,); rings : int32 (N,); valid : bool (N,)

    Returns
    -------
    index : int32 (N,)
        Flat bin ``r * C + c`` of each point, -1 for invalid points or rings outside
        [0, n_rings).
    sums : float64 (3, R, C)
        Sums of z, horizontal range and intensity (in point order).
    counts : int32 (R, C)
    """
    n = xyz.shape[0]
    index = np.full(n, -1, dtype=np.int32)
    sums = np.zeros((3, n_rings, columns), dtype=np.float64)
    counts = np.zeros((n_rings, columns), dtype=np.int32)
    inv_width = columns / _TWO_PI
    for i in range(n):
        if not valid[i]:
            continue
        r = rings[i]
        if r < 0 or r >= n_rings:
            continue
        x = np.float64(xyz[i, 0])
        y = np.float64(xyz[i, 1])
        z = np.float64(xyz[i, 2])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue
        c = column_of(x, y, columns, inv_width)
        index[i] = r * columns + c
        sums[0, r, c] += z
        sums[1, r, c] += math.sqrt(x * x + y * y)
        sums[2, r, c] += np.float64(inten[i])
        counts[r, c] += 1
    return index, sums, counts


@njit(cache=True, nogil=True, inline="always")
def _fill_gap(out, r, a, b, gap, columns):
    """Linear interpolation between filled bins a and b = a + gap (mod C) of ring r."""
    for j in range(1, gap):
        t = j / gap
        cc = a + j
        if cc >= columns:
            cc -= columns
        for ch in range(3):
            out[ch, r, cc] = np.float32((1.0 - t) * out[ch, r, a] + t * out[ch, r, b])


@njit(cache=True, nogil=True)
def finish_image(sums, counts, height_norm, out, valid):
    """Bin means -> normalised channels [z / H, log(d), intensity]; fills ``out`` (3, R, C)
    float32 and ``valid`` (R, C) bool, then interpolates empty bins in place.

    Interpolation: along each ring first (linear between the nearest filled bins on both
    sides, circular across the +-180 deg seam); rings with no filled bin at all are then
    interpolated across rings per column (linear between the nearest filled rings above and
    below, or copied from the only side that has one). An image with no point is all zero.
    """
    n_rings = counts.shape[0]
    columns = counts.shape[1]
    for r in range(n_rings):
        for c in range(columns):
            k = counts[r, c]
            if k > 0:
                valid[r, c] = True
                out[0, r, c] = np.float32(sums[0, r, c] / k / height_norm)
                d = np.float32(sums[1, r, c] / k)
                out[1, r, c] = math.log(d if d > np.float32(1e-6) else np.float32(1e-6))
                out[2, r, c] = np.float32(sums[2, r, c] / k)
            else:
                valid[r, c] = False
                out[0, r, c] = 0.0
                out[1, r, c] = 0.0
                out[2, r, c] = 0.0
    row_has = np.zeros(n_rings, dtype=np.bool_)
    for r in range(n_rings):
        first = -1
        for c in range(columns):
            if valid[r, c]:
                first = c
                break
        if first < 0:
            continue
        row_has[r] = True
        prev = first
        for c in range(first + 1, columns):
            if valid[r, c]:
                if c - prev > 1:
                    _fill_gap(out, r, prev, c, c - prev, columns)
                prev = c
        # the gap across the +-180 deg seam, from the last filled bin round to the first
        gap = first + columns - prev
        if gap > 1:
            _fill_gap(out, r, prev, first, gap, columns)
    any_row = False
    for r in range(n_rings):
        if row_has[r]:
            any_row = True
            break
    if not any_row:
        return
    for r in range(n_rings):
        if row_has[r]:
            continue
        up = r - 1
        while up >= 0 and not row_has[up]:
            up -= 1
        dn = r + 1
        while dn < n_rings and not row_has[dn]:
            dn += 1
        for c in range(columns):
            for ch in range(3):
                if up >= 0 and dn < n_rings:
                    t = (r - up) / (dn - up)
                    out[ch, r, c] = np.float32((1.0 - t) * out[ch, up, c] + t * out[ch, dn, c])
                elif up >= 0:
                    out[ch, r, c] = out[ch, up, c]
                else:
                    out[ch, r, c] = out[ch, dn, c]


@njit(cache=True, nogil=True)
def backproject_1(pred, index, fill):
    """Per-point value ``pred.flat[index[i]]``; ``fill`` where ``index`` is out of range."""
    n = index.shape[0]
    size = pred.shape[0]
    out = np.empty(n, dtype=np.float32)
    for i in range(n):
        k = index[i]
        if k >= 0 and k < size:
            out[i] = pred[k]
        else:
            out[i] = fill
    return out


@njit(cache=True, nogil=True)
def backproject_k(pred, index, fill):
    """Multi-channel back-projection: ``pred`` (K, R*C) -> (N, K)."""
    n = index.shape[0]
    kch = pred.shape[0]
    size = pred.shape[1]
    out = np.empty((n, kch), dtype=np.float32)
    for i in range(n):
        k = index[i]
        if k >= 0 and k < size:
            for ch in range(kch):
                out[i, ch] = pred[ch, k]
        else:
            for ch in range(kch):
                out[i, ch] = fill
    return out
