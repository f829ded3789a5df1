"""Sensor profiles of rotating multi-beam LiDARs.

A :class:`SensorProfile` describes the geometry the library needs: the beams' elevation angles
(top beam first), the horizontal resolution, the range limits and noise, the typical mount
height, and how the sensor numbers its rings natively. Built-in profiles are looked up by name
(case- and punctuation-insensitive) with :func:`get_sensor`; :func:`custom_sensor` makes one
from beam angles.

Built-in profiles (elevations are the manufacturers' nominal values; per-unit calibration
differs by a few tenths of a degree, which ring recovery absorbs):

=========  =====  ===============  ==========  ===================================
name       beams  elevation [deg]  mount [m]   notes
=========  =====  ===============  ==========  ===================================
HDL-64E    64     +2.0 ... -24.9   1.73        KITTI; 1/3 deg upper, ~1/2 deg lower
HDL-32E    32     +10.67 ... -30.67 1.84       nuScenes; native ring 0 = bottom beam
VLP-16     16     +15 ... -15      1.0         2 deg spacing
VLP-32C    32     +15 ... -25      1.5         non-uniform, dense near the horizon
OS1-64     64     +22.5 ... -22.5  1.5         Ouster OS1 (rev. 6 and later), uniform
OS-128     128    +22.5 ... -22.5  1.5         Ouster OS1-128, uniform
OS1-32     32     +22.5 ... -22.5  1.5         uniform
OS1-64-G1  64     +16.6 ... -16.6  1.5         first-generation OS1-64 (RELLIS-3D)
OS0-32/64  32/64  +45 ... -45      1.0         Ouster OS0, uniform
OS0-128    128    +45 ... -45      1.0
OS2-32/64  32/64  +11.25 ... -11.25 2.0        Ouster OS2, uniform
OS2-128    128    +11.25 ... -11.25 2.0
VLS-128    128    +15 ... -25      1.9         Alpha Prime; uniform approximation of the
                                               non-uniform fan
=========  =====  ===============  ==========  ===================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SensorProfile", "get_sensor", "custom_sensor", "list_sensors", "SensorLike"]


@dataclass(frozen=True)
class SensorProfile:
    """Geometry of a rotating multi-beam LiDAR.

    Attributes
    ----------
    name : str
        Profile name.
    elevation_deg : tuple of float
        Beam elevation angles in degrees, **top beam first** (strictly decreasing). Ring ``r``
        in pcground's own numbering is ``elevation_deg[r]``.
    mount_height : float
        Typical height of the optical centre above the ground, metres.
    azimuth_resolution_deg : float
        Horizontal angle between consecutive firings of one beam, degrees.
    min_range, max_range : float
        Valid range interval, metres.
    range_noise : float
        1-sigma range noise, metres.
    intensity_scale : float
        Largest raw intensity value the sensor reports; dividing by it gives [0, 1].
    native_ring_order : {"top_down", "bottom_up"}
        How the sensor's driver numbers rings: ``"top_down"`` when its ring 0 is the top beam
        (pcground's convention), ``"bottom_up"`` when ring 0 is the lowest beam.
    dropout : float
        Probability that a return is missing on a surface in range (used by the simulator).
    """

    name: str
    elevation_deg: tuple[float, ...]
    mount_height: float = 1.73
    azimuth_resolution_deg: float = 0.2
    min_range: float = 0.9
    max_range: float = 120.0
    range_noise: float = 0.02
    intensity_scale: float = 1.0
    native_ring_order: str = "top_down"
    dropout: float = 0.02
    aliases: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        el = np.asarray(self.elevation_deg, dtype=np.float64)
        if el.ndim != 1 or el.size < 1:
            raise ValueError("elevation_deg must be a non-empty sequence of angles")
        if not np.isfinite(el).all():
            raise ValueError("elevation_deg contains NaN or inf")
        if el.size > 1 and not np.all(np.diff(el) < 0):
            raise ValueError("elevation_deg must be strictly decreasing (top beam first)")
        if np.abs(el).max() >= 90:
            raise ValueError("elevation angles must lie strictly between -90 and 90 degrees")
        for attr in ("mount_height", "azimuth_resolution_deg", "max_range", "range_noise",
                     "intensity_scale"):
            v = getattr(self, attr)
            if not np.isfinite(v) or v < 0 or (attr != "range_noise" and v == 0):
                raise ValueError(f"{attr} must be a positive finite number, got {v!r}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("need 0 <= min_range < max_range")
        if self.native_ring_order not in ("top_down", "bottom_up"):
            raise ValueError("native_ring_order must be 'top_down' or 'bottom_up'")
        if not 0 <= self.dropout < 1:
            raise ValueError("dropout must be in [0, 1)")
        object.__setattr__(self, "elevation_deg", tuple(float(v) for v in el))

    @property
    def n_beams(self) -> int:
        """Number of beams (rings)."""
        return len(self.elevation_deg)

    @property
    def elevation_rad(self) -> np.ndarray:
        """(n_beams,) float64 beam elevations in radians, top first."""
        return np.radians(np.asarray(self.elevation_deg, dtype=np.float64))

    @property
    def points_per_ring(self) -> int:
        """Firings of one beam per revolution."""
        return int(round(360.0 / self.azimuth_resolution_deg))

    def to_native_rings(self, rings: np.ndarray) -> np.ndarray:
        """Convert pcground ring ids (top = 0) to the sensor's native numbering."""
        rings = np.asarray(rings)
        if self.native_ring_order == "top_down":
            return rings.copy()
        return (self.n_beams - 1 - rings).astype(rings.dtype)

    def from_native_rings(self, rings: np.ndarray) -> np.ndarray:
        """Convert the sensor's native ring ids to pcground's numbering (top = 0)."""
        return self.to_native_rings(rings)  # the mapping is its own inverse

    def to_dict(self) -> dict:
        """JSON-friendly description."""
        return {
            "name": self.name,
            "n_beams": self.n_beams,
            "elevation_deg": list(self.elevation_deg),
            "mount_height": self.mount_height,
            "azimuth_resolution_deg": self.azimuth_resolution_deg,
            "min_range": self.min_range,
            "max_range": self.max_range,
            "range_noise": self.range_noise,
            "intensity_scale": self.intensity_scale,
            "native_ring_order": self.native_ring_order,
        }


def _hdl64e() -> tuple[float, ...]:
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.9, 32)
    return tuple(np.concatenate([upper, lower]))


_VLP32C = (
    15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333,
    -0.667, -1.0, -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667,
    -5.333, -6.148, -7.254, -8.843, -11.31, -15.639, -25.0,
)

_BUILTIN: dict[str, SensorProfile] = {}


def _add(p: SensorProfile) -> None:
    for key in (p.name, *p.aliases):
        _BUILTIN[_norm(key)] = p


def _norm(name: str) -> str:
    return re.sub(r"[^a-z0-9]", "", name.lower())


_add(SensorProfile("HDL-64E", _hdl64e(), mount_height=1.73, azimuth_resolution_deg=0.1728,
                   min_range=2.5, max_range=120.0, range_noise=0.02,
                   aliases=("kitti", "hdl64")))
_add(SensorProfile("HDL-32E", tuple(np.linspace(10.67, -30.67, 32)), mount_height=1.84,
                   azimuth_resolution_deg=0.1728, min_range=1.0, max_range=100.0,
                   intensity_scale=255.0, native_ring_order="bottom_up",
                   aliases=("nuscenes", "hdl32")))
_add(SensorProfile("VLP-16", tuple(np.linspace(15.0, -15.0, 16)), mount_height=1.0,
                   azimuth_resolution_deg=0.2, min_range=0.5, max_range=100.0,
                   intensity_scale=255.0, native_ring_order="bottom_up",
                   aliases=("puck", "vlp16")))
_add(SensorProfile("VLP-32C", _VLP32C, mount_height=1.5, azimuth_resolution_deg=0.2,
                   min_range=1.0, max_range=200.0, intensity_scale=255.0,
                   native_ring_order="bottom_up", aliases=("vlp32", "rellis")))
_add(SensorProfile("OS1-64", tuple(np.linspace(22.5, -22.5, 64)), mount_height=1.5,
                   azimuth_resolution_deg=360 / 1024, min_range=0.5, max_range=120.0,
                   range_noise=0.03, intensity_scale=255.0, aliases=("ouster64",)))
_add(SensorProfile("OS-128", tuple(np.linspace(22.5, -22.5, 128)), mount_height=1.5,
                   azimuth_resolution_deg=360 / 2048, min_range=0.5, max_range=120.0,
                   range_noise=0.03, intensity_scale=255.0, aliases=("OS1-128", "ouster128")))


def _ouster(name: str, beams: int, half_fov: float, mount: float, *aliases: str) -> None:
    _add(SensorProfile(name, tuple(np.linspace(half_fov, -half_fov, beams)),
                       mount_height=mount, azimuth_resolution_deg=360 / 1024, min_range=0.3,
                       max_range=200.0 if half_fov < 12 else 120.0, range_noise=0.03,
                       intensity_scale=255.0, aliases=aliases))


_ouster("OS1-32", 32, 22.5, 1.5, "ouster32")
_ouster("OS1-64-G1", 64, 16.6, 1.5, "os1-64-gen1", "rellis-os1")
_ouster("OS0-32", 32, 45.0, 1.0)
_ouster("OS0-64", 64, 45.0, 1.0)
_ouster("OS0-128", 128, 45.0, 1.0)
_ouster("OS2-32", 32, 11.25, 2.0)
_ouster("OS2-64", 64, 11.25, 2.0)
_ouster("OS2-128", 128, 11.25, 2.0)
_add(SensorProfile("VLS-128", tuple(np.linspace(15.0, -25.0, 128)), mount_height=1.9,
                   azimuth_resolution_deg=0.2, min_range=1.0, max_range=245.0,
                   intensity_scale=255.0, native_ring_order="bottom_up",
                   aliases=("alpha-prime", "vls128")))

SensorLike = "str | SensorProfile"


def list_sensors() -> list[str]:
    """Names of the built-in profiles."""
    return sorted({p.name for p in _BUILTIN.values()})


def get_sensor(sensor: str | SensorProfile) -> SensorProfile:
    """Return a profile by name (or the profile itself).

    Raises
    ------
    ValueError
        For an unknown name; the message lists the built-in profiles.
    """
    if isinstance(sensor, SensorProfile):
        return sensor
    if not isinstance(sensor, str):
        raise TypeError(f"sensor must be a name or a SensorProfile, got {type(sensor).__name__}")
    try:
        return _BUILTIN[_norm(sensor)]
    except KeyError:
        raise ValueError(
            f"unknown sensor {sensor!r}; built-in profiles: {', '.join(list_sensors())} "
            "(or pass pcground.sensors.custom_sensor(...))"
        ) from None


def custom_sensor(
    name: str,
    elevation_deg: np.ndarray | list[float] | tuple[float, ...],
    **kwargs,
) -> SensorProfile:
    """Make a profile from beam elevations in any order (sorted top first).

    Parameters
    ----------
    name : str
        Profile name.
    elevation_deg : array_like of float
        Beam elevations in degrees; duplicates are rejected.
    **kwargs
        Any other :class:`SensorProfile` field.
    """
    el = np.asarray(elevation_deg, dtype=np.float64).ravel()
    if el.size == 0:
        raise ValueError("a sensor needs at least one beam")
    order = np.sort(el)[::-1]
    if np.any(np.diff(order) == 0):
        raise ValueError("duplicate beam elevation angles")
    return SensorProfile(name, tuple(order), **kwargs)
