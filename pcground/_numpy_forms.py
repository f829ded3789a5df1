"""numpy forms of the first call's largest numba kernels, with the kernels' results bit for
bit: for a process whose numba cache is empty, while the kernel helper process compiles.

A process whose numba cache is empty compiles every kernel of its first call (8-12 s for the
default CNN on the 2-core EPYC, docs/speed.md), sharing the work out with the kernel helper
process (:mod:`pcground._kernels.prewarm`). For the kernels here the caller does not wait for a
compile at all: while the helper runs and the kernel is neither compiled nor cached
(:func:`pcground._kernels.aot.helper_compiles`), it computes the kernel's results in numpy,
and the helper compiles the kernel after the first call's other kernels
(:data:`pcground._kernels.prewarm.DEFERRED`). A few milliseconds more per frame on those
frames, against seconds of compiling:

* :func:`plane_below`: the detection's ground-plane fit (:func:`pcground._kernels.mount.
  plane_below` and its callees, 2.3 s of compiling);
* :func:`split_rows4`: the input boundary's pass over a C-contiguous (N, 4) array
  (:func:`pcground._kernels.cloud.split_rows4`, 1.0 s with numba's ``np.empty``;
  :func:`split_points` for any strides, as :func:`pcground._kernels.cloud.split_points`);
* :func:`ring_medians_spread`: the ring structure's medians
  (:func:`pcground._kernels.mount.ring_medians_spread`, 0.7-1.1 s);
* :func:`wrap_rings`: the ring recovery's pass (:func:`pcground._kernels.rings.wrap_rings`,
  0.4-0.7 s);
* :func:`near_sample`: the detection's near points (:func:`pcground._kernels.mount.
  near_sample`, 0.2-0.4 s);
* :func:`azimuth_positions`, :func:`bin_points`, :func:`finish_image`: the encoding
  (:mod:`pcground._kernels.encoding`, 0.4-0.8, 0.7-1.1 and 0.6-0.8 s); the range channel's
  log by a small kernel of its own (:func:`pcground._kernels.encoding.range_logs`, 0.15 s);
* :func:`assign_cells`, :func:`steep_bins`: the refinement's cells and the vertical-surface
  veto (:mod:`pcground._kernels.refine`, 0.4-0.5 and 0.7-1.0 s).

Every step does the kernel's arithmetic in the kernel's order and precision: the plane fit's
cells from float32 coordinates (the azimuth by the encoding's float32 polynomial,
:func:`atan2_f32`), the lowest points by (height, index), the hypotheses' normals and scores
element for element, the moments as sequential sums (``np.add.accumulate`` from 0.0, not
numpy's pairwise ``sum``) and the eigenvector by the kernel's own scalar code run as Python
(its ``py_func``: IEEE double arithmetic and the C library's ``acos`` / ``cos``, as the
compiled code calls them); the medians are order statistics (``np.median``'s, which the
kernels' selection reproduces). The encoding's bins are decided as the kernel decides them
(points within the edge margin of a column by ``math.atan2``, the C library's as the
kernel's call), its sums are ``np.bincount``'s (weights added one by one in point order, in
float64, from 0.0: the kernel's running sums) and its interpolations the kernel's float64
weights. ``tests/test_numpy_forms.py`` checks the results against the kernels', bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["atan2_f32", "plane_below", "split_points", "split_rows4", "ring_medians_spread",
           "near_sample", "wrap_rings", "azimuth_positions", "bin_points", "finish_image",
           "assign_cells", "steep_bins", "SCALAR_LIBM"]

#: Forms exact only where numba calls the C library's scalar functions: with numba's SVML
#: (``icc_rt`` installed) a kernel's loop may take vectorised ones that round otherwise, so
#: :func:`pcground._kernels.kernel_or_form` hands out the kernel there.
SCALAR_LIBM = frozenset({"finish_image"})


def atan2_f32(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """:func:`pcground._kernels.encoding._atan2_f32` of float32 arrays: the same float32
    operations in the same order (the same values, bit for bit)."""
    from ._kernels.encoding import _PI, ATAN_POLY

    f = np.float32
    ax = np.abs(x)
    ay = np.abs(y)
    lo = np.where(ay < ax, ay, ax)
    hi = np.where(ay > ax, ay, ax)
    tiny = f(1e-30)
    a = lo / np.where(tiny > hi, tiny, hi)
    s = a * a
    c = ATAN_POLY
    r = (((((f(c[0]) * s + f(c[1])) * s + f(c[2])) * s + f(c[3])) * s + f(c[4])) * s * a
         + f(c[5]) * a)
    r = np.where(ay > ax, f(0.5 * _PI) - r, r)
    r = np.where(x < 0, f(_PI) - r, r)
    return np.where(y < 0, -r, r)


def _lowest_two(p: np.ndarray, r_min: float, r_cell: float, n_rad: int, n_sec: int,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pcground._kernels.mount.lowest_two`: per polar cell the index of the lowest and
    second-lowest point (by height, then index: the kernel's scan keeps the earlier of equal
    heights) and the count."""
    n_cells = n_rad * n_sec
    x = p[:, 0].astype(np.float32)
    y = p[:, 1].astype(np.float32)
    ri = ((np.sqrt(x * x + y * y).astype(np.float64) - r_min) / r_cell).astype(np.int64)
    si = ((atan2_f32(y, x).astype(np.float64) + math.pi) / (2.0 * math.pi)
          * n_sec).astype(np.int64)
    si = np.where(si >= n_sec, n_sec - 1, si)
    si = np.where(si < 0, 0, si)
    idx = np.flatnonzero((ri >= 0) & (ri < n_rad))
    cell = ri[idx] * n_sec + si[idx]
    count = np.bincount(cell, minlength=n_cells).astype(np.int64)
    low1 = np.full(n_cells, -1, dtype=np.int64)
    low2 = np.full(n_cells, -1, dtype=np.int64)
    if idx.size:
        order = np.lexsort((idx, p[idx, 2], cell))
        c_sorted, i_sorted = cell[order], idx[order]
        first = np.flatnonzero(np.r_[True, c_sorted[1:] != c_sorted[:-1]])
        low1[c_sorted[first]] = i_sorted[first]
        nxt = first + 1
        has = nxt < c_sorted.size
        has[has] = c_sorted[nxt[has]] == c_sorted[first[has]]
        low2[c_sorted[first[has]]] = i_sorted[nxt[has]]
    return low1, low2, count


def _scores(q: np.ndarray, nrm: np.ndarray, off: np.ndarray, tol: float) -> np.ndarray:
    """:func:`pcground._kernels.mount._plane_score` of the points ``q`` for every plane
    (rows of ``nrm`` (K, 3), ``off`` (K,)): int64 (K,)."""
    dd = (q[:, 0][None, :] * nrm[:, 0][:, None] + q[:, 1][None, :] * nrm[:, 1][:, None]
          + q[:, 2][None, :] * nrm[:, 2][:, None] - off[:, None])
    return ((np.abs(dd) < tol).sum(1) - 2 * (dd < -0.5).sum(1)).astype(np.int64)


def _ransac_plane(seeds: np.ndarray, tri: np.ndarray, p: np.ndarray, cos_max: float,
                  n_top: int) -> tuple[np.ndarray, float, int]:
    """:func:`pcground._kernels.mount.ransac_plane`."""
    i, j, m = tri[:, 0], tri[:, 1], tri[:, 2]
    u0 = seeds[j, 0] - seeds[i, 0]
    u1 = seeds[j, 1] - seeds[i, 1]
    u2 = seeds[j, 2] - seeds[i, 2]
    w0 = seeds[m, 0] - seeds[i, 0]
    w1 = seeds[m, 1] - seeds[i, 1]
    w2 = seeds[m, 2] - seeds[i, 2]
    nx = u1 * w2 - u2 * w1
    ny = u2 * w0 - u0 * w2
    nz = u0 * w1 - u1 * w0
    length = np.sqrt(nx * nx + ny * ny + nz * nz)
    keep = length > 1e-9
    length = np.where(keep, np.where(nz < 0, -length, length), 1.0)
    nx = nx / length
    ny = ny / length
    nz = nz / length
    keep &= ~(nz < cos_max)
    kept = np.flatnonzero(keep)
    if kept.size == 0:
        return np.zeros(3), 0.0, 0
    nrm = np.stack([nx[kept], ny[kept], nz[kept]], axis=1)
    off = nrm[:, 0] * seeds[i[kept], 0] + nrm[:, 1] * seeds[i[kept], 1] \
        + nrm[:, 2] * seeds[i[kept], 2]
    score = _scores(seeds, nrm, off, 0.15)
    # the kernel takes the n_top best by the seeds one by one, the first of equal scores
    # first: a stable sort by descending score
    top = np.argsort(-score, kind="stable")[:min(kept.size, n_top)]
    full = _scores(p, nrm[top], off[top], 0.1)
    best = top[int(np.argmax(full))]   # the first of the best (the kernel keeps the earlier)
    return nrm[best].copy(), float(off[best]), int(kept.size)


def _seq_sum(v: np.ndarray) -> float:
    """``v``'s sum added up in order from 0.0, as the kernel's loop does."""
    return float(np.add.accumulate(np.r_[0.0, v])[-1])


def _plane_moments(p: np.ndarray, normal: np.ndarray, c: float, tol: float,
                   ) -> tuple[int, np.ndarray, np.ndarray]:
    """:func:`pcground._kernels.mount.plane_moments`."""
    dd = p[:, 0] * normal[0] + p[:, 1] * normal[1] + p[:, 2] * normal[2] - c
    q = p[np.abs(dd) < tol]
    n = q.shape[0]
    mean = np.zeros(3)
    scatter = np.zeros((3, 3))
    if n == 0:
        return 0, mean, scatter
    for a in range(3):
        mean[a] = _seq_sum(q[:, a]) / n
    e = q - mean
    for a, b in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        scatter[a, b] = scatter[b, a] = _seq_sum(e[:, a] * e[:, b])
    return n, mean, scatter


def plane_below(p: np.ndarray, r_min: float, r_cell: float, n_rad: int, n_sec: int,
                tri_all: np.ndarray, cos_max: float, n_top: int,
                ) -> tuple[int, np.ndarray, float, int]:
    """:func:`pcground._kernels.mount.plane_below` (the same arguments and results, the
    same values bit for bit)."""
    from ._kernels.mount import _smallest_eigvec

    eigvec = _smallest_eigvec.py_func
    low1, low2, count = _lowest_two(p, r_min, r_cell, n_rad, n_sec)
    second = int(np.count_nonzero((count >= 3) & (low2 >= 0))) >= 6
    if second:
        pick = np.where(count >= 3, low2, -1)
    else:
        pick = low1
    pick = pick[pick >= 0]
    m = pick.size
    if m < 3:
        return 1, np.zeros(3), 0.0, 0
    if m >= tri_all.shape[0]:
        return 3, np.zeros(3), 0.0, 0
    seeds = np.ascontiguousarray(p[pick])
    normal, off, kept = _ransac_plane(seeds, tri_all[m], p, cos_max, n_top)
    if kept == 0:
        return 2, np.zeros(3), 0.0, 0
    inl = 0
    for tol in (0.2, 0.1):
        cnt, mean, scatter = _plane_moments(p, normal, off, tol)
        if cnt < 10:
            break
        cand = np.asarray(eigvec(scatter), dtype=np.float64)
        if not cand[2] > 0.0:
            cand = -cand
        if cand[2] < cos_max:
            break
        normal = cand
        off = float(mean[0] * cand[0] + mean[1] * cand[1] + mean[2] * cand[2])
        inl = cnt
    return 0, normal, off, inl


def split_points(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """:func:`pcground._kernels.cloud.split_points` of a float32 (N, K >= 4) array: the
    C-contiguous x, y, z copy, the intensity copy, the valid rows and the largest finite
    intensity (-inf where none; +0.0 where it is zero, as the kernel's)."""
    xyz = a[:, :3].copy(order="C")
    inten = np.array(a[:, 3], dtype=np.float32, copy=True, order="C")
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    valid = (np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & np.isfinite(inten)
             & ((x != 0) | (y != 0) | (z != 0)))
    below_inf = inten[inten < np.float32(np.inf)]   # NaN compares False: left out too
    if below_inf.size == 0:
        return xyz, inten, valid, float("-inf")
    # + 0.0: a largest value of zero is +0.0, as the kernels give it
    return xyz, inten, valid, float(np.float64(below_inf.max())) + 0.0


def split_rows4(flat: np.ndarray, bits: np.ndarray,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """:func:`pcground._kernels.cloud.split_rows4` of the flat float32 (4N,) view of a
    C-contiguous (N, 4) point array (and its uint32 view ``bits``, which the kernel reads):
    :func:`split_points` of the array."""
    if bits.shape[0] != flat.shape[0]:
        raise ValueError("split rows: the bit patterns are of another array")
    return split_points(flat.reshape(-1, 4))


def _median(v: np.ndarray) -> float:
    """``np.median`` of float64 values (NaN for none), as the kernels' ``_median_of``."""
    if v.size == 0:
        return float("nan")
    return float(np.median(v))


def ring_medians_spread(el: np.ndarray, r: np.ndarray, n: int, min_count: int,
                        ref: np.ndarray) -> tuple[np.ndarray, float, int, float]:
    """:func:`pcground._kernels.mount.ring_medians_spread`: the median elevation of every
    ring, the spread, and against ``ref`` the rings finite in both and the median |move|."""
    inside = (r >= 0) & (r < n)
    use = inside & np.isfinite(el)
    rr, ee = r[use], el[use]
    cnt = np.bincount(rr, minlength=n) if rr.size else np.zeros(n, dtype=np.int64)
    med = np.full(n, np.nan)
    if rr.size:
        order = np.lexsort((ee, rr))
        ee, rr = ee[order], rr[order]
        start = np.r_[0, np.cumsum(cnt)]
        for q in np.flatnonzero(cnt >= min_count):
            g = ee[start[q]:start[q + 1]]
            k = g.size // 2
            if g.size:
                med[q] = g[k] if g.size % 2 else 0.5 * (g[k - 1] + g[k])
    if ref.shape[0] != 0 and ref.shape[0] != n:
        raise ValueError("ring medians: the remembered medians are not one per ring")
    both = np.isfinite(med[:ref.shape[0]]) & np.isfinite(ref)
    n_both = int(np.count_nonzero(both))
    diff = _median(np.abs(med[:ref.shape[0]][both] - ref[both]))
    dev = np.abs(el[inside] - med[r[inside]])
    dev = dev[np.isfinite(dev)]
    if dev.size == 0:
        return med, float("inf"), n_both, diff
    return med, _median(dev), n_both, diff


def near_sample(xyz: np.ndarray, valid: np.ndarray, step: int, r_min: float, r_max: float,
                ) -> np.ndarray:
    """:func:`pcground._kernels.mount.near_sample`: int64 indices of every ``step``-th point
    that is valid with horizontal range (float32, as the kernel's) in [r_min, r_max]."""
    idx = np.arange(0, xyz.shape[0], step if step > 1 else 1, dtype=np.int64)
    idx = idx[valid[idx]]
    x = xyz[idx, 0].astype(np.float32)
    y = xyz[idx, 1].astype(np.float32)
    d = np.sqrt(x * x + y * y).astype(np.float64)   # compared in float64, as the kernel's
    return idx[(d >= r_min) & (d <= r_max)]


def wrap_rings(xyz: np.ndarray, valid: np.ndarray, ref_cos: float, ref_sin: float,
               table: np.ndarray, n_beams: int,
               ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """:func:`pcground._kernels.rings.wrap_rings`: the wrap count of every point, its id
    mapped through ``table`` (empty: none), the points mapped to -1 and every ring's point
    count. A wrap is the kernel's: from one valid point of non-zero rotated x, y to the next,
    the diamond angle falling by more than 2, with the kernel's expressions (evaluated, as
    there, only where y turns from negative to not negative)."""
    n = xyz.shape[0]
    m = table.shape[0]
    k = np.flatnonzero(valid)
    x0 = xyz[k, 0].astype(np.float64)
    y0 = xyz[k, 1].astype(np.float64)
    x = x0 * ref_cos + y0 * ref_sin
    y = y0 * ref_cos - x0 * ref_sin
    s = np.abs(x) + np.abs(y)
    keep = s > 0.0
    if not keep.all():
        k, x, y, s = k[keep], x[keep], y[keep], s[keep]
    neg = y < 0.0
    c = np.flatnonzero(neg[:-1] & ~neg[1:])   # from y < 0 to y >= 0: the only wraps
    fall = (3.0 + x[c] / s[c]) - (1.0 - x[c + 1] / s[c + 1]) > 2.0
    starts = k[c[fall] + 1]                   # the first point of every ring after the 0th
    counts = np.diff(np.r_[0, starts, n]).astype(np.int64)
    if n == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32), 0, np.zeros(0, np.int64)
    out = np.repeat(np.arange(counts.size, dtype=np.int32), counts)
    if not m:
        return out, np.zeros(0, dtype=np.int32), 0, counts
    ids = np.arange(counts.size)
    t = np.full(counts.size, -1, dtype=np.int64)
    inside = ids < m
    t[inside] = table[ids[inside]]
    t = np.where((t >= 0) & (t < n_beams), t, -1).astype(np.int32)
    return out, np.repeat(t, counts), int(counts[t < 0].sum()), counts


def azimuth_positions(xyz: np.ndarray, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pcground._kernels.encoding.azimuth_positions`: every point's fractional column
    ``(atan2_f32(y, x) + pi) * C / (2 pi)`` in float32 (:func:`atan2_f32`) and its
    horizontal range in float64."""
    from ._kernels.encoding import _PI, _TWO_PI

    xs = np.ascontiguousarray(xyz[:, 0], dtype=np.float32)
    ys = np.ascontiguousarray(xyz[:, 1], dtype=np.float32)
    pos = (atan2_f32(ys, xs) + np.float32(_PI)) * np.float32(columns / _TWO_PI)
    x64 = xs.astype(np.float64)
    y64 = ys.astype(np.float64)
    return pos, np.sqrt(x64 * x64 + y64 * y64)


def bin_points(xyz: np.ndarray, inten: np.ndarray, rings: np.ndarray, valid: np.ndarray,
               n_rings: int, columns: int, pos: np.ndarray, rng: np.ndarray,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pcground._kernels.encoding.bin_points`: every point's flat bin (a point within
    the edge margin of a column decided by ``math.atan2``, the C library's, as the kernel's
    call), and every bin's sums of z, range and intensity in point order (``np.bincount``
    adds its weights one by one, in float64, from 0.0: the kernel's running sums) and its
    point count."""
    from ._kernels.encoding import _PI, _TWO_PI

    n = xyz.shape[0]
    nb = n_rings * columns
    if pos.shape[0] != n or rng.shape[0] != n:
        raise ValueError("bin points: azimuth positions of another number of points")
    f = pos.astype(np.float64)
    with np.errstate(invalid="ignore"):   # NaN positions: invalid points, -1 below
        c = f.astype(np.int64)
    frac = f - c
    c = np.maximum(np.minimum(c, columns - 1), 0)
    r = rings.astype(np.int64)
    ok = (valid & (r >= 0) & (r < n_rings) & np.isfinite(rng)
          & np.isfinite(xyz[:, 2]))
    margin = 1e-5 * columns / _TWO_PI
    edge = (frac < margin) | (frac > 1.0 - margin)
    index = np.where(ok & ~edge, r * columns + c, np.where(ok, -2, -1)).astype(np.int32)
    width = _TWO_PI / columns
    for i in np.flatnonzero(index == -2):
        ce = math.floor((math.atan2(float(xyz[i, 1]), float(xyz[i, 0])) + _PI) / width)
        ce = columns - 1 if columns - 1 < ce else ce
        index[i] = r[i] * columns + (ce if ce > 0 else 0)
    use = index >= 0
    b = index[use]
    sums = np.empty((nb, 3), dtype=np.float64)
    sums[:, 0] = np.bincount(b, weights=xyz[use, 2].astype(np.float64), minlength=nb)
    sums[:, 1] = np.bincount(b, weights=rng[use], minlength=nb)
    sums[:, 2] = np.bincount(b, weights=inten[use].astype(np.float64), minlength=nb)
    counts = np.bincount(b, minlength=nb).astype(np.int32)
    return index, sums, counts


def _interpolate(lo: np.ndarray, hi: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """``float32((1 - t) * lo + t * hi)`` in float64 (the kernels' interpolation)."""
    return ((1.0 - t) * lo.astype(np.float64) + t * hi.astype(np.float64)).astype(np.float32)


def finish_image(sums: np.ndarray, counts: np.ndarray, height_norm: float, out: np.ndarray,
                 valid: np.ndarray) -> None:
    """:func:`pcground._kernels.encoding.finish_image`, in place: the bins' means, the range
    channel's log by the kernel's own float32 ``log`` (:func:`pcground._kernels.encoding.
    range_logs`, a small kernel: numpy's float32 and float64 logs round differently from the
    C library's in some values), then the empty bins interpolated along the rings (circular),
    and rings without a filled bin across the rings, with the kernel's float64 weights."""
    from ._kernels.encoding import range_logs  # numba's JIT: not in the compiled-ahead set

    n_rings, columns = out.shape[1], out.shape[2]
    k = counts.reshape(n_rings, columns)
    has = k > 0
    valid[...] = has
    out[...] = 0.0
    kf = k[has].astype(np.float64)
    s = sums.reshape(n_rings, columns, 3)[has]
    out[0][has] = (s[:, 0] / kf / height_norm).astype(np.float32)
    out[1][has] = range_logs((s[:, 1] / kf).astype(np.float32))
    out[2][has] = (s[:, 2] / kf).astype(np.float32)
    row_has = has.any(axis=1)
    for r in np.flatnonzero(row_has & ~has.all(axis=1)):
        filled = np.flatnonzero(has[r])
        empty = np.flatnonzero(~has[r])
        # the filled bins before and after every empty one, round the seam
        at = np.searchsorted(filled, empty)
        prev = filled[at - 1]                      # at == 0: the last one (index -1)
        nxt = filled[at % filled.size]             # past the last: the first
        gap = (nxt - prev) % columns
        gap[gap == 0] = columns                    # one filled bin: round the whole ring
        t = ((empty - prev) % columns) / gap
        for ch in range(3):
            out[ch, r, empty] = _interpolate(out[ch, r, prev], out[ch, r, nxt], t)
    if not row_has.any() or row_has.all():
        return
    rows = np.flatnonzero(row_has)
    for r in np.flatnonzero(~row_has):
        at = np.searchsorted(rows, r)
        up = rows[at - 1] if at > 0 else -1
        dn = rows[at] if at < rows.size else n_rings
        for ch in range(3):
            if up >= 0 and dn < n_rings:
                out[ch, r] = _interpolate(out[ch, up], out[ch, dn], (r - up) / (dn - up))
            elif up >= 0:
                out[ch, r] = out[ch, up]
            else:
                out[ch, r] = out[ch, dn]


def assign_cells(xyz: np.ndarray, r_edges: np.ndarray, n_sectors: int,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pcground._kernels.refine.assign_cells`: every point's cell (radial bin by the
    squared range against the signed squared edges, sector by the kernel's diamond angle, in
    float64 with the kernel's divisions) and the cells' start offsets."""
    r2 = r_edges * np.abs(r_edges)
    n_r = r2.shape[0] - 1
    n_cells = n_r * n_sectors
    x = xyz[:, 0].astype(np.float64)
    y = xyz[:, 1].astype(np.float64)
    d2 = x * x + y * y
    inside = (d2 >= r2[0]) & (d2 < r2[n_r])    # NaN: outside
    k = np.searchsorted(r2[1:], d2, side="right")   # the kernel's walk up the edges
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(y >= 0.0,
                     np.where(x >= 0.0, y / (x + y), 1.0 - x / (y - x)),
                     np.where(x < 0.0, 2.0 - y / (-x - y), 3.0 + x / (x - y)))
        s = (a * (n_sectors / 4.0)).astype(np.int64)
    s = np.where(s >= n_sectors, n_sectors - 1, s)
    s = np.where(d2 == 0.0, 0, s)
    cell = np.where(inside, k * n_sectors + s, -1).astype(np.int32)
    start = np.zeros(n_cells + 1, dtype=np.int64)
    start[1:] = np.cumsum(np.bincount(cell[cell >= 0], minlength=n_cells))
    return cell, start


def steep_bins(data: np.ndarray, dist: np.ndarray, valid: np.ndarray, height_norm: float,
               tan_angle: float, step: float, reach: int, p: np.ndarray) -> np.ndarray:
    """:func:`pcground._kernels.refine.steep_bins`: the steep bins (bool (R, C)), ``p`` set
    to 0 there in place. The kernel's two passes row by row over every column at once (the
    nearest measured bin above, then below, each within ``reach`` rows), its slope tests on
    the candidates, all in float64 as there."""
    n_rows, cols = valid.shape
    with_p = p.shape[0] != 0 or p.shape[1] != 0
    if with_p and (p.shape[0] != n_rows or p.shape[1] != cols):
        raise ValueError("steep veto: the probabilities' shape differs from the image's")
    if dist.shape[0] != n_rows or dist.shape[1] != cols:
        raise ValueError("steep bins: the ranges' shape differs from the image's")
    z = data[0].astype(np.float64) * height_norm
    out = np.zeros((n_rows, cols), dtype=np.bool_)
    cand = np.zeros((n_rows, cols), dtype=np.bool_)
    up = np.zeros((n_rows, cols), dtype=np.int64)   # the row of the measured bin above
    dn = np.zeros((n_rows, cols), dtype=np.int64)
    last = np.full(cols, -(reach + 1.0))
    last_z = np.zeros(cols)
    for r in range(n_rows):
        v = valid[r]
        cand[r] = v & (r - last <= reach) & (last_z - z[r] > step)
        up[r] = last.astype(np.int64)
        last = np.where(v, float(r), last)
        last_z = np.where(v, z[r], last_z)
    last = np.full(cols, n_rows + reach + 1.0)
    for r in range(n_rows - 1, -1, -1):   # last_z goes on from the first pass, as there
        v = valid[r]
        cand[r] = cand[r] & (last - r <= reach) & (z[r] - last_z > step)
        dn[r] = last.astype(np.int64)
        last = np.where(v, float(r), last)
        last_z = np.where(v, z[r], last_z)
    rr, cc = np.nonzero(cand)
    if rr.size:
        u, w = up[rr, cc], dn[rr, cc]
        zc, d = z[rr, cc], dist[rr, cc]
        rise = z[u, cc] - zc
        fall = zc - z[w, cc]
        steep = (rise > tan_angle * (dist[u, cc] - d)) & (fall > tan_angle * (d - dist[w, cc]))
        out[rr[steep], cc[steep]] = True
        if with_p:
            p[rr[steep], cc[steep]] = 0.0
    return out
