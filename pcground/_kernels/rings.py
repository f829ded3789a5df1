"""Ring-recovery kernels."""

from __future__ import annotations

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
    ring = 0
    have_prev = False
    prev_neg = False
    for i in range(n):
        if valid[i]:
            x = xyz[i, 0]
            y = xyz[i, 1]
            # atan2(y, x) in [0, 90 deg) <=> x > 0, y >= 0; in [-90 deg, 0) <=> x >= 0, y < 0
            now_pos = x > 0.0 and y >= 0.0
            if have_prev and prev_neg and now_pos:
                ring += 1
            prev_neg = x >= 0.0 and y < 0.0
            have_prev = True
        out[i] = ring
    return out


@njit(cache=True, nogil=True)
def wrap_rings(xyz: np.ndarray, valid: np.ndarray, ref: float) -> np.ndarray:
    """Ring id by counting azimuth wraps in scan order: a new ring starts where the azimuth,
    measured from ``ref`` (radians) into [0, 2 pi), falls by more than pi from one valid point
    to the next. Unlike front crossings this needs no return near any particular direction (a
    ring may miss up to half a turn) and does not depend on the cloud's rotation about z when
    ``ref`` is the scan's start. Invalid points take the current ring.

    Parameters
    ----------
    xyz : float32 (N, 3)
    valid : bool (N,)
    ref : float

    Returns
    -------
    int32 (N,)
    """
    n = xyz.shape[0]
    out = np.empty(n, dtype=np.int32)
    two_pi = 2.0 * np.pi
    ring = 0
    have_prev = False
    prev = 0.0
    for i in range(n):
        if valid[i]:
            a = np.arctan2(float(xyz[i, 1]), float(xyz[i, 0])) - ref
            a = a - two_pi * np.floor(a / two_pi)
            if have_prev and prev - a > np.pi:
                ring += 1
            prev = a
            have_prev = True
        out[i] = ring
    return out
