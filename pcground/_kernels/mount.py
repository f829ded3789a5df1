"""Kernels of sensor / mounting detection (:mod:`pcground.autodetect`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .cloud import row_valid
from .encoding import _atan2_f32


@njit(cache=True, nogil=True)
def near_sample(xyz: np.ndarray, valid: np.ndarray, step: int, r_min: float, r_max: float,
                ) -> np.ndarray:
    """Indices (int64, ascending) of every ``step``-th point that is valid with horizontal
    range in [r_min, r_max]."""
    n = xyz.shape[0]
    step = step if step > 1 else 1
    out = np.empty(n // step + 1, dtype=np.int64)
    k = 0
    for i in range(0, n, step):
        if not valid[i]:
            continue
        # float() of a float32 is a float32 in numba: the squares and the root in float32
        # (written as products: ``**`` compiles numba's integer power in every process)
        x = float(xyz[i, 0])
        y = float(xyz[i, 1])
        d = math.sqrt(x * x + y * y)
        if r_min <= d <= r_max:
            out[k] = i
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def _near_rows(a, step, r_min, r_max, out):
    """:func:`near_sample` over the rows of a raw point array ``a`` (validity by
    :func:`pcground._kernels.cloud.row_valid`), written into ``out``; the count."""
    n = a.shape[0]
    k = 0
    for i in range(0, n, step):
        if not row_valid(a[i, 0], a[i, 1], a[i, 2], a[i, 3]):
            continue
        x = float(a[i, 0])
        y = float(a[i, 1])
        d = math.sqrt(x * x + y * y)   # as near_sample
        if r_min <= d <= r_max:
            out[k] = i
            k += 1
    return k


@njit(cache=True, nogil=True)
def plane_sample_rows(a: np.ndarray, step: int, r_min: float, r_max: float, n_want: int,
                      ) -> np.ndarray:
    """The detection's ground-plane sample read straight from a float32 (N, K >= 4) point
    array (any strides; columns x, y, z, intensity, ...), before the input boundary copies
    it: the same points as :func:`near_sample` over the copy and its valid rows
    (:func:`pcground._kernels.cloud.split_points`), then every ``step``-th one again where
    fewer than ``n_want // 4`` were found, thinned to about ``n_want`` (every
    ``ceil(count / n_want)``-th), gathered as float64 (M, 3)
    (:func:`pcground.autodetect._plane_sample`). :func:`pcground.autodetect._strided`'s rule
    written out here, so that the helper thread running it holds the GIL only to start and
    to return: the rule in Python around a bare index kernel (and numpy's gather) made the
    calling thread's detection wait 0.04-0.2 ms longer for the plane, interleaved with
    Patchwork++ (2026-12-24)."""
    n = a.shape[0]
    step = step if step > 1 else 1
    idx = np.empty(n // step + 1, dtype=np.int64)
    k = _near_rows(a, step, r_min, r_max, idx)
    if k < n_want // 4 and step > 1:  # sparse in that ring: every point
        idx = np.empty(n + 1, dtype=np.int64)
        k = _near_rows(a, 1, r_min, r_max, idx)
    every = 1
    if k > n_want:
        every = (k + n_want - 1) // n_want
    m = (k + every - 1) // every
    p = np.empty(m * 3, dtype=np.float64).reshape((m, 3))
    for j in range(m):
        i = idx[j * every]
        p[j, 0] = np.float64(a[i, 0])
        p[j, 1] = np.float64(a[i, 1])
        p[j, 2] = np.float64(a[i, 2])
    return p


@njit(cache=True, nogil=True)
def lowest_two(p: np.ndarray, r_min: float, r_cell: float, n_rad: int, n_sec: int,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per polar cell (``n_rad`` rings of ``r_cell`` from ``r_min`` x ``n_sec`` sectors) of
    the points ``p`` (float64 (M, 3), contiguous: a sample gathered from the cloud, so that
    this pass reads no scattered points): the index of the lowest and of the second-lowest
    point (-1 where none) and the point count."""
    n_cells = n_rad * n_sec
    low1 = np.empty(n_cells, dtype=np.int64)
    low1[:] = -1
    low2 = np.empty(n_cells, dtype=np.int64)
    low2[:] = -1
    count = np.empty(n_cells, dtype=np.int64)
    count[:] = 0
    two_pi = 2.0 * math.pi
    for i in range(p.shape[0]):
        # float32, as the cloud's coordinates are (the range and the sector in float32; the
        # azimuth by the encoding's polynomial, plain float32 arithmetic, so that
        # pcground._numpy_forms computes the same cells)
        x = np.float32(p[i, 0])
        y = np.float32(p[i, 1])
        ri = np.int64((math.sqrt(x * x + y * y) - r_min) / r_cell)
        if ri < 0 or ri >= n_rad:
            continue
        si = np.int64((_atan2_f32(y, x) + math.pi) / two_pi * n_sec)
        if si >= n_sec:
            si = n_sec - 1
        if si < 0:
            si = 0
        c = ri * n_sec + si
        count[c] += 1
        z = p[i, 2]
        a = low1[c]
        if a < 0 or z < p[a, 2]:
            low2[c] = a
            low1[c] = i
        else:
            b = low2[c]
            if b < 0 or z < p[b, 2]:
                low2[c] = i
    return low1, low2, count


@njit(cache=True, nogil=True)
def ransac_plane(seeds: np.ndarray, tri: np.ndarray, p: np.ndarray, cos_max: float,
                 n_top: int) -> tuple[np.ndarray, float, int]:
    """The best plane through three seeds per hypothesis (``tri``: (K, 3) seed indices).

    A hypothesis is kept when its unit normal (pointing up) is within ``arccos(cos_max)`` of
    vertical. Scored on the seeds (within 0.15 m: +1, more than 0.5 m below: -2), the
    ``n_top`` best (ties: the earlier) are decided on the points ``p`` (within 0.1 m: +1, more
    than 0.5 m below: -2; ties: the earlier). Returns (normal, offset, hypotheses kept); no
    hypothesis kept: a zero normal."""
    k = tri.shape[0]
    hyp = np.empty(k * 4, dtype=np.float64).reshape((k, 4))          # nx, ny, nz, offset
    hyp[:] = 0.0
    score = np.empty(k, dtype=np.int64)
    score[:] = -(1 << 40)
    n_keep = 0
    for h in range(k):
        i, j, m = tri[h, 0], tri[h, 1], tri[h, 2]
        u0 = seeds[j, 0] - seeds[i, 0]
        u1 = seeds[j, 1] - seeds[i, 1]
        u2 = seeds[j, 2] - seeds[i, 2]
        w0 = seeds[m, 0] - seeds[i, 0]
        w1 = seeds[m, 1] - seeds[i, 1]
        w2 = seeds[m, 2] - seeds[i, 2]
        nx = u1 * w2 - u2 * w1
        ny = u2 * w0 - u0 * w2
        nz = u0 * w1 - u1 * w0
        length = math.sqrt(nx * nx + ny * ny + nz * nz)
        if not length > 1e-9:
            continue
        if nz < 0:
            length = -length
        nx /= length
        ny /= length
        nz /= length
        if nz < cos_max:
            continue
        off = nx * seeds[i, 0] + ny * seeds[i, 1] + nz * seeds[i, 2]
        hyp[h, 0] = nx
        hyp[h, 1] = ny
        hyp[h, 2] = nz
        hyp[h, 3] = off
        score[h] = _plane_score(seeds, nx, ny, nz, off, 0.15)
        n_keep += 1
    if n_keep == 0:
        none = np.empty(3, dtype=np.float64)
        none[:] = 0.0
        return none, 0.0, 0
    # the n_top best by the seeds (ties: the earlier), decided on p (ties: the earlier)
    best_h = -1
    best_full = 0
    for _ in range(n_keep if n_keep < n_top else n_top):
        t = 0   # the first best, as np.argmax (whose implementation compiles for 0.13 s)
        for h in range(1, k):
            if score[h] > score[t]:
                t = h
        score[t] = -(1 << 41)
        f = _plane_score(p, hyp[t, 0], hyp[t, 1], hyp[t, 2], hyp[t, 3], 0.1)
        if best_h < 0 or f > best_full:
            best_h, best_full = t, f
    return hyp[best_h, :3].copy(), hyp[best_h, 3], n_keep


@njit(cache=True, nogil=True)
def _plane_score(q: np.ndarray, nx: float, ny: float, nz: float, off: float, tol: float
                 ) -> int:
    """Points of ``q`` within ``tol`` of the plane minus twice those more than 0.5 m below."""
    s = 0
    for r in range(q.shape[0]):
        dd = q[r, 0] * nx + q[r, 1] * ny + q[r, 2] * nz - off
        s += (abs(dd) < tol) - 2 * (dd < -0.5)
    return s


@njit(cache=True, nogil=True)
def plane_moments(p: np.ndarray, normal: np.ndarray, c: float, tol: float,
                  ) -> tuple[int, np.ndarray, np.ndarray]:
    """Count, mean (3,) and scatter matrix (3, 3) of the points ``p`` within ``tol`` of the
    plane ``normal . q = c`` (two passes: the scatter about the mean)."""
    n = 0
    mean = np.empty(3, dtype=np.float64)
    mean[:] = 0.0
    for q in range(p.shape[0]):
        dd = p[q, 0] * normal[0] + p[q, 1] * normal[1] + p[q, 2] * normal[2] - c
        if abs(dd) < tol:
            n += 1
            for a in range(3):
                mean[a] += p[q, a]
    scatter = np.empty(3 * 3, dtype=np.float64).reshape((3, 3))
    scatter[:] = 0.0
    if n == 0:
        return 0, mean, scatter
    for a in range(3):
        mean[a] /= n
    for q in range(p.shape[0]):
        dd = p[q, 0] * normal[0] + p[q, 1] * normal[1] + p[q, 2] * normal[2] - c
        if abs(dd) < tol:
            e0, e1, e2 = p[q, 0] - mean[0], p[q, 1] - mean[1], p[q, 2] - mean[2]
            scatter[0, 0] += e0 * e0
            scatter[0, 1] += e0 * e1
            scatter[0, 2] += e0 * e2
            scatter[1, 1] += e1 * e1
            scatter[1, 2] += e1 * e2
            scatter[2, 2] += e2 * e2
    scatter[1, 0] = scatter[0, 1]
    scatter[2, 0] = scatter[0, 2]
    scatter[2, 1] = scatter[1, 2]
    return n, mean, scatter


@njit(cache=True, nogil=True)
def _smallest_eigvec(a: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of the symmetric 3 x 3 matrix ``a``
    (float64 (3,)): the eigenvalue in closed form (the trigonometric solution of the
    characteristic cubic), the vector as the longest cross product of two rows of
    ``a - lambda I``; (0, 0, 1) for a multiple of the identity. Straight-line code, so that
    it compiles in a fraction of a Jacobi loop's time; on plane-like scatter matrices it
    agrees with ``numpy.linalg.eigh``'s to about 2e-15 (tests/test_autodetect.py allows
    1e-13)."""
    a00 = a[0, 0]
    a01 = a[0, 1]
    a02 = a[0, 2]
    a11 = a[1, 1]
    a12 = a[1, 2]
    a22 = a[2, 2]
    out = np.empty(3, dtype=np.float64)
    out[:] = 0.0
    out[2] = 1.0
    q = (a00 + a11 + a22) / 3.0
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    if not p2 > 0.0:
        return out
    p = math.sqrt(p2)
    r = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
         + a02 * (a01 * a12 - b11 * a02)) / (2.0 * p2 * p)   # det((a - q I) / p) / 2
    r = r if r > -1.0 else -1.0
    r = r if r < 1.0 else 1.0
    lam = q + 2.0 * p * math.cos(math.acos(r) / 3.0 + 2.0 * math.pi / 3.0)   # the smallest
    r0x = a00 - lam
    r1y = a11 - lam
    r2z = a22 - lam
    # the cross products of the rows (r0x, a01, a02), (a01, r1y, a12), (a02, a12, r2z)
    c0x = a01 * a12 - a02 * r1y
    c0y = a02 * a01 - r0x * a12
    c0z = r0x * r1y - a01 * a01
    c1x = a01 * r2z - a02 * a12
    c1y = a02 * a02 - r0x * r2z
    c1z = r0x * a12 - a01 * a02
    c2x = r1y * r2z - a12 * a12
    c2y = a12 * a02 - a01 * r2z
    c2z = a01 * a12 - r1y * a02
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2 and n0 > 0.0:
        s = 1.0 / math.sqrt(n0)
        out[0], out[1], out[2] = c0x * s, c0y * s, c0z * s
    elif n1 >= n2 and n1 > 0.0:
        s = 1.0 / math.sqrt(n1)
        out[0], out[1], out[2] = c1x * s, c1y * s, c1z * s
    elif n2 > 0.0:
        s = 1.0 / math.sqrt(n2)
        out[0], out[1], out[2] = c2x * s, c2y * s, c2z * s
    return out


@njit(cache=True, nogil=True)
def plane_below(p: np.ndarray, r_min: float, r_cell: float, n_rad: int, n_sec: int,
                tri_all: np.ndarray, cos_max: float, n_top: int
                ) -> tuple[int, np.ndarray, float, int]:
    """The ground plane below the sensor fitted to the sample ``p`` (float64 (M, 3)) in one
    call, so that a helper thread fits it without the GIL: the seeds (the second-lowest
    point of every :func:`lowest_two` cell of three points or more; the lowest of every
    cell where fewer than six such), the best of the RANSAC hypotheses ``tri_all[n_seeds]``
    (:func:`ransac_plane`), then the total least-squares plane of its points within 0.2 m
    and again within 0.1 m (:func:`plane_moments`; its normal the eigenvector of the
    smallest eigenvalue, pointing up), each taken while it holds ten points or more and
    stays within ``arccos(cos_max)`` of vertical.

    Parameters
    ----------
    tri_all : int64 (S, K, 3)
        The hypotheses of every seed count below S (row ``n``: seed indices in [0, n)).

    Returns
    -------
    status : int
        0 a plane; 1 fewer than three seeds; 2 no hypothesis within the tilt; 3 more seeds
        than ``tri_all`` has rows for.
    normal : float64 (3,)
    offset : float
        The plane ``normal . q = offset``.
    inliers : int
        Points of the last least-squares fit taken (0: the RANSAC plane itself).
    """
    low1, low2, count = lowest_two(p, r_min, r_cell, n_rad, n_sec)
    n_cells = low1.shape[0]
    m = 0
    for c in range(n_cells):
        if count[c] >= 3 and low2[c] >= 0:
            m += 1
    second = m >= 6
    if not second:
        m = 0
        for c in range(n_cells):
            if low1[c] >= 0:
                m += 1
    zero = np.empty(3, dtype=np.float64)
    zero[:] = 0.0
    if m < 3:
        return 1, zero, 0.0, 0
    if m >= tri_all.shape[0]:
        return 3, zero, 0.0, 0
    seeds = np.empty(m * 3, dtype=np.float64).reshape((m, 3))
    j = 0
    for c in range(n_cells):
        i = (low2[c] if count[c] >= 3 else -1) if second else low1[c]
        if i >= 0:
            for a in range(3):
                seeds[j, a] = p[i, a]
            j += 1
    normal, off, kept = ransac_plane(seeds, tri_all[m], p, cos_max, n_top)
    if kept == 0:
        return 2, zero, 0.0, 0
    inl = 0
    for tol in (0.2, 0.1):
        cnt, mean, scatter = plane_moments(p, normal, off, tol)
        if cnt < 10:
            break
        cand = _smallest_eigvec(scatter)
        if not cand[2] > 0.0:
            for a in range(3):
                cand[a] = -cand[a]
        if cand[2] < cos_max:
            break
        normal = cand
        off = mean[0] * cand[0] + mean[1] * cand[1] + mean[2] * cand[2]
        inl = cnt
    return 0, normal, off, inl


@njit(cache=True, nogil=True)
def elevation_sharpness(p: np.ndarray, cands: np.ndarray, bin_deg: float) -> np.ndarray:
    """For every candidate optical centre (``cands``: (K, 3)), the collision probability
    ``sum(h^2) / M^2`` of the histogram ``h`` of the points' elevation angles seen from it
    (bins of ``bin_deg`` degrees from -90): high where the points fall on few cones. ``p``:
    (M, 3) float64 points."""
    k = cands.shape[0]
    m = p.shape[0]
    nb = np.int64(180.0 / bin_deg) + 2
    h = np.empty(nb, dtype=np.int64)
    h[:] = 0
    out = np.empty(k, dtype=np.float64)
    out[:] = 0.0
    to_bin = 180.0 / math.pi / bin_deg
    for c in range(k):
        cx, cy, cz = cands[c, 0], cands[c, 1], cands[c, 2]
        h[:] = 0
        for q in range(m):
            dx = p[q, 0] - cx
            dy = p[q, 1] - cy
            b = np.int64((math.atan2(p[q, 2] - cz, math.sqrt(dx * dx + dy * dy)) + 0.5 * math.pi)
                         * to_bin)
            if 0 <= b < nb:
                h[b] += 1
        s = 0.0
        for b in range(nb):
            s += float(h[b]) * float(h[b])
        mm = float(m) * float(m)
        out[c] = s / (1.0 if 1.0 > mm else mm)
    return out


@njit(cache=True, nogil=True)
def cone_elevations(xyz, idx, z0, gx, gy):
    """Elevation angle (degrees, float64 (M,)) of the points ``idx`` (int64 (M,)) seen from
    the apex ``z0`` of cones whose axis is tilted by the gradient ``(gx, gy)`` (dz/dx, dz/dy):
    ``atan2(z - gx x - gy y - z0, hypot(x, y))``."""
    m = idx.shape[0]
    out = np.empty(m, dtype=np.float64)
    to_deg = 180.0 / math.pi
    for j in range(m):
        i = idx[j]
        x = np.float64(xyz[i, 0])
        y = np.float64(xyz[i, 1])
        z = np.float64(xyz[i, 2])
        out[j] = math.atan2(z - gx * x - gy * y - z0, math.hypot(x, y)) * to_deg
    return out


@njit(cache=True, nogil=True)
def _median_of(a):
    """Median of the float64 values ``a`` (no NaN among them; reordered in place): the middle
    value, or the mean of the two middle ones, exactly as ``np.median``.

    A selection (Hoare's partition about the middle element, narrowing to the side that holds
    the middle position) instead of numba's ``np.median``, whose implementation took about 1 s
    of a cold first call to compile against this one's ~0.1 s (docs/speed.md)."""
    n = a.shape[0]
    if n == 0:
        return np.nan
    k = n // 2
    lo = 0
    hi = n - 1
    while lo < hi:
        p = a[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while a[i] < p:
                i += 1
            while a[j] > p:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:  # j < k < i: a[k] equals the pivot, and everything before it is no larger
            break
    v = a[k]
    if n % 2 == 1:
        return v
    below = a[0]  # the largest of a[:k], the other middle value
    for q in range(1, k):
        if a[q] > below:
            below = a[q]
    return 0.5 * (below + v)


@njit(cache=True, nogil=True)
def ring_medians_spread(el, r, n, min_count, ref):
    """Median elevation per ring and the ring structure's spread, in one pass; against the
    medians ``ref`` of a remembered frame (a tracked sensor's check) also how far they moved.

    Parameters
    ----------
    el : float64 (M,) elevations, degrees; r : int64 (M,) their ring ids;
    n : int, ring count; min_count : int, fewest finite values for a ring's median;
    ref : float64 (n,), or (0,) for none.

    Returns
    -------
    med : float64 (n,)
        Median of each ring's finite elevations (NaN with fewer than ``min_count``; ids
        outside [0, n) are ignored).
    spread : float
        Median over the finite values of |el - its ring's median| (inf when there is none).
    n_both : int
        Rings whose median here and in ``ref`` are both finite (0 without ``ref``).
    diff : float
        Median over those rings of |med - ref| (NaN where there is none).
    """
    m = el.shape[0]
    cnt = np.empty(n, dtype=np.int64)
    cnt[:] = 0
    for j in range(m):
        if 0 <= r[j] < n and math.isfinite(el[j]):
            cnt[r[j]] += 1
    start = np.empty(n + 1, dtype=np.int64)
    start[:] = 0
    for q in range(n):
        start[q + 1] = start[q] + cnt[q]
    fill = start[:n].copy()
    grouped = np.empty(start[n], dtype=np.float64)
    for j in range(m):
        q = r[j]
        if 0 <= q < n and math.isfinite(el[j]):
            grouped[fill[q]] = el[j]
            fill[q] += 1
    med = np.empty(n, dtype=np.float64)
    for q in range(n):
        # a selection, not a sort
        med[q] = _median_of(grouped[start[q]:start[q + 1]]) if cnt[q] >= min_count else np.nan
    if ref.shape[0] != 0 and ref.shape[0] != n:
        raise ValueError("ring medians: the remembered medians are not one per ring")
    # (the remembered medians' differences first: _median_of reorders its argument)
    d = np.empty(ref.shape[0], dtype=np.float64)
    n_both = 0
    for q in range(ref.shape[0]):
        if math.isfinite(med[q]) and math.isfinite(ref[q]):
            d[n_both] = abs(med[q] - ref[q])
            n_both += 1
    diff = _median_of(d[:n_both])
    dev = np.empty(m, dtype=np.float64)
    nd = 0
    for j in range(m):
        q = r[j]
        if 0 <= q < n:
            v = abs(el[j] - med[q])
            if math.isfinite(v):
                dev[nd] = v
                nd += 1
    if nd == 0:
        return med, np.inf, n_both, diff
    return med, _median_of(dev[:nd]), n_both, diff
