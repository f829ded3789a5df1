"""Small geometric helpers shared by the methods, the simulator, training and evaluation.

Frame convention: x forward, y left, z up, metres, the sensor at the origin. A sensor mounted
with roll ``r`` (about x), pitch ``p`` (about y) and yaw ``y`` (about z) maps its points to the
levelled frame by ``Rz(y) @ Ry(p) @ Rx(r)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotation_rpy", "horizontal_range", "within_range"]


def rotation_rpy(roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0,
                 ) -> np.ndarray:
    """(3, 3) float64 rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, angles in degrees."""
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def horizontal_range(xyz: np.ndarray) -> np.ndarray:
    """Distance from the sensor's vertical axis, ``hypot(x, y)``, metres; (N,)."""
    xyz = np.asarray(xyz)
    return np.hypot(xyz[:, 0], xyz[:, 1])


def within_range(xyz: np.ndarray, max_range: float | None) -> np.ndarray:
    """Bool (N,): points whose horizontal range is at most ``max_range`` metres (all of them
    when ``max_range`` is None). The paper's "near" evaluation uses 60 m."""
    xyz = np.asarray(xyz)
    if max_range is None:
        return np.ones(xyz.shape[0], dtype=bool)
    return horizontal_range(xyz) <= max_range
