"""Range-image encoding kernels (paper Sec. III-A, eqs. 3-7) and back-projection."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_PI = math.pi
_TWO_PI = 2.0 * math.pi
#: :func:`_atan2_f32`'s odd polynomial for atan on [0, 1]: ``((((c0 s + c1) s + c2) s + c3) s
#: + c4) s a + c5 a`` with ``s = a * a``, evaluated in float32 in that order
#: (:func:`pcground._numpy_forms.atan2_f32` evaluates it the same way).
ATAN_POLY = (-0.0117212, 0.05265332, -0.11643287, 0.19354346, -0.33262347, 0.99997726)


@njit(cache=True, nogil=True)
def _atan2_f32(y, x):
    """``atan2(y, x)`` of float32 values in float32, branch-free: a degree-11 odd minimax
    polynomial for atan on [0, 1] (error < 3e-6 rad, measured), so that loops over it
    vectorise. Callers decide values near a bin edge with ``math.atan2``."""
    ax = abs(x)
    ay = abs(y)
    # min / max written out (as numba's builtins compute them: the second value where it
    # compares below / above the first): the builtins are implementations that every
    # process compiles on first use
    lo = ay if ay < ax else ax
    hi = ay if ay > ax else ax
    tiny = np.float32(1e-30)
    a = lo / (tiny if tiny > hi else hi)
    s = a * a
    c = ATAN_POLY
    r = (((((np.float32(c[0]) * s + np.float32(c[1])) * s + np.float32(c[2])) * s
           + np.float32(c[3])) * s + np.float32(c[4])) * s * a + np.float32(c[5]) * a)
    r = np.float32(0.5 * _PI) - r if ay > ax else r
    r = np.float32(_PI) - r if x < 0 else r
    return -r if y < 0 else r


@njit(cache=True, nogil=True)
def _azimuth_positions(xyz, columns, pos, rng):
    """Fractional column ``(atan2(y, x) + pi) * C / (2 pi)`` (float32) and horizontal range
    (float64) of every point.

    x and y are first copied into contiguous buffers so that the branch-free loops vectorise
    (:func:`_atan2_f32`); the caller decides columns near an edge with the exact formula.
    """
    n = xyz.shape[0]
    xs = np.empty(n, dtype=np.float32)
    ys = np.empty(n, dtype=np.float32)
    for i in range(n):
        xs[i] = xyz[i, 0]
        ys[i] = xyz[i, 1]
    inv_w = np.float32(columns / _TWO_PI)
    pi = np.float32(_PI)
    for i in range(n):
        pos[i] = (_atan2_f32(ys[i], xs[i]) + pi) * inv_w
    for i in range(n):
        x64 = np.float64(xs[i])
        y64 = np.float64(ys[i])
        rng[i] = math.sqrt(x64 * x64 + y64 * y64)


@njit(cache=True, nogil=True)
def _bin_index(xyz, rings, valid, n_rings, columns, pos, rng, index):
    """The flat bin ``r * C + c`` of every point from its fractional column ``pos`` (of
    :func:`_azimuth_positions`) into ``index``: -1 for invalid points, rings outside
    [0, n_rings) and non-finite values, -2 for points within the edge margin of a column (the
    caller decides those with ``math.atan2``). Branch-free, so that the loop vectorises."""
    n = xyz.shape[0]
    margin = 1e-5 * columns / _TWO_PI
    top = columns - 1
    for i in range(n):
        r = rings[i]
        f = np.float64(pos[i])
        c = np.int64(f)
        frac = f - c
        c = top if top < c else c
        c = c if c > 0 else 0
        ok = (valid[i] and r >= 0 and r < n_rings and math.isfinite(rng[i])
              and math.isfinite(xyz[i, 2]))
        edge = frac < margin or frac > 1.0 - margin
        index[i] = (r * columns + c) if (ok and not edge) else (-2 if ok else -1)


@njit(cache=True, nogil=True)
def azimuth_positions(xyz, columns):
    """Every point's fractional column (float32 (N,)) and horizontal range (float64 (N,),
    metres) for ``columns`` azimuth bins: what :func:`bin_points` takes. It depends on the
    points alone, so a caller may compute it beside other work
    (:func:`pcground.runtime.queue_beside`)."""
    n = xyz.shape[0]
    pos = np.empty(n, dtype=np.float32)
    rng = np.empty(n, dtype=np.float64)
    _azimuth_positions(xyz, columns, pos, rng)
    return pos, rng


@njit(cache=True, nogil=True)
def bin_points(xyz, inten, rings, valid, n_rings, columns, pos, rng):
    """Aggregate points into ring x column bins.

    Parameters
    ----------
    xyz : float32 (N, 3); inten : float32 (N,); rings : int32 (N,); valid : bool (N,)
    pos : float32 (N,); rng : float64 (N,)
        :func:`azimuth_positions` of ``xyz`` for ``columns``.

    Returns
    -------
    index : int32 (N,)
        Flat bin ``r * C + c`` of each point, -1 for invalid points or rings outside
        [0, n_rings). ``c = floor((atan2(y, x) + pi) / (2 pi / C))`` clamped to [0, C-1],
        exactly: a point within 1e-5 rad of a column edge is decided by ``math.atan2``.
    sums : float64 (R * C, 3)
        Sums of z, horizontal range and intensity per flat bin, accumulated in point order.
    counts : int32 (R * C,)
    """
    n = xyz.shape[0]
    nb = n_rings * columns
    index = np.empty(n, dtype=np.int32)
    sums = np.empty(nb * 3, dtype=np.float64).reshape((nb, 3))
    sums[:] = 0.0
    counts = np.empty(nb, dtype=np.int32)
    counts[:] = 0
    if pos.shape[0] != n or rng.shape[0] != n:
        raise ValueError("bin points: azimuth positions of another number of points")
    # every point's bin in a branch-free pass of its own (the decisions that made one loop
    # over the points branch at every point), then the sums
    _bin_index(xyz, rings, valid, n_rings, columns, pos, rng, index)
    width = _TWO_PI / columns
    # Scan-ordered clouds send runs of consecutive points into one bin: keep the running sums
    # of the current bin in registers and store them when the bin changes. A bin met again
    # resumes from its stored sums, so every bin is summed in point order.
    cur = -1
    acc_z = 0.0
    acc_d = 0.0
    acc_i = 0.0
    acc_n = 0
    for i in range(n):
        b = index[i]
        if b == -1:
            continue
        if b < 0:  # near a column edge: decided exactly
            c = np.int64(math.floor((math.atan2(np.float64(xyz[i, 1]), np.float64(xyz[i, 0]))
                                     + _PI) / width))
            c = columns - 1 if columns - 1 < c else c
            b = rings[i] * columns + (c if c > 0 else 0)
            index[i] = b
        if b != cur:
            if cur >= 0:
                sums[cur, 0] = acc_z
                sums[cur, 1] = acc_d
                sums[cur, 2] = acc_i
                counts[cur] = acc_n
            cur = b
            acc_z = sums[b, 0]
            acc_d = sums[b, 1]
            acc_i = sums[b, 2]
            acc_n = counts[b]
        acc_z += np.float64(xyz[i, 2])
        acc_d += rng[i]
        acc_i += np.float64(inten[i])
        acc_n += 1
    if cur >= 0:
        sums[cur, 0] = acc_z
        sums[cur, 1] = acc_d
        sums[cur, 2] = acc_i
        counts[cur] = acc_n
    return index, sums, counts


@njit(cache=True, nogil=True)
def fill_columns(data, valid):
    """Re-fill the empty bins of ``data`` (K, R, C) float32 per column, across rings only:
    linear between the nearest valid bins above and below in the same column; bins above the
    first or below the last valid one (and columns with none) become 0. The authors' fill
    (their ``GroundDetectionDataGenerator``). ``valid`` is (R, C) bool; in place.
    """
    n_ch = data.shape[0]
    n_rings = data.shape[1]
    columns = data.shape[2]
    for c in range(columns):
        prev = -1
        for r in range(n_rings + 1):
            if r < n_rings and not valid[r, c]:
                continue
            lo = prev + 1
            hi = r  # rows lo .. hi-1 are empty
            for rr in range(lo, hi):
                for ch in range(n_ch):
                    if prev >= 0 and r < n_rings:
                        t = (rr - prev) / (r - prev)
                        data[ch, rr, c] = np.float32((1.0 - t) * data[ch, prev, c]
                                                     + t * data[ch, r, c])
                    else:
                        data[ch, rr, c] = np.float32(0.0)
            prev = r


@njit(cache=True, nogil=True)
def _fill_gap(out, r, a, b, gap, columns):
    """Linear interpolation between filled bins a and b = a + gap (mod C) of ring r.

    A function of its own, not inlined by numba: ``inline="always"`` made :func:`finish_image`
    slower to compile (1.0-1.1 against 0.7-0.8 s) and no faster to run (the same 120-190 us on
    KITTI frames; 190-210 against 120-130 us on a 64 x 360 image with 30 % of its bins empty).
    LLVM still inlines it where that pays."""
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
    float32 and ``valid`` (R, C) bool, then interpolates empty bins in place. ``sums``
    (R*C, 3) and ``counts`` (R*C,) come from :func:`bin_points`.

    Interpolation: along each ring first (linear between the nearest filled bins on both
    sides, circular across the +-180 deg seam); rings with no filled bin at all are then
    interpolated across rings per column (linear between the nearest filled rings above and
    below, or copied from the only side that has one). An image with no point is all zero.
    """
    n_rings = out.shape[1]
    columns = out.shape[2]
    for r in range(n_rings):
        for c in range(columns):
            b = r * columns + c
            k = counts[b]
            if k > 0:
                valid[r, c] = True
                out[0, r, c] = np.float32(sums[b, 0] / k / height_norm)
                d = np.float32(sums[b, 1] / k)
                out[1, r, c] = math.log(d if d > np.float32(1e-6) else np.float32(1e-6))
                out[2, r, c] = np.float32(sums[b, 2] / k)
            else:
                valid[r, c] = False
                out[0, r, c] = 0.0
                out[1, r, c] = 0.0
                out[2, r, c] = 0.0
    row_has = np.empty(n_rings, dtype=np.bool_)
    row_has[:] = False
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
def range_logs(d):
    """``log(max(d, 1e-6))`` of float32 bin ranges ``d`` (metres) in float32, as
    :func:`finish_image` computes its range channel: for the numpy form of that kernel
    (:func:`pcground._numpy_forms.finish_image`), whose numpy logs round differently from
    the C library's in some values. A small kernel: 0.15 s to compile, against 0.6-0.7 s for
    :func:`finish_image`."""
    out = np.empty(d.shape[0], dtype=np.float32)
    for i in range(d.shape[0]):
        v = d[i]
        out[i] = math.log(v if v > np.float32(1e-6) else np.float32(1e-6))
    return out


@njit(cache=True, nogil=True)
def bin_z_range(xyz, index, n_bins):
    """Height span (max z - min z, metres) of the points of every flat bin, float32
    (n_bins,); 0 for bins without a point. ``index``: :func:`bin_points`' flat bin of every
    point (-1: none)."""
    lo = np.empty(n_bins, dtype=np.float32)
    lo[:] = np.inf
    hi = np.empty(n_bins, dtype=np.float32)
    hi[:] = -np.inf
    for i in range(index.shape[0]):
        b = index[i]
        if b < 0 or b >= n_bins:
            continue
        z = xyz[i, 2]
        if z < lo[b]:
            lo[b] = z
        if z > hi[b]:
            hi[b] = z
    out = np.empty(n_bins, dtype=np.float32)
    out[:] = 0.0
    for b in range(n_bins):
        if hi[b] >= lo[b]:
            out[b] = hi[b] - lo[b]
    return out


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
    out = np.empty(n * kch, dtype=np.float32).reshape((n, kch))
    for i in range(n):
        k = index[i]
        if k >= 0 and k < size:
            for ch in range(kch):
                out[i, ch] = pred[ch, k]
        else:
            for ch in range(kch):
                out[i, ch] = fill
    return out
