"""The paper's semi-automatic annotation: flooding labels along rings from seed points."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def ring_order(rings, azimuth, valid, n_rings):
    """Points of each ring sorted by azimuth.

    Returns (order int64 (M,): valid point indices grouped by ring, azimuth ascending;
    start int64 (n_rings + 1,): ring r occupies order[start[r]:start[r + 1]];
    pos int64 (N,): position of each point in ``order``, -1 for invalid points or rings
    outside [0, n_rings)).
    """
    n = rings.shape[0]
    counts = np.zeros(n_rings + 1, dtype=np.int64)
    for i in range(n):
        r = rings[i]
        if valid[i] and 0 <= r < n_rings:
            counts[r + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    order = np.empty(start[-1], dtype=np.int64)
    for i in range(n):
        r = rings[i]
        if valid[i] and 0 <= r < n_rings:
            order[fill[r]] = i
            fill[r] += 1
    for r in range(n_rings):
        a, b = start[r], start[r + 1]
        if b - a > 1:
            seg = order[a:b]
            idx = np.argsort(azimuth[seg], kind="mergesort")
            order[a:b] = seg[idx]
    pos = np.full(n, -1, dtype=np.int64)
    for k in range(order.shape[0]):
        pos[order[k]] = k
    return order, start, pos


@njit(cache=True, nogil=True)
def flood_rings(xyz, rings, order, start, pos, seeds, labels, value, t1, t2, max_gap):
    """Flood ``value`` along the ring of every seed, in both directions (circularly).

    The flood sets the seed and walks to the neighbouring points along the ring; it stops
    before the breakpoint -- the first point whose height differs from the previous point's by
    more than ``t1`` or from the seed's by more than ``t2``, or that lies more than ``max_gap``
    (3-D) from the previous point -- and at points that already carry ``value``. ``labels``
    (int8) is modified in place; returns the number of points changed.
    """
    changed = 0
    n = labels.shape[0]
    for s in range(seeds.shape[0]):
        i0 = seeds[s]
        if i0 < 0 or i0 >= n:
            continue
        p0 = pos[i0]
        if p0 < 0:
            continue
        r = rings[i0]
        a = start[r]
        m = start[r + 1] - a
        if labels[i0] != value:
            labels[i0] = value
            changed += 1
        zs = xyz[i0, 2]
        for direction in (1, -1):
            prev = i0
            k = p0 - a
            for _ in range(m - 1):
                k = (k + direction) % m
                j = order[a + k]
                if labels[j] == value:
                    break
                dz_prev = abs(xyz[j, 2] - xyz[prev, 2])
                dz_seed = abs(xyz[j, 2] - zs)
                dx = xyz[j, 0] - xyz[prev, 0]
                dy = xyz[j, 1] - xyz[prev, 1]
                gap = math.sqrt(dx * dx + dy * dy + dz_prev * dz_prev)
                if dz_prev > t1 or dz_seed > t2 or gap > max_gap:
                    break
                labels[j] = value
                changed += 1
                prev = j
    return changed
