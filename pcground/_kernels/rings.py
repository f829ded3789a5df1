"""Ring-recovery kernels."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def front_crossing_rings(xyz: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Ring id by counting front crossings in scan order (KITTI-ordered frames).

    The ring id of a point is the number of times the azimuth has gone from the quadrant
    [-90 deg, 0) into [0, 90 deg) before it. Invalid points take the current ring.

    Parameters
    ----------
    xyz : float32 (N, 3)
    valid : bool (N,)

    Returns
    -------
    int32 (N,)
    """
    n = xyz.shape[0]
    out = np.empty(n, dtype=np.int32)
    ring = np.int32(0)
    # whether the last valid point lay in [-90 deg, 0): False before the first one, so no
    # crossing there. The tests and the kept state are selects, not jumps (0.16 against
    # 0.20 ms per KITTI frame with the branches)
    prev_neg = False
    for i in range(n):
        v = valid[i]
        x = xyz[i, 0]
        y = xyz[i, 1]
        # atan2(y, x) in [0, 90 deg) <=> x > 0, y >= 0; in [-90 deg, 0) <=> x >= 0, y < 0
        ring += np.int32(v & (x > 0.0) & (y >= 0.0) & prev_neg)
        prev_neg = ((x >= 0.0) & (y < 0.0)) if v else prev_neg
        out[i] = ring
    return out


@njit(cache=True, nogil=True)
def ring_mean_slopes(xyz: np.ndarray, valid: np.ndarray, rings: np.ndarray, n: int,
                     stride: int) -> np.ndarray:
    """Per-ring mean of ``z / hypot(x, y)`` (the tangent of the elevation) over every
    ``stride``-th point (from the first) that is valid, has a ring in [0, ``n``) and lies more
    than 1 mm from the z axis; NaN for a ring without one. The sums run in float64 in point
    order, as ``numpy.bincount``'s with weights do.

    Parameters
    ----------
    xyz : float32 (N, 3); valid : bool (N,); rings : int32 (N,)
    n : int
        Rings.
    stride : int
        >= 1.

    Returns
    -------
    float64 (n,)
    """
    m = xyz.shape[0]
    if valid.shape[0] != m or rings.shape[0] != m:
        raise ValueError("ring mean slopes: valid flags or rings of another number of points")
    step = stride if stride > 1 else 1
    sums = np.empty(n, dtype=np.float64)
    sums[:] = 0.0
    counts = np.empty(n, dtype=np.int64)
    counts[:] = 0
    for i in range(0, m, step):
        r = rings[i]
        if valid[i] and r >= 0 and r < n:
            x = np.float64(xyz[i, 0])
            y = np.float64(xyz[i, 1])
            d = math.hypot(x, y)
            if d > 1e-3:
                sums[r] += np.float64(xyz[i, 2]) / d
                counts[r] += 1
    out = np.empty(n, dtype=np.float64)
    for k in range(n):
        out[k] = sums[k] / counts[k] if counts[k] > 0 else np.nan
    return out


@njit(cache=True, nogil=True)
def wrap_rings(xyz: np.ndarray, valid: np.ndarray, ref_cos: float, ref_sin: float,
               table: np.ndarray, n_beams: int
               ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Ring id by counting azimuth wraps in scan order: a new ring starts where the azimuth,
    measured from the reference direction ``(ref_cos, ref_sin)``, falls by more than half a
    turn from one valid point to the next. Unlike front crossings this needs no return near
    any particular direction (a ring may miss up to half a turn) and does not depend on the
    cloud's rotation about z when the reference is the scan's start. The azimuth is the
    "diamond angle" (monotonic in the angle, 0 to 4 per turn; no trigonometry). Invalid points
    take the current ring.

    With a non-empty ``table`` the same pass also maps every id through it, as
    :func:`pcground.autodetect._map_rings` does (a sensor tracked from frame to frame
    knows its table before the pass).

    Parameters
    ----------
    xyz : float32 (N, 3)
    valid : bool (N,)
    ref_cos, ref_sin : float
    table : int64 (M,)
        Ring id of each wrap count; empty: no mapping.
    n_beams : int
        Mapped ids outside [0, n_beams) become -1.

    Returns
    -------
    raw : int32 (N,)
        The wrap count of every point.
    mapped : int32 (N,) or (0,)
        ``table[raw]`` (-1 outside the table or [0, n_beams)); empty without a table.
    n_bad : int
        How many points were mapped to -1.
    counts : int64 (raw[-1] + 1,)
        Every ring's points (the invalid ones counted with the ring they take), counted as
        the pass goes (empty without points): the ring count and the splinter test of
        :func:`pcground.autodetect._wrap` without a search through ``raw``.
    """
    n = xyz.shape[0]
    m = table.shape[0]
    out = np.empty(n, dtype=np.int32)
    mapped = np.empty(n if m else 0, dtype=np.int32)
    bad = 0
    ring = 0
    # the previous point's rotated x, its |x| + |y| and whether its y < 0. The diamond angle
    # is 1 - x / s in [0, 2] where y >= 0 and 3 + x / s in [2, 4] where y < 0, so it can fall
    # by more than 2 only from a point with y < 0 to one with y >= 0: the two divisions are
    # made there only (the same expressions, so the same wraps)
    px = 0.0
    ps = 1.0
    pneg = False   # False before the first point: no wrap there
    t = _mapped_id(table, 0, n_beams)   # the current ring's mapped id (-1: none)
    # each ring's point count, stored when the next ring starts (at most one ring a point)
    counts = np.empty(n + 1, dtype=np.int64)
    first = 0   # the current ring's first point
    for i in range(n):
        if valid[i]:
            x0 = float(xyz[i, 0])
            y0 = float(xyz[i, 1])
            x = x0 * ref_cos + y0 * ref_sin
            y = y0 * ref_cos - x0 * ref_sin
            s = abs(x) + abs(y)
            if s > 0.0:
                neg = y < 0.0
                if pneg and not neg and (3.0 + px / ps) - (1.0 - x / s) > 2.0:
                    counts[ring] = i - first
                    first = i
                    ring += 1
                    t = _mapped_id(table, ring, n_beams)
                px = x
                ps = s
                pneg = neg
        out[i] = ring
        if m:
            mapped[i] = t
            bad += t < 0
    if n == 0:
        return out, mapped, bad, counts[:0]
    counts[ring] = n - first
    return out, mapped, bad, counts[:ring + 1]


@njit(cache=True, nogil=True)
def _mapped_id(table, ring, n_beams):
    """``table[ring]``, -1 outside the table or [0, n_beams)."""
    t = table[ring] if ring < table.shape[0] else -1
    return t if 0 <= t < n_beams else -1
