"""Pieces shared by the baselines: the sensor / mount part of every config and levelling."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcground.geometry import rotation_rpy
from pcground.methods import MethodConfig
from pcground.rings import rings_of as _rings_of
from pcground.sensors import SensorProfile, get_sensor


@dataclass(frozen=True)
class MountConfig(MethodConfig):
    """Sensor and mount fields common to every baseline.

    Attributes
    ----------
    sensor : str
        Sensor profile name (:func:`pcground.sensors.list_sensors`), default ``"HDL-64E"``.
    sensor_height : float or None
        Height of the sensor above the local ground, metres; ``None`` takes the profile's
        typical mount height (1.73 m for KITTI's HDL-64E).
    roll_deg, pitch_deg : float
        Mount rotation of the sensor relative to level, degrees (roll about x, pitch about y,
        right-handed). Points are levelled with ``R = Ry(pitch) @ Rx(roll)`` before any test.
    """

    sensor: str = "HDL-64E"
    sensor_height: float | None = None
    roll_deg: float = 0.0
    pitch_deg: float = 0.0

    def __post_init__(self) -> None:
        get_sensor(self.sensor)  # raises ValueError naming the valid profiles
        if self.sensor_height is not None:
            self._check_positive("sensor_height")
        self._check_finite("roll_deg", "pitch_deg")
        self._check("roll_deg", abs(self.roll_deg) < 45, "must be within +-45 degrees")
        self._check("pitch_deg", abs(self.pitch_deg) < 45, "must be within +-45 degrees")

    @property
    def profile(self) -> SensorProfile:
        """The sensor profile."""
        return get_sensor(self.sensor)

    @property
    def height(self) -> float:
        """Effective sensor height, metres."""
        return float(self.sensor_height if self.sensor_height is not None
                     else self.profile.mount_height)


def mount_rotation(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) float64 rotation taking sensor coordinates to the levelled frame."""
    return rotation_rpy(roll_deg, pitch_deg)


def levelled_xyz(xyz: np.ndarray, cfg: MountConfig) -> np.ndarray:
    """Points in the levelled sensor frame (float32, C-contiguous); no copy when level."""
    if cfg.roll_deg == 0 and cfg.pitch_deg == 0:
        return xyz
    rot = mount_rotation(cfg.roll_deg, cfg.pitch_deg).astype(np.float32)
    return np.ascontiguousarray(xyz @ rot.T)


@dataclass(frozen=True)
class LevelConfig(MountConfig):
    """Fields shared by the baselines that estimate a local ground level.

    Attributes
    ----------
    point_tol : float
        A point is ground when it lies at most this far above the local ground level, metres
        (default 0.2).
    softness : float
        Logistic scale of the score around that margin, metres (default 0.05).
    max_slope_deg : float
        Steepest ground the method accepts between neighbouring estimates, degrees
        (default 12).
    level_tol : float
        Height noise allowed between neighbouring ground estimates on top of the slope,
        metres (default 0.15).
    """

    point_tol: float = 0.2
    softness: float = 0.05
    max_slope_deg: float = 12.0
    level_tol: float = 0.15

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("point_tol", "softness", "level_tol")
        self._check_positive("max_slope_deg")
        self._check("max_slope_deg", self.max_slope_deg < 60, "must be < 60 degrees")

    @property
    def max_slope(self) -> float:
        """tan(max_slope_deg)."""
        return float(np.tan(np.radians(self.max_slope_deg)))


def heights(cloud, cfg: MountConfig) -> tuple[np.ndarray, np.ndarray]:
    """Levelled xyz (float32) and height above the assumed ground plane (float32)."""
    xyz = levelled_xyz(cloud.xyz, cfg)
    h = np.ascontiguousarray(xyz[:, 2] + np.float32(cfg.height))
    return xyz, h


def rings_of(cloud, cfg: MountConfig) -> np.ndarray:
    """Top-down ring ids of the cloud for this config's sensor (:func:`pcground.rings.rings_of`)."""
    return _rings_of(cloud, cfg.profile)
