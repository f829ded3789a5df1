"""Pieces shared by the baselines: the sensor / mount part of every config and levelling."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcground.autodetect import SensorSetup, detect_setup
from pcground.geometry import rotation_rpy
from pcground.methods import MethodConfig
from pcground.sensors import get_sensor


@dataclass(frozen=True)
class MountConfig(MethodConfig):
    """Sensor and mount fields common to every baseline.

    Every field defaults to detection from the scan (:func:`pcground.autodetect.detect_setup`);
    a value given here always wins. What was used for a frame is in
    ``GroundResult.params["detected"]``.

    Attributes
    ----------
    sensor : str
        Sensor profile name (:func:`pcground.sensors.list_sensors`), or ``"auto"`` (default):
        beam count and angles detected from the ring field, the scan / firing order or the
        elevation histogram, matched to the built-in profiles or used as a custom profile.
    sensor_height : float or None
        Height of the sensor's optical centre above the local ground, metres (> 0); ``None``
        (default) fits the near ground plane. A cloud whose ground is at z = 0 (a vehicle or
        ground frame) needs nothing: the optical centre is detected.
    roll_deg, pitch_deg : float or None
        Mount rotation of the sensor relative to the ground, degrees (roll about x, pitch
        about y, right-handed); points are levelled with ``R = Ry(pitch) @ Rx(roll)`` before
        any test. ``None`` (default) takes them from the fitted ground plane; 0 keeps the
        sensor's own frame.
    """

    sensor: str = "auto"
    sensor_height: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.sensor, str) and self.sensor.lower() == "auto"):
            get_sensor(self.sensor)  # raises ValueError naming the valid profiles
        if self.sensor_height is not None:
            v = self.sensor_height
            self._check("sensor_height", isinstance(v, (int, float)) and not isinstance(v, bool)
                        and np.isfinite(v) and v > 0,
                        "must be a height above the ground > 0 metres, or None to detect it "
                        "(a cloud whose ground is at z = 0 needs None: the optical centre is "
                        "detected)")
        for name in ("roll_deg", "pitch_deg"):
            if getattr(self, name) is not None:
                self._check_finite(name)
                self._check(name, abs(getattr(self, name)) < 45, "must be within +-45 degrees")


def resolve_mount(cloud, cfg: MountConfig, timings: dict | None = None,
                  need_rings: bool = False) -> SensorSetup:
    """The frame's sensor, optical centre and mounting: the config's values, the rest
    detected (:func:`pcground.autodetect.detect_setup`)."""
    import time

    t0 = time.perf_counter()
    # returns the setup GroundSegmenter.segment resolved on the whole cloud (meta "_setup")
    setup = detect_setup(cloud, cfg.sensor, sensor_height=cfg.sensor_height,
                         roll_deg=cfg.roll_deg, pitch_deg=cfg.pitch_deg, need_rings=need_rings)
    if timings is not None and "detect" not in timings:
        timings["detect"] = (time.perf_counter() - t0) * 1e3
    return setup


def mount_rotation(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) float64 rotation taking sensor coordinates to the levelled frame."""
    return rotation_rpy(roll_deg, pitch_deg)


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


def heights(cloud, setup: SensorSetup) -> tuple[np.ndarray, np.ndarray]:
    """Levelled xyz (float32, optical centre at the origin) and height above the fitted
    ground plane (float32)."""
    xyz = setup.levelled_xyz(cloud.xyz)
    h = np.ascontiguousarray(xyz[:, 2] + np.float32(setup.height))
    return xyz, h
