"""Grid kernels shared by the classical baselines (polar / orthogonal cells, ground levels,
vertical-slice walks, loopy belief propagation)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .encoding import _azimuth_positions


@njit(cache=True, nogil=True)
def _column(pos, columns):
    """Integer column of a fractional azimuth position, clamped to [0, columns - 1]."""
    c = int(pos)
    if c < 0:
        return 0
    if c >= columns:
        return columns - 1
    return c


@njit(cache=True, nogil=True)
def polar_cells(xyz, r_step, n_radial, n_sectors, clamp=False):
    """Polar cell ``ri * n_sectors + si`` of each point (-1 beyond ``n_radial * r_step``, or
    the outermost cell of its sector with ``clamp``).

    Returns (cell int32 (N,), horizontal range float64 (N,)).
    """
    n = xyz.shape[0]
    pos = np.empty(n, dtype=np.float32)
    rng = np.empty(n, dtype=np.float64)
    _azimuth_positions(xyz, n_sectors, pos, rng)
    cell = np.full(n, -1, dtype=np.int32)
    for i in range(n):
        d = rng[i]
        if not math.isfinite(d):
            continue
        ri = int(d / r_step)
        if ri >= n_radial:
            if not clamp:
                continue
            ri = n_radial - 1
        cell[i] = ri * n_sectors + _column(pos[i], n_sectors)
    return cell, rng


@njit(cache=True, nogil=True)
def square_cells(xyz, size, half_extent):
    """Orthogonal (x, y) cell of each point in a square of side ``2 * half_extent``."""
    n = xyz.shape[0]
    k = int(math.ceil(2 * half_extent / size))
    cell = np.full(n, -1, dtype=np.int32)
    for i in range(n):
        x = xyz[i, 0] + half_extent
        y = xyz[i, 1] + half_extent
        if not (x >= 0 and y >= 0):
            continue
        ix = int(x / size)
        iy = int(y / size)
        if ix >= k or iy >= k:
            continue
        cell[i] = iy * k + ix
    return cell, k


@njit(cache=True, nogil=True)
def cell_stats(cell, h, n_cells):
    """Per cell: count, mean, std, min and max of ``h`` (cells without points: count 0)."""
    cnt = np.zeros(n_cells, dtype=np.int64)
    s1 = np.zeros(n_cells)
    s2 = np.zeros(n_cells)
    mn = np.full(n_cells, np.inf)
    mx = np.full(n_cells, -np.inf)
    for i in range(cell.shape[0]):
        c = cell[i]
        if c < 0 or c >= n_cells:
            continue
        v = np.float64(h[i])
        cnt[c] += 1
        s1[c] += v
        s2[c] += v * v
        if v < mn[c]:
            mn[c] = v
        if v > mx[c]:
            mx[c] = v
    mean = np.zeros(n_cells)
    std = np.zeros(n_cells)
    for c in range(n_cells):
        if cnt[c] > 0:
            mean[c] = s1[c] / cnt[c]
            var = s2[c] / cnt[c] - mean[c] * mean[c]
            std[c] = math.sqrt(var) if var > 0 else 0.0
    return cnt, mean, std, mn, mx


@njit(cache=True, nogil=True)
def propagate_levels(cand_level, cand, n_radial, n_sectors, r_step, max_slope, tol):
    """Ground level per polar cell by walking each sector outward from the sensor.

    A cell accepts its candidate level when it is a candidate and the level is within
    ``tol + max_slope * distance`` of the last accepted level of its sector (starting from
    the assumed plane, level 0, at the sensor); otherwise it carries the last level. Each
    sector's walk is then averaged with its two neighbours' for cells that carried.

    Returns (level float64 (cells,), accepted bool (cells,)).
    """
    n_cells = n_radial * n_sectors
    level = np.zeros(n_cells)
    acc = np.zeros(n_cells, dtype=np.bool_)
    for s in range(n_sectors):
        last = 0.0
        last_r = -1.0
        for ri in range(n_radial):
            c = ri * n_sectors + s
            dist = (ri - last_r) * r_step
            if cand[c] and abs(cand_level[c] - last) <= tol + max_slope * dist:
                last = cand_level[c]
                last_r = ri
                acc[c] = True
            level[c] = last
    out = level.copy()
    for ri in range(n_radial):
        for s in range(n_sectors):
            c = ri * n_sectors + s
            if acc[c]:
                continue
            tot = 0.0
            k = 0
            for ds in (-1, 1):
                cc = ri * n_sectors + (s + ds) % n_sectors
                if acc[cc]:
                    tot += level[cc]
                    k += 1
            if k > 0:
                out[c] = 0.5 * (level[c] + tot / k)
    return out, acc


@njit(cache=True, nogil=True)
def slice_bins(xyz, h, rings, n_rings, columns):
    """Lowest point per (ring, column) bin: its height, horizontal range and tan(elevation).

    Returns (bin int32 (N,), low_h (R, C), low_d (R, C), ring_tan (R,) mean z/d per ring).
    """
    n = xyz.shape[0]
    pos = np.empty(n, dtype=np.float32)
    rng = np.empty(n, dtype=np.float64)
    _azimuth_positions(xyz, columns, pos, rng)
    low_h = np.full((n_rings, columns), np.inf)
    low_d = np.zeros((n_rings, columns))
    bins = np.full(n, -1, dtype=np.int32)
    tan_sum = np.zeros(n_rings)
    tan_cnt = np.zeros(n_rings)
    for i in range(n):
        r = rings[i]
        d = rng[i]
        if r < 0 or r >= n_rings or not math.isfinite(d) or d < 1e-3:
            continue
        c = _column(pos[i], columns)
        bins[i] = r * columns + c
        v = np.float64(h[i])
        if v < low_h[r, c]:
            low_h[r, c] = v
            low_d[r, c] = d
        tan_sum[r] += np.float64(xyz[i, 2]) / d
        tan_cnt[r] += 1
    ring_tan = np.zeros(n_rings)
    for r in range(n_rings):
        ring_tan[r] = tan_sum[r] / tan_cnt[r] if tan_cnt[r] > 0 else np.nan
    return bins, low_h, low_d, ring_tan


@njit(cache=True, nogil=True)
def walk_slices(low_h, low_d, ring_tan, order, mode, sensor_height, max_slope, tol,
                ratio_min, dot_min, step_tol, reacquire_rise):
    """Label the lowest point of each bin along every vertical slice, nearest ring first.

    ``order`` lists the rings from the lowest beam upwards. For consecutive points A, B, C of a
    slice (C the current one), the step B -> C passes

    * ``mode`` 0 (Petrovskaya / Wojke): when the normalised dot product of AB and BC is at
      least ``dot_min`` and BC rises no steeper than ``max_slope``;
    * ``mode`` 1 (Choi): when the observed range step over the step expected on a flat
      surface (from the two rings' elevations and the height above the last ground point) is
      at least ``ratio_min``;

    and, in both modes, a step of at most ``step_tol`` in height always passes (range noise on
    flat ground). C is ground when its step passes and its height is within
    ``tol + max_slope * distance`` of the last ground point; so ground seen again behind an
    obstacle is recovered. Right after an obstacle that allowance is capped at
    ``tol + reacquire_rise``, so flat tops of obstacles (car hoods, roofs) are not taken for
    ground seen behind them.

    Returns level (R, C): the ground level for the bin's points.
    """
    n_rings, columns = low_h.shape
    level = np.zeros((n_rings, columns))
    for c in range(columns):
        g_h = 0.0  # last ground point: the sensor's foot on the assumed plane
        g_d = 0.0
        b_h = 0.0  # B: previous point of the slice
        b_d = 0.0
        b_r = -1
        a_h = 0.0  # A: the point before B
        a_d = -1.0
        after_obstacle = False
        for k in range(order.shape[0]):
            r = order[k]
            hh = low_h[r, c]
            if not math.isfinite(hh):
                level[r, c] = g_h
                continue
            dd = low_d[r, c]
            sx = dd - b_d
            sz = hh - b_h
            if mode == 0:
                q = 1.0
                if b_r >= 0 and a_d >= 0.0:
                    ax = b_d - a_d
                    az = b_h - a_h
                    na = math.sqrt(ax * ax + az * az)
                    nb = math.sqrt(sx * sx + sz * sz)
                    if na > 1e-6 and nb > 1e-6:
                        q = (ax * sx + az * sz) / (na * nb)
                rises = sz > max_slope * max(sx, 1e-3)
                ok = (q >= dot_min and not rises) or abs(sz) <= step_tol
            else:
                q = 1.0
                if b_r >= 0 and math.isfinite(ring_tan[r]) and math.isfinite(ring_tan[b_r]):
                    ta = -ring_tan[b_r]
                    tb = -ring_tan[r]
                    hs = sensor_height - g_h  # sensor above the last ground point
                    if ta > 1e-3 and tb > 1e-3 and hs > 0.1:
                        e = hs / tb - hs / ta
                        if e > 1e-3:
                            q = sx / e
                ok = q >= ratio_min or abs(sz) <= step_tol
            allow = tol + max_slope * max(dd - g_d, 0.0)
            if after_obstacle and allow > tol + reacquire_rise:
                allow = tol + reacquire_rise
            near = abs(hh - g_h) <= allow
            if ok and near:
                g_h = hh
                g_d = dd
                level[r, c] = hh
                after_obstacle = False
            else:
                level[r, c] = g_h
                after_obstacle = True
            a_h = b_h
            a_d = b_d if b_r >= 0 else -1.0
            b_h = hh
            b_d = dd
            b_r = r
    return level


@njit(cache=True, nogil=True)
def lbp_ground(unary, n_radial, n_sectors, weight, trunc, iterations):
    """Min-sum loopy belief propagation on the 4-connected polar grid (sectors wrap around).

    ``unary`` (cells, L): cost of each height label per cell. Pairwise cost
    ``weight * min(|li - li'|, trunc)`` (truncated linear), messages computed in O(L) with the
    distance-transform trick. Returns the label with the lowest belief per cell and the belief
    margin (second-best minus best belief, >= 0).
    """
    n_cells, n_lab = unary.shape
    # messages into cell c from its neighbour in direction k (0: inner, 1: outer, 2: cw, 3: ccw)
    msg = np.zeros((n_cells, 4, n_lab))
    new = np.zeros((n_cells, 4, n_lab))
    h = np.empty(n_lab)
    total = np.empty(n_lab)
    nb = np.empty(4, dtype=np.int64)
    rev = (1, 0, 3, 2)  # the direction under which c is seen from its neighbour
    for _ in range(iterations):
        for ri in range(n_radial):
            for s in range(n_sectors):
                c = ri * n_sectors + s
                nb[0] = (ri - 1) * n_sectors + s if ri > 0 else -1
                nb[1] = (ri + 1) * n_sectors + s if ri < n_radial - 1 else -1
                nb[2] = ri * n_sectors + (s + 1) % n_sectors
                nb[3] = ri * n_sectors + (s - 1) % n_sectors
                for li in range(n_lab):  # belief of c: unary plus every incoming message
                    total[li] = (unary[c, li] + msg[c, 0, li] + msg[c, 1, li] + msg[c, 2, li]
                                 + msg[c, 3, li])
                for k in range(4):
                    t = nb[k]
                    if t < 0:
                        continue
                    # message c -> t: min over labels of the belief without t's own message,
                    # plus the truncated-linear pairwise cost (distance transform)
                    for li in range(n_lab):
                        h[li] = total[li] - msg[c, k, li]
                    for li in range(1, n_lab):  # forward pass
                        if h[li - 1] + weight < h[li]:
                            h[li] = h[li - 1] + weight
                    for li in range(n_lab - 2, -1, -1):  # backward pass
                        if h[li + 1] + weight < h[li]:
                            h[li] = h[li + 1] + weight
                    mn = h[0]
                    for li in range(n_lab):
                        if h[li] < mn:
                            mn = h[li]
                    cap = mn + weight * trunc
                    for li in range(n_lab):
                        new[t, rev[k], li] = min(h[li], cap) - mn
        msg, new = new, msg  # synchronous update: swap the message buffers
    best = np.zeros(n_cells, dtype=np.int32)
    margin = np.zeros(n_cells)
    for c in range(n_cells):
        b0 = np.inf
        b1 = np.inf
        arg = 0
        for li in range(n_lab):
            v = unary[c, li] + msg[c, 0, li] + msg[c, 1, li] + msg[c, 2, li] + msg[c, 3, li]
            if v < b0:
                b1 = b0
                b0 = v
                arg = li
            elif v < b1:
                b1 = v
        best[c] = arg
        margin[c] = b1 - b0 if math.isfinite(b1) else 0.0
    return best, margin


@njit(cache=True, nogil=True)
def label_by_level(bins, h, level, default_level, point_tol, softness):
    """Per point: margin ``level[bin] + point_tol - h``; score = logistic(margin / softness),
    ground = margin >= 0. Points without a bin use ``default_level``."""
    n = h.shape[0]
    score = np.empty(n, dtype=np.float32)
    mask = np.empty(n, dtype=np.bool_)
    nb = level.shape[0]
    for i in range(n):
        b = bins[i]
        lv = level[b] if 0 <= b < nb else default_level
        m = lv + point_tol - np.float64(h[i])
        t = m / softness
        if t > 60.0:
            t = 60.0
        if t < -60.0:
            t = -60.0
        score[i] = 1.0 / (1.0 + math.exp(-t))
        mask[i] = m >= 0.0
    return score, mask


@njit(cache=True, nogil=True)
def mrf_unary(cnt, mn, mx, n_radial, n_sectors, r_step, labels, max_slope, obstacle_range,
              w_ground, w_obstacle, w_border, w_below):
    """Zhang et al.'s slope-based initial categories turned into unary costs per height label.

    Categories per cell: 0 unknown (no points), 1 probably ground (flat and continuing its
    inner neighbour within the slope limit), 2 probably obstacle (tall or steep), 3 probably
    obstacle border (flat, next to an obstacle cell). Costs (in label steps): ground and border
    pull the label to the cell's lowest point (``w_ground`` / ``w_border`` per step); an
    obstacle only prefers the lowest point weakly from below (``w_obstacle``); in every cell
    with points a ground level above the lowest point costs ``w_below`` per step (points
    cannot lie below the ground). Returns (unary (cells, L), category (cells,)).
    """
    n_cells = n_radial * n_sectors
    n_lab = labels.shape[0]
    step = labels[1] - labels[0] if n_lab > 1 else 1.0
    cat = np.zeros(n_cells, dtype=np.int8)
    for ri in range(n_radial):
        for s in range(n_sectors):
            c = ri * n_sectors + s
            if cnt[c] == 0:
                continue
            tall = mx[c] - mn[c] > obstacle_range
            steep = False
            if ri > 0:
                ci = (ri - 1) * n_sectors + s
                if cnt[ci] > 0 and mn[c] - mn[ci] > max_slope * r_step + 0.5 * obstacle_range:
                    steep = True
            cat[c] = 2 if (tall or steep) else 1
    for ri in range(n_radial):
        for s in range(n_sectors):
            c = ri * n_sectors + s
            if cat[c] != 1:
                continue
            for dr in (-1, 0, 1):
                for ds in (-1, 0, 1):
                    r2 = ri + dr
                    if r2 < 0 or r2 >= n_radial:
                        continue
                    c2 = r2 * n_sectors + (s + ds) % n_sectors
                    if cat[c2] == 2:
                        cat[c] = 3
    unary = np.zeros((n_cells, n_lab))
    for c in range(n_cells):
        k = cat[c]
        if k == 0:
            continue
        for li in range(n_lab):
            dl = (labels[li] - mn[c]) / step
            if k == 1:
                u = w_ground * abs(dl)
            elif k == 3:
                u = w_border * abs(dl)
            else:
                u = w_obstacle * max(-dl, 0.0)
            if dl > 1.0:
                u += w_below * (dl - 1.0)
            unary[c, li] = u
    return unary, cat
