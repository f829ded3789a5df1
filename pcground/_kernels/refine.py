"""Per-point height above a locally fitted ground surface (the CNN's refinement step), and the
range image's bins that lie on steep surfaces (its vertical-surface veto)."""

from __future__ import annotations

import numpy as np
from numba import njit

#: Points per block of :func:`assign_cells`: the block's coordinates, squared ranges and radial
#: bins (4 x 4 KiB) stay in the first-level cache through its passes.
_CELL_BLOCK = 512


@njit(cache=True, nogil=True, error_model="numpy")
def _cells_of_block(xyz, b0, m, r2_edges, n_sectors, xs, ys, d2, kk, cell):
    """The cells of points ``b0 : b0 + m`` (``m`` at most the length of the scratch arrays
    ``xs``, ``ys``, ``d2``, ``kk``) into ``cell``: the radial bin by the squared range against
    the squared edges ``r2_edges`` (increasing), the azimuth sector by the "diamond angle" (a
    monotonic stand-in for atan2 in [0, 4): one division, no trigonometry), -1 outside the
    edges (NaN too).

    Branch-free loops over the block, so that they vectorise: the radial bin is the count of
    inner edges at or below the squared range (what a walk up the edges finds), one pass per
    edge; the angle's quadrant picks its offset, numerator and denominator by selects
    (``1 + (-x) / (y - x)`` is ``1 - x / (y - x)`` bit for bit: IEEE division and
    subtraction are sign-symmetric). numba's numpy error model: a division by zero gives inf
    or NaN, not an exception whose check stops the vectorisation; the one such case, a point
    on the axis (squared range 0), gets sector 0 by a select, as before. 0.61 -> 0.50 and
    1.06 -> 0.81 ms per KITTI frame, taking turns in one process (2026-12-25)."""
    n_r = r2_edges.shape[0] - 1
    for j in range(m):
        x = np.float64(xyz[b0 + j, 0])
        y = np.float64(xyz[b0 + j, 1])
        xs[j] = x
        ys[j] = y
        d2[j] = x * x + y * y
        kk[j] = 0
    for e in range(1, n_r):
        r2 = r2_edges[e]
        for j in range(m):
            kk[j] += d2[j] >= r2
    lo2 = r2_edges[0]
    hi2 = r2_edges[n_r]
    q = n_sectors / 4.0
    top = n_sectors - 1
    for j in range(m):
        x = xs[j]
        y = ys[j]
        up = y >= 0.0
        right = x >= 0.0
        num = (y if right else -x) if up else (x if right else -y)
        den = (x + y if right else y - x) if up else (x - y if right else -x - y)
        base = (0.0 if right else 1.0) if up else (3.0 if right else 2.0)
        s = np.int64((base + num / den) * q)
        s = top if s >= n_sectors else s
        dd = d2[j]
        s = 0 if dd == 0.0 else s
        inside = dd >= lo2 and dd < hi2
        cell[b0 + j] = np.int32(kk[j] * n_sectors + s) if inside else np.int32(-1)


@njit(cache=True, nogil=True)
def _above(xyz, i, planes, k):
    """Height of point ``i`` above the plane of cell ``k``, float64."""
    return np.float64(xyz[i, 2]) - (planes[k, 0] + planes[k, 1] * np.float64(xyz[i, 0])
                                    + planes[k, 2] * np.float64(xyz[i, 1]))


@njit(cache=True, nogil=True)
def assign_cells(xyz, r_edges, n_sectors):
    """Cell of every point: radial bins ``r_edges`` (float64, metres, increasing) x
    ``n_sectors`` diamond-angle sectors. It depends on the points only, so it can be computed
    beside other work (:func:`pcground.runtime.run_beside`).

    Returns
    -------
    cell : int32 (N,)
        -1 outside the cells.
    start : int64 (K + 1,)
        Points in the cells before each cell (K cells; ``start[K]``: all points in cells),
        where :func:`gate_scores` sorts a cell's fitting points.
    """
    # the signed squared edges, in a loop: an array expression compiles numba's broadcasting
    # helpers in every process
    r2_edges = np.empty(r_edges.shape[0], dtype=np.float64)
    for k in range(r_edges.shape[0]):
        r2_edges[k] = r_edges[k] * abs(r_edges[k])
    n = xyz.shape[0]
    n_cells = (r_edges.shape[0] - 1) * n_sectors
    cell = np.empty(n, dtype=np.int32)
    blk = _CELL_BLOCK
    xs = np.empty(blk, dtype=np.float64)
    ys = np.empty(blk, dtype=np.float64)
    d2 = np.empty(blk, dtype=np.float64)
    kk = np.empty(blk, dtype=np.int64)
    for b0 in range(0, n, blk):
        _cells_of_block(xyz, b0, n - b0 if n - b0 < blk else blk, r2_edges, n_sectors, xs, ys,
                        d2, kk, cell)
    start = np.empty(n_cells + 1, dtype=np.int64)
    start[:] = 0
    # the counts of runs of one cell (scan order), added when the cell changes: one count in
    # memory per point made a chain of dependent stores and loads. (A pass of its own: within
    # each block it was slower, 0.585 against 0.499 ms.)
    cur = -1
    run = 0
    for i in range(n):
        k = cell[i]
        if k != cur:
            start[cur + 1] += run   # k = -1 counts in start[0], cleared below
            cur = k
            run = 0
        run += 1
    start[cur + 1] += run
    start[0] = 0
    for k in range(n_cells):
        start[k + 1] += start[k]
    return cell, start


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz"})
def _plane_sums(px, py, pz, lo, hi, a0, b0, c0, every, inlier):
    """The least-squares sums (count, x, y, z, xx, xy, yy, xz, yz) of the points ``lo:hi``:
    all of them when ``every``, else those from 1 m below to ``inlier`` above the plane
    ``z = a0 + b0 x + c0 y`` (asymmetric: what sits above the plane, objects, goes first, so a
    fit that an object pulled up walks down to the ground over the iterations).

    Branch-free (a 0 / 1 weight per point) and compiled with reassociation (``fastmath``
    reassoc, nsz) so that the sums vectorise: their order of addition is the compiler's, the
    same on every call on one machine. The points are float32 and every sum float64.

    The loop runs over slices from 0: indexing from ``lo`` leaves numba's negative-index
    wraparound in the loop (``lo`` is not known to be >= 0), which stops its vectorisation
    (1.25 against 0.41 ns a point, 2026-12-24)."""
    qx = px[lo:hi]
    qy = py[lo:hi]
    qz = pz[lo:hi]
    m = 0.0
    sx = 0.0
    sy = 0.0
    sz = 0.0
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    sxz = 0.0
    syz = 0.0
    for j in range(qx.shape[0]):
        x = np.float64(qx[j])
        y = np.float64(qy[j])
        z = np.float64(qz[j])
        res = z - (a0 + b0 * x + c0 * y)
        w = 1.0 if (every or (res <= inlier and res >= -1.0)) else 0.0
        wx = w * x
        wy = w * y
        m += w
        sx += wx
        sy += wy
        sz += w * z
        sxx += wx * x
        sxy += wx * y
        syy += wy * y
        sxz += wx * z
        syz += wy * z
    return m, sx, sy, sz, sxx, sxy, syy, sxz, syz


@njit(cache=True, nogil=True)
def _fit_planes(xyz, score, threshold, cell, start, min_points, inlier, iterations):
    """The plane ``z = a + b x + c y`` of every cell, fitted to its points scoring at least
    ``threshold`` (see :func:`height_above_ground`; ``start``: of :func:`assign_cells`):
    float64 (n_cells, 3) and bool (n_cells,) (whether the cell has one)."""
    n = xyz.shape[0]
    n_cells = start.shape[0] - 1
    # the fitting points, sorted by cell into contiguous columns (a counting sort whose
    # counts, of all the points of each cell, came with the cells), so that every fit below
    # is a sequential pass with its sums in registers
    m_all = start[n_cells]
    px = np.empty(m_all, dtype=np.float32)  # float32 as the points are: the sums in float64
    py = np.empty(m_all, dtype=np.float32)
    pz = np.empty(m_all, dtype=np.float32)
    fill = start[:n_cells].copy()
    # the current cell's next slot and end kept in registers, stored when the cell changes:
    # scan-ordered points come in runs of one cell, and a store and load of its slot per point
    # made one chain of dependent memory accesses (0.145 -> 0.12 ms per KITTI frame)
    cur = -1
    j = 0
    end = 0
    for i in range(n):
        k = cell[i]
        if k >= 0 and score[i] >= threshold:
            if k != cur:
                if k >= n_cells:
                    raise ValueError("refine cells: a cell id beyond the cells' counts")
                if cur >= 0:
                    fill[cur] = j
                cur = k
                j = fill[k]
                end = start[k + 1]
            if j >= end:
                raise ValueError("refine cells: more points in a cell than its count (cells "
                                 "of another cloud?)")
            px[j] = xyz[i, 0]
            py[j] = xyz[i, 1]
            pz[j] = xyz[i, 2]
            j += 1
    if cur >= 0:
        fill[cur] = j
    planes = np.empty(n_cells * 3, dtype=np.float64).reshape((n_cells, 3))
    planes[:] = 0.0
    have = np.empty(n_cells, dtype=np.bool_)
    have[:] = False
    for k in range(n_cells):
        lo = start[k]
        hi = fill[k]
        if hi - lo < min_points:
            continue
        a0 = 0.0
        b0 = 0.0
        c0 = 0.0
        ok = False
        prev_m = -1.0
        prev_sz = 0.0
        prev_sxz = 0.0
        prev_syz = 0.0
        for it in range(iterations + 1):
            m, sx, sy, sz, sxx, sxy, syy, sxz, syz = _plane_sums(px, py, pz, lo, hi, a0, b0,
                                                                 c0, it == 0, inlier)
            if m < min_points:
                ok = False
                break
            if m == prev_m and sz == prev_sz and sxz == prev_sxz and syz == prev_syz:
                break  # the same points as the last fit: the same plane, converged
            prev_m = m
            prev_sz = sz
            prev_sxz = sxz
            prev_syz = syz
            # centred sums: solve the 2x2 slope system, then the offset
            mx = sx / m
            my = sy / m
            mz = sz / m
            cxx = sxx - m * mx * mx
            cxy = sxy - m * mx * my
            cyy = syy - m * my * my
            cxz = sxz - m * mx * mz
            cyz = syz - m * my * mz
            det = cxx * cyy - cxy * cxy
            if det > 1e-9 * (cxx * cyy + 1e-12):
                b0 = (cxz * cyy - cyz * cxy) / det
                c0 = (cyz * cxx - cxz * cxy) / det
            else:  # degenerate spread: a level plane
                b0 = 0.0
                c0 = 0.0
            a0 = mz - b0 * mx - c0 * my
            ok = True
        if ok:
            planes[k, 0] = a0
            planes[k, 1] = b0
            planes[k, 2] = c0
            have[k] = True
    return planes, have


@njit(cache=True, nogil=True)
def height_above_ground(xyz, ground, r_edges, n_sectors, min_points, inlier, iterations):
    """Height of every point above the plane fitted to the ground points of its polar cell.

    Parameters
    ----------
    xyz : float32 (N, 3)
    ground : bool (N,)
        Points the plane is fitted to (e.g. the network's ground points).
    r_edges : float64 (K + 1,)
        Radial cell edges, metres, increasing; ``n_sectors`` azimuth sectors (of the diamond
        angle: contiguous, each 7.6-11.3 deg wide at 36 sectors).
    min_points : int
        A cell with fewer ground points (after outlier rejection) gets no plane.
    inlier : float
        After the first least-squares fit, ``iterations`` refits keep only the ground points
        from 1 m below to ``inlier`` above the previous plane (metres, vertical).

    Returns
    -------
    float32 (N,)
        z minus the cell's plane at (x, y); NaN for points outside the cells or in cells
        without a plane.
    """
    n = xyz.shape[0]
    cell, start = assign_cells(xyz, r_edges, n_sectors)
    score = np.empty(n, dtype=np.float32)
    for i in range(n):
        score[i] = np.float32(1.0) if ground[i] else np.float32(0.0)
    planes, have = _fit_planes(xyz, score, np.float32(0.5), cell, start, min_points, inlier,
                               iterations)
    out = np.empty(n, dtype=np.float32)
    for i in range(n):
        k = cell[i]
        if k < 0 or not have[k]:
            out[i] = np.float32(np.nan)
        else:
            out[i] = np.float32(_above(xyz, i, planes, k))
    return out


@njit(cache=True, nogil=True)
def gate_scores(xyz, score, cell, start, threshold, height, band, min_points, inlier,
                iterations):
    """``score`` times the height gate of :func:`pcground.cnn.inference.refine_scores`, with
    the planes fitted to the points scoring at least ``threshold``, given every point's cell
    and the cells' ``start`` (:func:`assign_cells`); float32 (N,)."""
    n = xyz.shape[0]
    planes, have = _fit_planes(xyz, score, threshold, cell, start, min_points, inlier,
                               iterations)
    out = np.empty(n, dtype=np.float32)
    top = height + 0.5 * band
    for i in range(n):
        k = cell[i]
        s = score[i]
        if k >= 0 and have[k] and s > 0.0:
            g = (top - _above(xyz, i, planes, k)) / band
            if g < 1.0:
                s = s * np.float32(0.0 if 0.0 > g else g)
        out[i] = s
    return out


@njit(cache=True, nogil=True)
def gate_bins(xyz, pred, index, cell, start, threshold, height, band, min_points, inlier,
              iterations):
    """:func:`gate_scores` of the points' scores back-projected from their bins, in one
    kernel call: ``pred`` (float32 (R * C,), the network's flat bin probabilities) at
    ``index`` (int32 (N,), each point's flat bin; -1 or beyond ``pred``: no bin, score 0),
    each a number in [0, 1] (NaN: 0, the rest clipped, as
    :func:`pcground.cnn.inference.ground_scores` makes its bins'). The same float32 (N,), bit
    for bit, as ``gate_scores(xyz, backproject_1(clip(pred), index, 0), ...)``. (It calls
    :func:`gate_scores` itself: a gate of its own, written into the scores' array, compiled
    0.25-0.45 s longer on a cold first call.)"""
    n = xyz.shape[0]
    if index.shape[0] != n or cell.shape[0] != n:
        raise ValueError("refine bins: bin or cell ids of another number of points")
    size = pred.shape[0]
    score = np.empty(n, dtype=np.float32)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    if size == 0:   # no bins: every score 0
        score[:] = zero
    else:
        # one unsigned comparison for both ends (-1 wraps beyond the bins), and a load from
        # an index always in range, taken or not: no branch (0.20 -> 0.15 ms per KITTI
        # frame, 2026-12-25)
        top = np.uint32(size)
        for i in range(n):
            b = np.uint32(index[i])
            ok = b < top
            v = pred[b if ok else np.uint32(0)]
            v = v if ok else zero
            v = v if v >= zero else zero   # NaN too
            score[i] = v if v <= one else one
    return gate_scores(xyz, score, cell, start, threshold, height, band, min_points, inlier,
                       iterations)


@njit(cache=True, nogil=True)
def steep_bins(data, dist, valid, height_norm, tan_angle, step, reach, p):
    """Bins of a range image that lie on a steep surface: bool (R, C); the network's bin
    probabilities ``p`` (float32 (R, C); empty: none) are set to 0 there in place (the
    vertical-surface veto of :func:`pcground.cnn.inference.ground_scores`, without a pass of
    its own).

    A measured bin (``valid``) is steep when the nearest measured bin above it in its column
    (within ``reach`` rows; rows top-down, so "above" is a smaller row) rises more than
    ``step`` metres and more steeply than ``tan_angle`` (rise over horizontal run; a run
    towards the sensor counts as steep), and the nearest measured bin below it falls to it
    the same way. Bin heights and ranges come from the image's channels: ``z = data[0] *
    height_norm`` (:func:`pcground.encoding.encode`) and ``d = dist``, which the caller gives as
    ``exp(data[1])`` in float64 (numpy's vectorised ``exp`` over every bin costs a fraction of
    the scalar ``exp`` of three bins per candidate). A bin without a measured bin on both sides
    is not steep.

    Parameters
    ----------
    data : float32 (3, R, C); dist : float64 (R, C); valid : bool (R, C)
    height_norm : float
    tan_angle : float
        Tangent of the steepest slope that is not steep.
    step : float
        Metres.
    reach : int
        Rows searched on each side for a measured bin.
    p : float32 (R, C) or (0, 0)
        Written: 0 at the steep bins.
    """
    n_rows = valid.shape[0]
    cols = valid.shape[1]
    out = np.empty(n_rows * cols, dtype=np.bool_).reshape((n_rows, cols))
    out[:] = False
    with_p = p.shape[0] != 0 or p.shape[1] != 0
    if with_p and (p.shape[0] != n_rows or p.shape[1] != cols):
        raise ValueError("steep veto: the probabilities' shape differs from the image's")
    # Three passes: top-down, the nearest measured bin above every bin is the last measured
    # one of its column (kept per column), which gives the rise test; bottom-up the same for
    # the fall; the slope tests, with the caller's ranges, only for the few bins that pass
    # both. The first two are branch-free (a bin's tests and the kept row and height are
    # selects, not jumps: which bins are measured or candidates follows no pattern that a
    # branch predictor learns). (Few array kinds: each new one costs numba's first compile.)
    if dist.shape[0] != n_rows or dist.shape[1] != cols:
        raise ValueError("steep bins: the ranges' shape differs from the image's")
    # the row of the last measured bin of each column (as a float) and its height, metres
    last = np.empty(cols, dtype=np.float64)
    last[:] = 0.0
    last_z = np.empty(cols, dtype=np.float64)
    last_z[:] = 0.0
    for c in range(cols):
        last[c] = -(reach + 1.0)
    cand = np.empty(n_rows * cols, dtype=np.bool_).reshape((n_rows, cols))
    cand[:] = False
    for r in range(n_rows):
        rf = np.float64(r)
        for c in range(cols):
            v = valid[r, c]
            z = np.float64(data[0, r, c]) * height_norm
            cand[r, c] = v & (rf - last[c] <= reach) & (last_z[c] - z > step)
            last[c] = rf if v else last[c]
            last_z[c] = z if v else last_z[c]
    for c in range(cols):
        last[c] = n_rows + reach + 1.0
    n_cand = 0
    for r in range(n_rows - 1, -1, -1):
        rf = np.float64(r)
        for c in range(cols):
            v = valid[r, c]
            z = np.float64(data[0, r, c]) * height_norm
            k = cand[r, c] & (last[c] - rf <= reach) & (z - last_z[c] > step)
            cand[r, c] = k
            n_cand += k
            last[c] = rf if v else last[c]
            last_z[c] = z if v else last_z[c]
    for r in range(n_rows if n_cand else 0):
        for c in range(cols):
            if not cand[r, c]:
                continue
            up = r - 1
            while not valid[up, c]:
                up -= 1
            dn = r + 1
            while not valid[dn, c]:
                dn += 1
            z = np.float64(data[0, r, c]) * height_norm
            rise = np.float64(data[0, up, c]) * height_norm - z
            fall = z - np.float64(data[0, dn, c]) * height_norm
            d = dist[r, c]
            if rise > tan_angle * (dist[up, c] - d) and fall > tan_angle * (d - dist[dn, c]):
                out[r, c] = True
                if with_p:
                    p[r, c] = 0.0
    return out
