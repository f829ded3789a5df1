"""Per-point height above a locally fitted ground surface (the CNN's refinement step)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _cell_of(x, y, r2_edges, n_sectors):
    """Cell of a point: radial bin by squared range, azimuth sector by the "diamond angle"
    (a monotonic stand-in for atan2 in [0, 4): one division, no trigonometry)."""
    d2 = x * x + y * y
    n_r = r2_edges.shape[0] - 1
    if not (d2 >= r2_edges[0] and d2 < r2_edges[n_r]):
        return -1
    k = 0
    while d2 >= r2_edges[k + 1]:
        k += 1
    if d2 == 0.0:
        return k * n_sectors
    if y >= 0.0:
        a = y / (x + y) if x >= 0.0 else 1.0 - x / (y - x)
    else:
        a = 2.0 - y / (-x - y) if x < 0.0 else 3.0 + x / (x - y)
    s = int(a * (n_sectors / 4.0))
    if s >= n_sectors:
        s = n_sectors - 1
    return k * n_sectors + s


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
    n_cells = (r_edges.shape[0] - 1) * n_sectors
    r2_edges = r_edges * np.abs(r_edges)
    cell = np.empty(n, dtype=np.int32)
    for i in range(n):
        cell[i] = _cell_of(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), r2_edges, n_sectors)
    # the fitting points, gathered once: the refits loop over them only
    idx = np.flatnonzero(ground & (cell >= 0))
    planes = np.zeros((n_cells, 3), dtype=np.float64)
    have = np.zeros(n_cells, dtype=np.bool_)
    for it in range(iterations + 1):
        # normal equations of z = a + b x + c y per cell
        s = np.zeros((n_cells, 10), dtype=np.float64)
        for j in range(idx.shape[0]):
            i = idx[j]
            k = cell[i]
            x = np.float64(xyz[i, 0])
            y = np.float64(xyz[i, 1])
            z = np.float64(xyz[i, 2])
            if it > 0:
                if not have[k]:
                    continue
                res = z - (planes[k, 0] + planes[k, 1] * x + planes[k, 2] * y)
                # asymmetric: what sits above the plane (objects) goes first, so a fit that
                # an object pulled up walks down to the ground over the iterations
                if res > inlier or res < -1.0:
                    continue
            s[k, 0] += 1.0
            s[k, 1] += x
            s[k, 2] += y
            s[k, 3] += x * x
            s[k, 4] += x * y
            s[k, 5] += y * y
            s[k, 6] += z
            s[k, 7] += x * z
            s[k, 8] += y * z
        for k in range(n_cells):
            m = s[k, 0]
            if m < min_points:
                have[k] = False
                continue
            # centred sums: solve the 2x2 slope system, then the offset
            mx = s[k, 1] / m
            my = s[k, 2] / m
            mz = s[k, 6] / m
            sxx = s[k, 3] - m * mx * mx
            sxy = s[k, 4] - m * mx * my
            syy = s[k, 5] - m * my * my
            sxz = s[k, 7] - m * mx * mz
            syz = s[k, 8] - m * my * mz
            det = sxx * syy - sxy * sxy
            if det > 1e-9 * (sxx * syy + 1e-12):
                b = (sxz * syy - syz * sxy) / det
                c = (syz * sxx - sxz * sxy) / det
            else:  # degenerate spread: a level plane
                b = 0.0
                c = 0.0
            planes[k, 0] = mz - b * mx - c * my
            planes[k, 1] = b
            planes[k, 2] = c
            have[k] = True
    out = np.empty(n, dtype=np.float32)
    for i in range(n):
        k = cell[i]
        if k < 0 or not have[k]:
            out[i] = np.float32(np.nan)
        else:
            out[i] = np.float32(np.float64(xyz[i, 2]) - (planes[k, 0] + planes[k, 1]
                                                          * np.float64(xyz[i, 0])
                                                          + planes[k, 2]
                                                          * np.float64(xyz[i, 1])))
    return out
