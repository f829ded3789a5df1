"""``sensor="auto"``: the sensor, its optical centre and its mounting, detected from the scan.

Every method resolves its sensor fields through :func:`detect_setup`, which returns a
:class:`SensorSetup`. Each field is either given by the user (it always wins) or detected:

1. **Beam structure** (:func:`beam_structure`): rings from the cloud's ``ring`` field, from an
   organised cloud's rows, from KITTI scan order (azimuth wraps from the scan's start), or from
   firing order
   (point ``i`` from laser ``i % n``, for the beam counts that divide the cloud); each
   candidate must fit one cone per ring (the median spread of a ring's elevation angles at
   most :data:`CONE_TOLERANCE_DEG`). None of these needs the beam angles.
2. **Optical centre** (:func:`optical_centre`): where the cones meet. With rings, a
   least-squares fit of ``z_i = z0 + d_i tan(e_r)`` (one slope per ring, one shared
   intercept) over the points beyond 4 m; without, the centre that makes the elevation
   histogram of the points off the ground plane sharpest (on the z axis, or off it where
   that is clearly sharper: a vehicle frame whose origin is not the sensor's). A cloud in a
   vehicle or ground
   frame (the ground at z = 0) has its optical centre at ``z0`` ~ the mount height; offsets
   under :data:`ORIGIN_DEADBAND` (KITTI's HDL-64E lasers sit 0.19 m above its frame origin,
   an Ouster's 0.036 m) count as 0.
3. **Beam angles and profile**: each ring's median elevation seen from the optical centre
   (rings renumbered top beam = 0 by those angles, whatever the source's numbering); without
   any ring structure, the peaks of the elevation histogram. The angles are matched to the
   built-in profiles of that beam count (median difference at most
   :data:`PROFILE_MATCH_DEG`); otherwise they make a custom profile (``custom-<n>``).
4. **Mounting** (:func:`fit_ground_plane`): a robust plane fit of the near ground (2-25 m):
   the second-lowest point of every polar cell seeds a RANSAC over near-horizontal planes
   (no more than 20 deg), the largest plane with the fewest seeds far below it wins, and two
   least-squares refits on all points within 0.2 and 0.1 m follow. Its distance to the optical
   centre is the sensor height, its normal gives roll and pitch.
5. **Intensity**: the scale :func:`pcground.as_cloud` divided out (``meta["intensity_scale"]``,
   the rule of :func:`pcground.cloud.intensity_scale`).

Where detection fails (no plane found, too few points), :class:`DetectionError` (a
``ValueError``) names what could not be detected and the parameter that sets it.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .cloud import Cloud, as_cloud
from .geometry import rotation_rpy
from .runtime import run_beside
from .sensors import SensorProfile, custom_sensor, get_sensor, list_sensors

__all__ = ["SensorSetup", "SetupTracker", "DetectionError", "detect_setup", "beam_structure",
           "optical_centre", "fit_ground_plane", "match_profile",
           "roll_pitch_of_normal", "detected_rings", "start_plane_fit",
           "AUTO", "CONE_TOLERANCE_DEG", "PROFILE_MATCH_DEG", "ORIGIN_DEADBAND"]

log = logging.getLogger(__name__)

#: The value of ``sensor`` that asks for detection.
AUTO = "auto"
#: Largest median spread (degrees) of a ring's elevation angles for a ring structure to count.
CONE_TOLERANCE_DEG = 0.35
#: Largest median difference (degrees) between measured beam angles and a built-in profile.
PROFILE_MATCH_DEG = 0.8
#: Optical-centre offsets below this (metres) are taken as 0: the sensor's own frame (KITTI's
#: HDL-64E cones meet 0.19 m above its frame origin, Ouster's 0.036 m).
ORIGIN_DEADBAND = 0.25
#: Beam counts tried for firing-order clouds.
FIRING_BEAMS = (16, 32, 64, 128, 40, 24)
#: Points used by the cone fits and the plane fit at most (a stride subsample beyond).
_FIT_POINTS = 8000
_PLANE_POINTS = 6000
#: Points that check a frame against the sensor a :class:`SetupTracker` remembers (its ring
#: structure's medians and spread; about 30 per ring of an HDL-64E).
_TRACK_POINTS = 2000


class DetectionError(ValueError):
    """A sensor property could not be detected from the scan; the message names the parameter
    to set instead."""


@dataclass(frozen=True, eq=False)
class SensorSetup:
    """The resolved sensor of one scan.

    Attributes
    ----------
    sensor : SensorProfile
        The profile (a built-in one or ``custom-<n>`` from the measured beam angles).
    origin_z : float
        z of the optical centre in the cloud's frame, metres (0: the sensor at the origin).
    height : float
        Height of the optical centre above the fitted ground plane, metres.
    roll_deg, pitch_deg : float
        Mount rotation: the points are levelled with ``Ry(pitch) @ Rx(roll)`` (see
        :func:`pcground.geometry.rotation_rpy`) after moving the optical centre to the origin.
    intensity_scale : float
        The divisor :func:`pcground.as_cloud` applied to the intensity (1: none).
    rings : ndarray, int32, (N,) or None
        Top-down ring id of every point (None when not computed).
    sources : dict of str to str
        For each of ``sensor``, ``rings``, ``origin_z``, ``height``, ``roll_deg``,
        ``pitch_deg``: ``"given"`` or how it was detected.
    details : dict
        Diagnostics (beam count, plane inliers, match error ...).
    """

    sensor: SensorProfile
    origin_z: float = 0.0
    height: float = 1.73
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    intensity_scale: float = 1.0
    rings: np.ndarray | None = field(default=None, repr=False)
    sources: dict[str, str] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)
    yaw_deg: float = 0.0
    origin_xy: tuple[float, float] = (0.0, 0.0)

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 optical centre in the cloud's frame, metres (``origin_xy`` is non-zero
        only for a cloud whose beam cones are tilted against its z axis)."""
        return np.array([self.origin_xy[0], self.origin_xy[1], self.origin_z])

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 rotation into the levelled frame, ``Rz(-yaw) @ Ry(pitch) @ Rx(roll)``:
        levelling, then the scan's start azimuth (``yaw_deg``) turned to straight ahead, so that
        grids and slices over azimuth do not move when the cloud is rotated about z."""
        return self._rotation(turn=True)

    def _rotation(self, turn: bool) -> np.ndarray:
        level = rotation_rpy(self.roll_deg, self.pitch_deg)
        return rotation_rpy(0.0, 0.0, -self.yaw_deg) @ level if turn else level

    @property
    def is_level(self) -> bool:
        """True when the points need no rotation and no shift."""
        return (self.roll_deg == 0 and self.pitch_deg == 0 and self.origin_z == 0
                and self.yaw_deg == 0 and self.origin_xy == (0.0, 0.0))

    def sensor_xyz(self, xyz: np.ndarray) -> np.ndarray:
        """Points with the optical centre at the origin (float32 (N, 3); no copy when 0)."""
        if self.origin_z == 0 and self.origin_xy == (0.0, 0.0):
            return xyz
        return np.ascontiguousarray(xyz - self.origin.astype(np.float32))

    def levelled_xyz(self, xyz: np.ndarray, turn: bool = True,
                     ground_below: float | None = None) -> np.ndarray:
        """Points in the levelled sensor frame: optical centre at the origin, the fitted
        ground plane horizontal at ``z = -height``, and (``turn``) the scan's start azimuth
        straight ahead; ``turn=False`` keeps the cloud's own heading. ``ground_below`` (metres)
        shifts the points up or down so that the ground lies that far below the sensor
        instead (what a method configured for another mounting expects). Float32,
        C-contiguous."""
        p = self.sensor_xyz(xyz)
        if self.roll_deg or self.pitch_deg or (turn and self.yaw_deg):
            p = p @ self._rotation(turn).astype(np.float32).T
        if ground_below is not None:
            p = p + np.float32([0.0, 0.0, self.height - float(ground_below)])
        return np.ascontiguousarray(p, dtype=np.float32)

    def subset(self, index: np.ndarray) -> SensorSetup:
        """The same setup for the points ``index`` selects (rings follow)."""
        rings = None if self.rings is None else np.ascontiguousarray(self.rings[index])
        return SensorSetup(self.sensor, self.origin_z, self.height, self.roll_deg,
                           self.pitch_deg, self.intensity_scale, rings, dict(self.sources),
                           dict(self.details), self.yaw_deg, self.origin_xy)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly description (what goes into ``GroundResult.params["detected"]``)."""
        return {
            "sensor": self.sensor.name,
            "n_beams": self.sensor.n_beams,
            "origin_z": round(float(self.origin_z), 4),
            **({"origin_xy": [round(float(v), 4) for v in self.origin_xy]}
               if self.origin_xy != (0.0, 0.0) else {}),
            "sensor_height": round(float(self.height), 4),
            "roll_deg": round(float(self.roll_deg), 3),
            "pitch_deg": round(float(self.pitch_deg), 3),
            "yaw_deg": round(float(self.yaw_deg), 3),
            "intensity_scale": float(self.intensity_scale),
            "sources": dict(self.sources),
            **({"elevation_deg": [round(v, 3) for v in self.sensor.elevation_deg]}
               if self.sources.get("sensor", "").startswith("custom") else {}),
            **{k: v for k, v in self.details.items() if isinstance(v, (int, float, str))},
        }


# --------------------------------------------------------------------------------------------
# beam structure and optical centre

def _subsample(idx: np.ndarray, n: int) -> np.ndarray:
    if idx.size <= n:
        return idx
    return idx[:: int(np.ceil(idx.size / n))]


def _stride(n_points: int, n: int) -> int:
    """The stride of :func:`_strided` through ``n_points`` points for about ``n``: coprime
    with 2, 3 and 5."""
    step = max(1, n_points // (2 * n))
    while step > 1 and (step % 2 == 0 or step % 3 == 0 or step % 5 == 0):
        step += 1
    return step


def _strided(xyz: np.ndarray, valid: np.ndarray, r_min: float, r_max: float, n: int,
             ) -> np.ndarray:
    """Indices of about ``n`` valid points with horizontal range in [r_min, r_max]: a stride
    through the cloud (coprime with every beam count of :data:`FIRING_BEAMS`, so every laser
    is sampled) filtered in one kernel pass."""
    from ._kernels import kernel_or_form

    near_sample = kernel_or_form("mount", "near_sample")   # numpy while a helper compiles it

    step = _stride(xyz.shape[0], n)
    idx = near_sample(xyz, valid, step, float(r_min), float(r_max))
    if idx.size < n // 4 and step > 1:  # sparse in that ring: look at every point
        idx = near_sample(xyz, valid, 1, float(r_min), float(r_max))
    return _subsample(idx, n)


def _cone_fit(d: np.ndarray, z: np.ndarray, r: np.ndarray, n: int) -> float:
    """z0 of the shared-intercept fit ``z = z0 + d * t_r`` (one slope per ring)."""
    cnt = np.bincount(r, minlength=n).astype(np.float64)
    sd = np.bincount(r, d, minlength=n)
    ok = cnt >= 5
    sdd = np.where(ok, np.bincount(r, d * d, minlength=n), 1.0)
    num = (np.bincount(r, z, minlength=n) - np.bincount(r, d * z, minlength=n) * sd / sdd)[ok]
    den = (cnt - sd * sd / sdd)[ok].sum()
    return float(num.sum() / den) if den > 1e-6 else 0.0


@dataclass
class _Structure:
    rings: np.ndarray  # (N,) raw ring ids (any numbering)
    n: int
    source: str
    z0: float  # where the cones meet (z in the cloud's frame)
    medians: np.ndarray  # (n,) median elevation per raw ring, degrees, seen from z0
    spread: float
    ordered: bool  # raw ids follow the elevation order (one way or the other)
    tilt: tuple[float, float] = (0.0, 0.0)  # dz/dx, dz/dy of the cones' axis in the cloud
    # the rings already mapped through the tracked sensor's table, whose structure this is:
    # (ids, count of -1 ids)
    mapped: tuple[np.ndarray, int] | None = None


def _score_structure(xyz: np.ndarray, fit_idx: np.ndarray, rings: np.ndarray, n: int,
                     source: str, ordered: bool) -> _Structure | None:
    if n < 2:
        return None
    r = rings[fit_idx]
    ok = (r >= 0) & (r < n)
    if int(ok.sum()) < 10 * n:
        return None
    idx, r = fit_idx[ok], r[ok]
    z0, gx, gy = _tilted_cone_fit(xyz, idx, rings, n)
    med, spread, _, _ = _ring_medians(xyz, idx, r, n, z0, (gx, gy))
    return _Structure(rings, n, source, z0, med, spread, ordered, (gx, gy))


#: No remembered medians (:func:`_ring_medians`).
_NO_MEDIANS = np.zeros(0, np.float64)


def _ring_medians(xyz: np.ndarray, idx: np.ndarray, r: np.ndarray, n: int, z0: float,
                  tilt: tuple[float, float], ref: np.ndarray = _NO_MEDIANS,
                  ) -> tuple[np.ndarray, float, int, float]:
    """Median elevation of each of the ``n`` rings (``r``: the ring of each point ``idx``)
    seen from the apex ``z0`` of cones tilted by ``tilt``, and the structure's spread, in one
    pass (its numpy reference: tests/test_autodetect.py); against a remembered frame's
    medians ``ref`` (float64 (n,)) also the rings finite in both and the median |difference|
    over them (NaN where none: a tracked sensor's check, without numpy steps of its own)."""
    from ._kernels import kernel_or_form, kernels

    el = kernels("mount", "cone_elevations")(xyz, np.ascontiguousarray(idx, dtype=np.int64),
                                             float(z0), float(tilt[0]), float(tilt[1]))
    # (numpy while a kernel helper compiles it)
    med, spread, n_both, diff = kernel_or_form("mount", "ring_medians_spread")(
        el, np.ascontiguousarray(r, dtype=np.int64), int(n), 3, ref)
    return med, float(spread), int(n_both), float(diff)


def _organised_rows(c: Cloud) -> np.ndarray | None:
    """Row of every point of an organised cloud (``meta`` width x height, two rows or more),
    int32, or None."""
    w, h = c.meta.get("width"), c.meta.get("height")
    if not (w and h and int(w) * int(h) == len(c) and int(h) >= 2):
        return None
    return (np.arange(len(c), dtype=np.int64) // int(w)).astype(np.int32)


def _scan_start(xyz: np.ndarray, valid: np.ndarray) -> float:
    """Where scan-order rings are cut: the first valid point's azimuth less 0.3 deg, radians
    (a cloud rotated about z keeps its rings)."""
    first = _first_valid(valid)
    return float(np.arctan2(xyz[first, 1], xyz[first, 0])) - np.radians(0.3)


def _first_valid(valid: np.ndarray) -> int:
    """Index of the first True of ``valid`` (0 when none), as ``np.argmax``, without its pass
    over the array where the first point is valid."""
    return 0 if valid.size == 0 or valid[0] else int(np.argmax(valid))


def _median_small(v: np.ndarray) -> float:
    """``np.median`` of a short array (a ring count's worth), without its overhead."""
    s = np.sort(v, axis=None)
    n = s.size
    if n == 0:
        return float("nan")
    h = n // 2
    return float(s[h]) if n % 2 else float((s[h - 1] + s[h]) / 2)


def _wrap(xyz: np.ndarray, valid: np.ndarray, ref: float, table: np.ndarray | None = None,
          n_beams: int = 0) -> tuple[np.ndarray, int, bool, tuple[np.ndarray, int] | None]:
    """Scan-order ring of every point, cut across the direction ``ref`` (radians); the ring
    count; whether a ring is a splinter (under 5 % of the median ring's points: a stray
    point); with ``table`` (int64), the rings mapped through it in the same pass, as
    :func:`_rings_from_structure` maps them (``(ids, count of -1 ids)``), else None."""
    from ._kernels import kernel_or_form

    tab = (np.zeros(0, np.int64) if table is None
           else np.ascontiguousarray(table, dtype=np.int64))
    # each ring's points counted by the pass itself, as each ring ends (numpy while a kernel
    # helper compiles it)
    scan, top, n_bad, counts = kernel_or_form("rings", "wrap_rings")(
        np.ascontiguousarray(xyz), np.ascontiguousarray(valid), math.cos(ref), math.sin(ref),
        tab, int(n_beams))
    n_scan = counts.shape[0]
    return (scan, n_scan, bool(n_scan and counts.min() < 0.05 * _median_small(counts)),
            (top, int(n_bad)) if table is not None else None)


def _tilted_cone_system(xyz: np.ndarray, idx: np.ndarray, rings: np.ndarray, n: int,
                       min_count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 3 x 3 normal equations of ``z = z0 + gx x + gy y + t_r d`` over the points ``idx``
    (ring ids ``rings[idx]`` in [0, n); ``d`` the horizontal range), the ring slopes ``t_r``
    eliminated in closed form; rings with fewer than ``min_count`` points, or with all their
    points at ``d = 0``, do not count.

    numpy, not a kernel: a detection computes it once per sensor (a tracked sensor's frames
    skip it), so numba's compile of it (0.6-0.8 s) would be all of its cost, on a first
    call's path. Each point's terms are float32 products (the points' precision); every sum
    is the float64 sum in point order (``np.bincount``) and ring order (``np.cumsum``), the
    order of the loop it replaces.

    Parameters
    ----------
    xyz : float32 (N, 3)
    idx : int (M,)
        The points taken.
    rings : int (N,)
        Ring id of every point; ids outside [0, n) are left out.
    n : int
        Ring count.
    min_count : int

    Returns
    -------
    m : float64 (3, 3)
    b : float64 (3,)
        ``m @ (z0, gx, gy) = b``.
    counts : float64 (n,)
        Points of each ring taken.
    """
    idx = np.asarray(idx)
    r = np.asarray(rings)[idx]
    ok = (r >= 0) & (r < n)
    r = r[ok].astype(np.intp)
    # the terms in float32, the points' precision, as the kernel this replaces took them
    p = np.asarray(xyz)[idx[ok]].astype(np.float32)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    d = np.sqrt(x * x + y * y)

    def per_ring(w: np.ndarray) -> np.ndarray:
        return np.bincount(r, weights=w.astype(np.float64), minlength=n)[:n]

    counts = np.bincount(r, minlength=n)[:n].astype(np.float64)
    sdd = per_ring(d * d)
    keep = (counts >= min_count) & (sdd > 0.0)   # (all at d = 0: no slope to eliminate)
    s = sdd[keep]
    ad = np.stack([per_ring(d)[keep], per_ring(x * d)[keep], per_ring(y * d)[keep]])
    zd = per_ring(z * d)[keep]
    az = np.stack([per_ring(z)[keep], per_ring(x * z)[keep], per_ring(y * z)[keep]])
    # the sums of a b over a, b in 1, x, y with a <= b (1 * 1: the count)
    ab = {(0, 0): counts[keep], (0, 1): per_ring(x)[keep], (0, 2): per_ring(y)[keep],
          (1, 1): per_ring(x * x)[keep], (1, 2): per_ring(x * y)[keep],
          (2, 2): per_ring(y * y)[keep]}
    m = np.zeros((3, 3))
    b = np.zeros(3)
    if s.size:
        # each ring's terms, summed in ring order (cumsum adds in order; + 0.0 as the loop's
        # first addition to 0.0); m is symmetric, its products commute exactly
        b[:] = np.cumsum((az - ad * zd / s).T, axis=0)[-1] + 0.0
        for (a, c), sums in ab.items():
            m[a, c] = m[c, a] = np.cumsum(sums - ad[a] * ad[c] / s)[-1] + 0.0
    return m, b, counts


def _tilted_cone_fit(xyz: np.ndarray, idx: np.ndarray, rings: np.ndarray, n: int,
                     ) -> tuple[float, float, float]:
    """Least squares of ``z = z0 + gx x + gy y + t_r d`` over the points ``idx`` (one slope
    per ring; the shared intercept and, for cones tilted against the cloud's z axis by small
    angles, the shared gradient): the ring slopes are eliminated in closed form, leaving a
    3 x 3 system (:func:`_tilted_cone_system`)."""
    m, b, _ = _tilted_cone_system(xyz, idx, rings, int(n), 5)

    def level():
        p = xyz[idx].astype(np.float64)
        return _cone_fit(np.hypot(p[:, 0], p[:, 1]), p[:, 2], rings[idx], n), 0.0, 0.0

    try:
        z0, gx, gy = np.linalg.solve(m, b)
    except np.linalg.LinAlgError:
        return level()
    if not (np.isfinite([z0, gx, gy]).all() and abs(gx) < 0.2 and abs(gy) < 0.2):
        return level()  # beyond ~11 deg: not a small tilt
    return float(z0), float(gx), float(gy)


def _ring_field_ids(ring: np.ndarray) -> tuple[np.ndarray, int]:
    """A ring field's ids as the structure's raw rings, and their count.

    Ids are taken as they are (a beam without returns leaves its id empty) unless their span
    is no beam count of a built-in profile and either the ids beyond one hold a few stray
    points (:data:`STRAY_POINTS`, :data:`STRAY_SHARE`; they become -1), or the ids with an
    offset and a stride taken out are one: laser numbers counted from 1 (65 ids for an
    HDL-64E), or every other id (a driver numbering the two returns apart)."""
    raw = np.ascontiguousarray(ring, dtype=np.int32)
    n = int(raw.max()) + 1 if raw.size else 0
    known = _profile_beam_counts()
    if n in known or n == 0:
        return raw, n
    counts = np.bincount(raw, minlength=n)
    # stray ids: a few points (a driver's glitch) with ids beyond a beam count whose ids hold
    # the rest; they get no ring of their own (-1: the beam nearest their elevation later)
    tail = np.cumsum(counts[::-1])[::-1]   # points with an id >= k
    for m in sorted(k for k in known if k < n):
        if 0 < tail[m] <= max(STRAY_POINTS, STRAY_SHARE * raw.size) and counts[m - 1] > 0:
            log.info("ring field: %d points with ids %d..%d beyond %d beams taken as stray",
                     int(tail[m]), m, n - 1, m)
            return np.where(raw < m, raw, -1).astype(np.int32), m
    ids = np.flatnonzero(counts)
    lo = int(ids[0])
    step = max(1, int(np.gcd.reduce(ids - lo)))
    m = (int(ids[-1]) - lo) // step + 1
    if m in known and (lo or step > 1):
        log.info("ring field: ids %d..%d in steps of %d taken as %d rings", lo, int(ids[-1]),
                 step, m)
        return ((raw - lo) // step).astype(np.int32), m
    return raw, n


#: A ring field's ids beyond a profile's beam count are stray (no beam of their own) where
#: they hold at most this many points, or this share of the cloud (a beam of a 128-beam
#: sensor holds 0.8 % of its points).
STRAY_POINTS = 10
STRAY_SHARE = 0.001

#: A ring field's per-ring median elevations that step back by at most this (degrees) still
#: count as in elevation order (two OS-128 frames of ``../shared/data`` step back by up to
#: 0.084 deg between near beams; laser numbers that interleave step back by degrees).
ORDER_TOLERANCE_DEG = 0.1


def _monotonic(v: np.ndarray) -> bool:
    """Whether ``v`` falls or rises, steps back by at most :data:`ORDER_TOLERANCE_DEG`
    (fewer than three values: True)."""
    d = np.diff(np.asarray(v, dtype=np.float64))
    if d.size < 2:
        return True
    back = d[d > 0] if np.median(d) < 0 else d[d < 0]
    return bool(back.size == 0 or np.abs(back).max() <= ORDER_TOLERANCE_DEG)


@functools.cache
def _profile_beam_counts() -> frozenset[int]:
    """The beam counts of the built-in sensor profiles (fixed: computed once)."""
    return frozenset(get_sensor(name).n_beams for name in list_sensors())


def beam_structure(cloud: Cloud) -> _Structure | None:
    """The cloud's ring structure, found without beam angles (see the module notes), or None.

    Returns a private record: raw ring ids, beam count, source, where the cones meet and the
    median elevation of each raw ring.
    """
    xyz = cloud.xyz
    n_pts = len(cloud)
    valid = cloud.valid
    fit_idx = _strided(xyz, valid, 4.0, 80.0, _FIT_POINTS)
    if fit_idx.size < 100:
        fit_idx = _strided(xyz, valid, 0.5, np.inf, _FIT_POINTS)
    if fit_idx.size < 100:
        return None
    if cloud.ring is not None:
        raw, n_field = _ring_field_ids(cloud.ring)
        s = _score_structure(xyz, fit_idx, raw, n_field, "ring_field", True)
        if s is not None:
            return s  # the sensor's own rings: trusted
    candidates: list[_Structure] = []
    rows = _organised_rows(cloud)
    if rows is not None:
        s = _score_structure(xyz, fit_idx, rows, int(rows[-1]) + 1, "organized", True)
        if s is not None and s.spread <= CONE_TOLERANCE_DEG:
            return s
    # azimuth wraps from the scan's own start, not crossings of straight ahead
    ref = _scan_start(xyz, valid)
    s = _scan_order_structure(xyz, valid, fit_idx, ref)
    if s is not None and s.spread > RECUT_SPREAD_DEG:
        # the first valid point need not be where the lasers' sweeps start (the top laser
        # may see only sky there): cut the sweeps where the rings' elevations agree best
        cut = _best_scan_cut(xyz, fit_idx, s, ref)
        if cut is not None:
            t = _scan_order_structure(xyz, valid, fit_idx, ref + cut - np.radians(0.3))
            if t is not None and t.spread < s.spread:
                s = t
    if s is not None:
        candidates.append(s)
    for nb in FIRING_BEAMS:
        if n_pts % nb == 0 and n_pts >= 20 * nb:
            slots = (np.arange(n_pts, dtype=np.int64) % nb).astype(np.int32)
            s = _score_structure(xyz, fit_idx, slots, nb, "firing_order", False)
            if s is not None:
                candidates.append(s)
    good = [s for s in candidates if s.spread <= CONE_TOLERANCE_DEG]
    if not good:
        log.debug("no ring structure: %s", [(s.source, s.n, round(s.spread, 3))
                                            for s in candidates])
        return None
    # A beam count's multiples fit as well (each laser split into alternate columns): the
    # fewest rings among the near-best fits.
    best = min(s.spread for s in good)
    return min((s for s in good if s.spread <= 1.5 * best + 0.02), key=lambda s: s.n)


#: A scan-order ring structure whose elevation spread (degrees) exceeds this is re-cut
#: (:func:`_best_scan_cut`); KITTI frames, cut at their first point, spread 0.01-0.13.
RECUT_SPREAD_DEG = 0.15


def _scan_order_structure(xyz: np.ndarray, valid: np.ndarray, fit_idx: np.ndarray,
                          ref: float) -> _Structure | None:
    """The ring structure of azimuth wraps across the direction ``ref`` (radians)."""
    scan, n_scan, splinter, _ = _wrap(xyz, valid, ref)
    if not 8 <= n_scan <= 600:
        return None
    if splinter:  # a stray point made a splinter ring
        from .rings import _merge_splinters

        scan, n_scan = _merge_splinters(scan, valid, n_scan)
    return _score_structure(xyz, fit_idx, scan, n_scan, "scan_order", True)


def _best_scan_cut(xyz: np.ndarray, fit_idx: np.ndarray, s: _Structure, ref: float,
                   ) -> float | None:
    """Where to cut the sweeps into rings instead of at ``ref``: the angle (radians, from
    ``ref``, in (0, 2 pi)) that minimises the within-ring variance of the fit points'
    elevations, or None when no cut beats ``ref``'s by 20 %.

    Cutting at angle ``c`` moves the points of each wrap ring that lie ``c`` or more past
    ``ref`` to the next ring. A grid of 32 cuts, then 1-degree steps around the best."""
    p = xyz[fit_idx].astype(np.float64)
    k = s.rings[fit_idx].astype(np.int64)
    ok = (k >= 0) & (k < s.n)
    p, k = p[ok], k[ok]
    gx, gy = s.tilt
    el = np.degrees(np.arctan2(p[:, 2] - gx * p[:, 0] - gy * p[:, 1] - s.z0,
                               np.hypot(p[:, 0], p[:, 1])))
    rel = np.mod(np.arctan2(p[:, 1], p[:, 0]) - ref, 2.0 * np.pi)
    sq = float((el * el).sum())

    def cost(c: float) -> float:  # sum over points of (el - its ring's mean)^2
        r = k + (rel >= c)
        cnt = np.bincount(r)
        sm = np.bincount(r, el)
        nz = cnt > 0
        return sq - float((sm[nz] ** 2 / cnt[nz]).sum())

    base = cost(2.0 * np.pi)
    coarse = np.arange(1, 32) * (2.0 * np.pi / 32)
    c0 = float(coarse[int(np.argmin([cost(c) for c in coarse]))])
    fine = c0 + np.radians(np.arange(-6.0, 6.01, 1.0))
    fine = fine[(fine > 0) & (fine < 2.0 * np.pi)]
    costs = [cost(c) for c in fine]
    best = int(np.argmin(costs))
    return float(fine[best]) if costs[best] < 0.8 * base else None


#: Horizontal offsets (metres) searched for an optical centre without rings: +-XY_SEARCH in x,
#: +-XY_SEARCH / 2 in y (a sensor mounted ahead of a vehicle frame's origin).
XY_SEARCH = 2.0
#: How much sharper (collision probability ratio) an off-axis centre must be to be taken.
XY_GAIN = 1.15


def optical_centre(cloud: Cloud, structure: _Structure | None = None,
                   off_ground: np.ndarray | None = None,
                   ) -> tuple[tuple[float, float, float], str]:
    """(x, y, z) of the optical centre in the cloud's frame, metres, and how it was found.

    With a ring structure, its cone fit (x = y = 0: scan and firing order come from a sensor
    at the frame's origin). Without, the sharpest elevation histogram of the ``off_ground``
    points (bool (N,): valid points clearly above the fitted ground plane): first over centres
    on the z axis from -3 to 3 m, then also off the axis (x within +-2 m, y within +-1 m: a
    vehicle frame whose origin is not the sensor's), taken only when it is :data:`XY_GAIN`
    times sharper. Offsets below :data:`ORIGIN_DEADBAND` count as 0.
    """
    if structure is not None:
        z0 = structure.z0
        return (0.0, 0.0, 0.0 if abs(z0) < ORIGIN_DEADBAND else z0), \
            f"cone_fit({structure.source})"
    if off_ground is None or off_ground.sum() < 500:
        return (0.0, 0.0, 0.0), "assumed"
    from ._kernels import kernels
    elevation_sharpness = kernels("mount", "elevation_sharpness")

    xyz = cloud.xyz
    idx = _subsample(np.flatnonzero(off_ground), 12000)
    p = xyz[idx].astype(np.float64)
    d = np.hypot(p[:, 0], p[:, 1])
    p = np.ascontiguousarray(p[(d > 4.0) & (d < 80.0)])
    if p.shape[0] < 300:
        return (0.0, 0.0, 0.0), "assumed"

    # the coarse grids on a subsample of about 2000 points, the finer steps on all of them
    sub = np.ascontiguousarray(p[:: max(1, p.shape[0] // 2000)])

    def sharp(cands, bin_deg, pts=sub):
        return elevation_sharpness(pts, np.ascontiguousarray(cands, dtype=np.float64), bin_deg)

    def grid(xs, ys, zs):
        return np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)

    def refine_z(x0, y0, z_best):
        fine = grid([x0], [y0], np.arange(z_best - 0.06, z_best + 0.0601, 0.005))
        return float(fine[int(np.argmax(sharp(fine, 0.05, p))), 2])

    axis = grid([0.0], [0.0], np.arange(-3.0, 3.0001, 0.05))
    z_axis = float(axis[int(np.argmax(sharp(axis, 0.1))), 2])
    z_axis = refine_z(0.0, 0.0, z_axis)
    best_axis = float(sharp(np.array([[0.0, 0.0, z_axis]]), 0.1, p)[0])
    at0 = float(sharp(np.zeros((1, 3)), 0.1, p)[0])
    # off the axis: a coarse grid, then a finer one around its best
    coarse = grid(np.arange(-XY_SEARCH, XY_SEARCH + 1e-9, 0.5),
                  np.arange(-XY_SEARCH / 2, XY_SEARCH / 2 + 1e-9, 0.5),
                  np.arange(-3.0, 3.0001, 0.3))
    c0 = coarse[int(np.argmax(sharp(coarse, 0.1)))]
    # then coordinate steps on all points: x, y, z in turn, twice
    c1 = np.array(c0, dtype=np.float64)
    best_near = float(sharp(c1[None], 0.1, p)[0])
    steps = (np.arange(-0.375, 0.3751, 0.125), np.arange(-0.375, 0.3751, 0.125),
             np.arange(-0.18, 0.1801, 0.03))
    for _ in range(2):
        for axis_i, step in enumerate(steps):
            line = np.repeat(c1[None], step.size, axis=0)
            line[:, axis_i] += step
            s_line = sharp(line, 0.1, p)
            if float(s_line.max()) > best_near:
                best_near = float(s_line.max())
                c1 = line[int(np.argmax(s_line))]
    if (np.hypot(c1[0], c1[1]) >= ORIGIN_DEADBAND and best_near >= XY_GAIN * best_axis
            and best_near >= XY_GAIN * at0):
        x0, y0 = float(c1[0]), float(c1[1])
        z0 = refine_z(x0, y0, float(c1[2]))
        return (x0, y0, z0), "histogram(off_axis)"
    z0 = z_axis
    if abs(z0) < ORIGIN_DEADBAND or best_axis < 1.15 * at0:
        return (0.0, 0.0, 0.0), "histogram(origin)"
    return (0.0, 0.0, z0), "histogram"


# --------------------------------------------------------------------------------------------
# profiles

def _fill_absent(el: np.ndarray) -> np.ndarray:
    """Angles (top first, NaN where a beam returned nothing) with the gaps interpolated and
    the ends extrapolated by the neighbouring spacing."""
    el = np.asarray(el, dtype=np.float64).copy()
    ok = np.isfinite(el)
    idx = np.arange(el.size)
    if ok.sum() == 1:
        return np.where(ok, el, el[ok][0] - 0.5 * (idx - idx[ok][0]))
    k = idx[ok]
    step = (el[k[-1]] - el[k[0]]) / max(k[-1] - k[0], 1)
    el[~ok] = np.interp(idx[~ok], k, el[ok])
    el[: k[0]] = el[k[0]] + step * (idx[: k[0]] - k[0])
    el[k[-1] + 1:] = el[k[-1]] + step * (idx[k[-1] + 1:] - k[-1])
    return el


def match_profile(elevation_deg: np.ndarray, n_beams: int | None = None, *,
                  positional: bool = True) -> tuple[SensorProfile | None, float, float]:
    """The built-in profile that best matches measured beam angles.

    Parameters
    ----------
    elevation_deg : array_like of float, top first
        Measured beam angles, degrees. With ``n_beams``, one entry per beam in ring order and
        NaN for beams that returned nothing; without, just the angles that were seen.
    n_beams : int, optional
        The beam count, when the ring structure tells it.
    positional : bool
        With ``n_beams``: entry ``k`` is beam ``k`` (True), or the entries are just the angles
        seen and are placed into each profile in order (False).

    Returns
    -------
    profile : SensorProfile or None
    median_error, max_error : float
        Absolute differences, degrees (inf when no built-in fits the count).
    """
    el = np.asarray(elevation_deg, dtype=np.float64)
    best, err, worst = None, float("inf"), float("inf")
    for name in list_sensors():
        p = get_sensor(name)
        ref = np.asarray(p.elevation_deg)
        if n_beams is not None and p.n_beams != n_beams:
            continue
        if n_beams is not None and positional:
            if el.size != n_beams:
                continue
            ok = np.isfinite(el)
            diff = np.abs(ref[ok] - el[ok])
        else:
            seen = np.sort(el[np.isfinite(el)])[::-1]
            if p.n_beams < seen.size or seen.size < 2:
                continue
            diff = np.abs(ref[_place_in_profile(seen, p)] - seen)
        e = float(np.median(diff))
        if e < err:
            best, err, worst = p, e, float(diff.max())
    return best, err, worst


#: :func:`match_fan` takes the profile whose fan fits an elevation histogram's peaks best at
#: this percentile of the distances (both ways), and none where the runner-up with another
#: beam count fits within :data:`FAN_AMBIGUOUS` of it.
FAN_PERCENTILE = 75.0
FAN_AMBIGUOUS = 1.1


def match_fan(peaks_deg: np.ndarray) -> tuple[SensorProfile | None, float, float]:
    """The built-in profile whose beam fan matches the beam angles of an elevation histogram
    (no ring structure: no beam count and no order, and peaks that may be split in two or
    missing at the ends of the fan).

    Measured both ways: every peak near a beam of the profile, and every beam of the profile
    near a peak. A profile denser than the sensor explains every peak but leaves its own
    extra beams unseen; one sparser than it leaves peaks unexplained. (Placing the peaks into
    each profile one by one, as :func:`match_profile` does for a known beam count, took a
    shuffled KITTI frame's 67-77 peaks for a VLS-128.) The winner has the smallest
    :data:`FAN_PERCENTILE` distance; a runner-up with another beam count within
    :data:`FAN_AMBIGUOUS` times it leaves the fan unmatched.

    Returns
    -------
    profile : SensorProfile or None
    median_error, error : float
        The larger of the two directions' median distance and of their
        :data:`FAN_PERCENTILE` distance, degrees (inf where nothing is matched).
    """
    pk = np.asarray(peaks_deg, dtype=np.float64)
    pk = pk[np.isfinite(pk)]
    if pk.size < 2:
        return None, float("inf"), float("inf")
    scores = []
    for name in list_sensors():
        prof = get_sensor(name)
        ref = np.asarray(prof.elevation_deg, dtype=np.float64)
        d = np.abs(pk[:, None] - ref[None, :])
        fwd, bwd = d.min(axis=1), d.min(axis=0)
        w = max(float(np.percentile(fwd, FAN_PERCENTILE)),
                float(np.percentile(bwd, FAN_PERCENTILE)))
        scores.append((w, prof.n_beams, name, max(float(np.median(fwd)),
                                                   float(np.median(bwd)))))
    scores.sort()
    w, n, name, e = scores[0]
    rival = next((r for r in scores[1:] if r[1] != n), None)
    if rival is not None and rival[0] <= FAN_AMBIGUOUS * w:
        return None, float("inf"), float("inf")
    return get_sensor(name), e, w


def _place_in_profile(measured: np.ndarray, prof: SensorProfile) -> np.ndarray:
    """For each measured beam (top first), the index of the profile beam it is: the
    order-preserving assignment with the smallest total difference (dynamic programming),
    so a frame where some beams returned nothing keeps the others in place."""
    ref = np.asarray(prof.elevation_deg, dtype=np.float64)
    m, n = measured.size, ref.size
    cost = np.abs(measured[:, None] - ref[None, :])
    big = 1e18
    acc = np.full((m, n), big)
    acc[0] = cost[0]
    arg = np.zeros((m, n), dtype=np.int64)
    cols = np.arange(n)
    for i in range(1, m):
        prev = acc[i - 1]
        # for every j, the best previous beam k < j: prefix minima of prev shifted by one
        shifted = np.r_[big, prev[:-1]]
        run = np.minimum.accumulate(shifted)
        at = np.where(shifted == run, cols - 1, -1)
        arg[i] = np.maximum.accumulate(at)
        acc[i] = run + cost[i]
    out = np.empty(m, dtype=np.int64)
    out[-1] = int(np.argmin(acc[-1]))
    for i in range(m - 1, 0, -1):
        out[i - 1] = arg[i, out[i]]
    return out


def _histogram_peaks(el: np.ndarray, bin_deg: float = 0.05, min_sep_deg: float = 0.2,
                     ) -> np.ndarray:
    """Beam elevations as the peaks of a lightly smoothed elevation histogram (descending)."""
    lo, hi = float(el.min()) - 1.0, float(el.max()) + 1.0
    nb = int((hi - lo) / bin_deg) + 1
    h = np.bincount(((el - lo) / bin_deg).astype(np.int64), minlength=nb).astype(np.float64)
    h = np.convolve(h, np.array([1.0, 2.0, 3.0, 2.0, 1.0]) / 9.0, mode="same")
    peak = (h[1:-1] > h[:-2]) & (h[1:-1] >= h[2:])
    idx = np.flatnonzero(peak) + 1
    if idx.size == 0:
        return np.zeros(0)
    strong = h[idx] >= 0.15 * np.median(np.sort(h[idx])[-max(1, idx.size // 4):])
    idx = idx[strong]
    # merge peaks closer than min_sep: keep the higher one
    keep: list[int] = []
    for i in idx[np.argsort(-h[idx])]:
        if all(abs(i - j) * bin_deg >= min_sep_deg for j in keep):
            keep.append(int(i))
    return np.sort(lo + (np.array(keep) + 0.5) * bin_deg)[::-1]


# --------------------------------------------------------------------------------------------
# mounting

def roll_pitch_of_normal(normal: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (degrees) whose levelling rotation ``Ry(pitch) @ Rx(roll)`` turns the
    unit ``normal`` (pointing up) into +z."""
    nx, ny, nz = (float(v) for v in normal)
    roll = np.degrees(np.arctan2(ny, nz))
    pitch = np.degrees(np.arctan2(-nx, np.hypot(ny, nz)))
    return float(roll), float(pitch)


def _units_hint(xyz: np.ndarray, valid: np.ndarray) -> str:
    """A hint where the points' ranges say the coordinates are not in metres ('' else)."""
    v = np.flatnonzero(valid)
    if v.size == 0:
        return ""
    sample = xyz[v[:: max(1, v.size // 2000)]].astype(np.float64)
    med = float(np.median(np.hypot(sample[:, 0], sample[:, 1])))
    if med > 500.0:
        return (f"; the points' median horizontal range is {med:,.0f}: pcground takes "
                "metres in the sensor's frame (millimetres? divide by 1000; a map frame? "
                "subtract the sensor's position)")
    if 0.0 < med < 0.5:
        return (f"; the points' median horizontal range is {med:.3g}: pcground takes "
                "metres (scaled or normalised coordinates?)")
    return ""


def fit_ground_plane(xyz: np.ndarray, valid: np.ndarray, *, r_min: float = 2.0,
                     r_max: float = 25.0, max_tilt_deg: float = 20.0, seed: int = 0,
                     ) -> tuple[np.ndarray, float, int]:
    """Robust plane of the near ground: ``n . p = c`` with unit ``n`` pointing up.

    Parameters
    ----------
    xyz : float32 (N, 3)
        Points (optical centre at the origin or not: only the vertical direction matters).
    valid : bool (N,)
    r_min, r_max : float
        Horizontal ring of the fit, metres.
    max_tilt_deg : float
        Steepest plane considered, degrees.
    seed : int
        RANSAC seed (the fit is deterministic for a given seed).

    Returns
    -------
    normal : float64 (3,)
    c : float
        Plane offset, metres (the plane's height at the origin is ``c / normal[2]``).
    inliers : int
        Points within 0.1 m of the final plane (of the subsample).

    Raises
    ------
    DetectionError
        Too few points near the sensor or no near-horizontal plane among them.
    """
    return _fit_plane_sample(_plane_sample(xyz, valid, r_min=r_min, r_max=r_max),
                            r_min=r_min, r_max=r_max, max_tilt_deg=max_tilt_deg, seed=seed)


def _plane_sample(xyz: np.ndarray, valid: np.ndarray, *, r_min: float = 2.0,
                 r_max: float = 25.0) -> np.ndarray:
    """The points :func:`fit_ground_plane` fits: float64 (M, 3), a stride through the valid
    points with horizontal range in [r_min, r_max] (about 6000), gathered.

    :func:`detect_setup` gathers them on the calling thread and fits the plane on a helper
    thread, which then reads only this sample.

    Raises
    ------
    DetectionError
        Fewer than 50 such points.
    """
    idx = _strided(xyz, valid, r_min, r_max, _PLANE_POINTS)
    if idx.size < 50:
        raise DetectionError(
            f"the mounting (sensor height, roll, pitch) could not be detected: only "
            f"{idx.size} points lie {r_min:g}-{r_max:g} m from the sensor; give sensor_height "
            "(and roll_deg / pitch_deg)" + _units_hint(xyz, valid))
    return xyz[idx].astype(np.float64)


def start_plane_fit(points: Any) -> Any:
    """The ground-plane fit of :func:`detect_setup` started on a helper thread straight from
    a raw point array, before :func:`pcground.as_cloud` copies it (so that the helper's start
    and the fit run beside the copy instead of after it); None where that does not apply.

    It applies to what :func:`pcground.as_cloud` splits in one kernel pass: a float32 ndarray
    (N, 4) or (N, 5) of at least :data:`pcground.cloud.KERNEL_POINTS` rows (a KITTI scan), and
    only where its kernel compiles nothing (:func:`pcground._kernels.aot.ready`: compiled
    ahead, or in numba's cache) and :func:`pcground.runtime.run_beside` starts a helper
    thread. The sample is the one :func:`_plane_sample` takes from the copy and its valid
    rows, point for point (:func:`pcground._kernels.mount.plane_sample_rows`), so the fit is
    the same. Pass the returned job to :func:`detect_setup` (``plane=``) with the cloud made
    of these points.
    """
    from .cloud import KERNEL_POINTS

    if not (isinstance(points, np.ndarray) and points.dtype == np.float32 and points.ndim == 2
            and points.shape[1] in (4, 5) and points.shape[0] >= KERNEL_POINTS):
        return None
    from ._kernels.aot import ready

    if not ready("mount", "plane_sample_rows", points, 1, 2.0, 25.0, _PLANE_POINTS):
        return None
    job = run_beside(points.shape[0], _fit_rows, points)
    return job if job.started else None


def _fit_rows(points: np.ndarray, *, r_min: float = 2.0, r_max: float = 25.0,
              ) -> tuple[np.ndarray, float, int] | None:
    """:func:`_fit_plane_sample` of the sample of :func:`start_plane_fit`; None where it
    has fewer than 50 points (:func:`detect_setup` then takes the usual path, whose
    :func:`_plane_sample` names the problem)."""
    from ._kernels import kernels

    p = kernels("mount", "plane_sample_rows")(points, _stride(points.shape[0], _PLANE_POINTS),
                                              float(r_min), float(r_max), _PLANE_POINTS)
    return _fit_plane_sample(p, r_min=r_min, r_max=r_max) if p.shape[0] >= 50 else None


class _EarlyPlane:
    """The plane job of :func:`start_plane_fit` as :func:`detect_setup` uses it: where its
    sample was too small, the usual path on the cloud (which raises the detection's error)."""

    def __init__(self, job: Any, xyz: np.ndarray, valid: np.ndarray) -> None:
        self._job, self._xyz, self._valid = job, xyz, valid

    def result(self):
        out = self._job.result()
        if out is None:
            return _fit_plane_sample(_plane_sample(self._xyz, self._valid))
        return out


def _fit_plane_sample(p: np.ndarray, *, r_min: float = 2.0, r_max: float = 25.0,
                     max_tilt_deg: float = 20.0, seed: int = 0,
                     ) -> tuple[np.ndarray, float, int]:
    """:func:`fit_ground_plane` on its :func:`_plane_sample` ``p`` (the same arguments)."""
    if not _median_above_zero(p[:, 2]):
        return _plane_below(p, r_min, r_max, max_tilt_deg, seed)
    # Most near points above the sensor: a sensor mounted upside down (its ground above it),
    # or a low one among walls. The plane below and the plane of the cloud turned over are
    # both fitted; the turned one is taken where it holds clearly more points.
    try:
        up = _plane_below(p, r_min, r_max, max_tilt_deg, seed)
    except DetectionError:
        up = None
    try:
        n_t, c_t, inl_t = _plane_below(p * np.array([1.0, 1.0, -1.0]), r_min, r_max,
                                       max_tilt_deg, seed)
    except DetectionError:
        if up is None:
            raise
        return up
    if up is not None and not inl_t > FLIP_INLIERS * up[2]:
        return up
    log.info("the ground lies above the sensor: mounted upside down (%d against %d plane "
             "points)", inl_t, up[2] if up is not None else 0)
    return np.array([n_t[0], n_t[1], -n_t[2]]), c_t, inl_t


def _median_above_zero(z: np.ndarray) -> bool:
    """``np.median(z) > 0`` (z finite), mostly from two counts: the values' order decides it
    unless exactly half of them are positive."""
    n = z.size
    pos = int(np.count_nonzero(z > 0))
    if 2 * pos > n + 1 or (n % 2 and 2 * pos > n):
        return True     # the middle value (odd n) or both middle values (even n) positive
    if 2 * pos < n:
        return False    # the middle value, or the upper of the two middle ones, is <= 0
    return bool(float(np.median(z)) > 0.0)


@functools.lru_cache(maxsize=8)
def _hypothesis_table(seed: int, n_max: int) -> np.ndarray:
    """The RANSAC triples of seed indices of :func:`_plane_below` for every seed count up to
    ``n_max``: int64 (n_max + 1, 400, 3), row ``n`` drawn with ``seed`` from ``n`` seeds (the
    same draw for the same seed and count; row 0 empty), kept read-only. Built once per
    process and cell count (about 2 ms for the 192 cells of :func:`detect_setup`), so that
    the plane fit draws no numbers in Python and runs in one kernel call."""
    tab = np.zeros((n_max + 1, 400, 3), dtype=np.int64)
    for n in range(1, n_max + 1):
        tab[n] = np.random.default_rng(seed).integers(0, n, size=(400, 3))
    tab.flags.writeable = False   # shared by every later call
    return tab


#: :func:`fit_ground_plane` takes the sensor for mounted upside down where the plane of the
#: cloud turned over holds this many times the points of the plane below.
FLIP_INLIERS = 1.5


def _plane_below(p: np.ndarray, r_min: float, r_max: float, max_tilt_deg: float, seed: int,
                 ) -> tuple[np.ndarray, float, int]:
    """The fit of :func:`fit_ground_plane` on the sample ``p`` (float64 (M, 3)): the plane
    below the sensor (normal within ``max_tilt_deg`` of +z), in one call of
    :func:`pcground._kernels.mount.plane_below` (the seeds, RANSAC, then two total
    least-squares refits; no Python in between, so that a helper thread holds the GIL only
    to start and to return); while the kernel helper process compiles that kernel, in
    :func:`pcground._numpy_forms.plane_below` (the same results)."""
    from ._kernels import kernel_or_form

    n_rad = math.ceil((r_max - r_min) / 2.0)
    n_sec = 16
    # (numpy while a kernel helper compiles it: the first call of a cold cache)
    status, n_vec, c, inl = kernel_or_form("mount", "plane_below")(
        p, float(r_min), 2.0, int(n_rad), n_sec, _hypothesis_table(int(seed), n_rad * n_sec),
        float(np.cos(np.radians(max_tilt_deg))), 10)
    if status == 1:
        raise DetectionError("the mounting could not be detected: the points near the sensor "
                             "do not spread around it; give sensor_height, roll_deg, pitch_deg")
    if status == 2:
        raise DetectionError(f"the mounting could not be detected: no plane within "
                             f"{max_tilt_deg:g} deg of horizontal near the sensor; give "
                             "sensor_height, roll_deg and pitch_deg")
    if status != 0:  # pragma: no cover - the table has a row for every cell
        raise RuntimeError(f"plane_below: status {status}")
    return n_vec, float(c), int(inl)


# --------------------------------------------------------------------------------------------
# the whole detection


#: Largest single-beam difference (degrees) for a profile match.
PROFILE_MAX_DEG = 2.0
#: Fewer valid points than this: nothing is detected (the defaults are used, with a warning).
MIN_POINTS = 200


def _given(v: Any) -> bool:
    return v is not None and not (isinstance(v, str) and v.lower() == AUTO)


def _needs_plane(sensor_height: Any, roll_deg: Any, pitch_deg: Any) -> bool:
    """Whether :func:`detect_setup` fits the ground plane: unless all three are given."""
    return not (_given(sensor_height) and _given(roll_deg) and _given(pitch_deg))


def _nearest_beam(el: np.ndarray, prof: SensorProfile) -> np.ndarray:
    ref = np.asarray(prof.elevation_deg, dtype=np.float64)[::-1]  # ascending
    mids = 0.5 * (ref[1:] + ref[:-1])
    return (prof.n_beams - 1 - np.searchsorted(mids, el)).astype(np.int32)


def _elevations(xyz: np.ndarray, idx: np.ndarray | None, z0: float) -> np.ndarray:
    p = xyz if idx is None else xyz[idx]
    with np.errstate(invalid="ignore"):
        return np.degrees(np.arctan2(p[:, 2].astype(np.float64) - z0,
                                     np.hypot(p[:, 0], p[:, 1]).astype(np.float64)))


def _accept(built: SensorProfile | None, err: float, worst: float) -> bool:
    return built is not None and err <= PROFILE_MATCH_DEG and worst <= PROFILE_MAX_DEG


def _map_rings(raw: np.ndarray, table: np.ndarray, n_beams: int) -> tuple[np.ndarray, int]:
    """``table[raw[i]]`` for every point (int32 (N,)), -1 where ``raw[i]`` is outside the
    table or the entry outside [0, n_beams); and the count of those -1 points.

    numpy, not a kernel: a detection maps the rings once per sensor (a tracked sensor's ring
    pass maps them itself, :func:`pcground._kernels.rings.wrap_rings`), so numba's compile
    of it would be all of its cost, on a first call's path."""
    raw = np.asarray(raw)
    table = np.asarray(table, dtype=np.int64)
    inside = (raw >= 0) & (raw < table.shape[0])
    top = np.full(raw.shape, -1, dtype=np.int64)
    top[inside] = table[raw[inside]]
    bad = (top < 0) | (top >= n_beams)
    top[bad] = -1
    return top.astype(np.int32), int(np.count_nonzero(bad))


def _rings_from_structure(c: Cloud, st: _Structure, prof: SensorProfile, top_of_raw: np.ndarray,
                          place: np.ndarray | None, z0: float) -> np.ndarray:
    table = np.asarray(top_of_raw, dtype=np.int64)
    if place is not None:
        table = np.where(table >= 0, place[np.clip(table, 0, None)], -1)
    if st.mapped is not None and place is None:
        top, n_bad = st.mapped   # mapped by the ring pass itself (a tracked sensor)
    else:
        top, n_bad = _map_rings(st.rings, table, int(prof.n_beams))
    if n_bad:  # points of a beam that was not measured: the nearest beam by elevation
        bad = np.flatnonzero(top < 0)
        top[bad] = _nearest_beam(np.nan_to_num(_elevations(c.xyz, bad, z0)), prof)
    return top


#: Largest median difference (degrees) between a frame's per-ring elevations and those of
#: the frame a :class:`SetupTracker` remembers, for the remembered sensor to be taken (KITTI
#: frames of one HDL-64E differ by 0.002-0.042 from their common median; a 0.1 m change of
#: the optical centre moves the ring structure's spread beyond its limit first).
TRACK_MEDIAN_DEG = 0.1


@dataclass(frozen=True, eq=False)
class _Tracked:
    given: str | None  # the given profile's name (None: detected)
    source: str
    n: int
    z0: float
    tilt: tuple[float, float]
    medians: np.ndarray
    prof: SensorProfile
    top_of_raw: np.ndarray
    origin_z: float
    sources: dict[str, str]
    details: dict[str, Any]


class SetupTracker:
    """What :func:`detect_setup` found about a sensor, kept from frame to frame.

    A segmenter segments a stream of scans from one sensor; searching every frame for its
    ring structure, matching the beam angles to the profiles and locating the optical centre
    gives the same answer each time. With a tracker, :func:`detect_setup` remembers that answer
    (only where it came from an ordered ring structure -- the cloud's ring field, an organised
    cloud's rows or KITTI scan order, with one ring per profile beam and a built-in or given
    profile) and, on later frames, takes it after one check of the frame: the same source and
    ring count, this frame's ring structure about the remembered optical centre within its
    spread limit (:data:`RECUT_SPREAD_DEG` for scan order, :data:`CONE_TOLERANCE_DEG`
    otherwise), and its per-ring median elevations within :data:`TRACK_MEDIAN_DEG` (median
    over the rings) of the remembered ones. A frame that fails is detected in full, and its
    answer is remembered instead. The rings and the mounting (the ground-plane fit: height,
    roll, pitch) are always this frame's own.

    Every :class:`pcground.methods.GroundSegmenter` that detects its sensor holds one
    (``seg.track_setup = False`` turns it off). ``hits`` / ``misses`` count the frames that
    took the remembered sensor / were detected in full. Safe to share between threads: the
    remembered answer is replaced whole, never changed in place.
    """

    def __init__(self) -> None:
        self._rec: _Tracked | None = None
        self.hits = 0
        self.misses = 0

    def reset(self) -> None:
        """Forget the remembered sensor."""
        self._rec = None

    @property
    def sensor(self) -> SensorProfile | None:
        """The remembered sensor profile (None: nothing remembered)."""
        rec = self._rec
        return rec.prof if rec is not None else None

    def current(self, given_prof: SensorProfile | None) -> _Tracked | None:
        """The remembered answer for a detection with ``given_prof`` given (None: the sensor
        detected), or None: nothing remembered, or remembered under another given profile."""
        rec = self._rec
        if rec is None or rec.given != (given_prof.name if given_prof is not None else None):
            return None
        return rec

    def _count(self, hit: bool) -> None:
        if hit:
            self.hits += 1
        else:
            self.misses += 1

    def _remember(self, st: _Structure, prof: SensorProfile, top_of_raw: np.ndarray,
                  origin_z: float, given_prof: SensorProfile | None, fits: bool,
                  sources: dict[str, str], details: dict[str, Any]) -> None:
        sensor_src = sources.get("sensor", "")
        ok = ((st.ordered or st.source == "ring_field") and fits and st.n == prof.n_beams
              and st.source in ("ring_field", "organized", "scan_order")
              and (sensor_src == "given" or sensor_src.startswith("matched("))
              and (st.source != "scan_order" or st.spread <= RECUT_SPREAD_DEG))
        if not ok:
            self._rec = None
            return
        self._rec = _Tracked(
            given_prof.name if given_prof is not None else None, st.source, st.n, st.z0,
            st.tilt, np.array(st.medians, dtype=np.float64), prof,
            np.array(top_of_raw, dtype=np.int64), float(origin_z),
            {k: sources[k] for k in ("sensor", "origin_z", "rings") if k in sources},
            {k: details[k] for k in ("profile_error_deg", "cones_tilted_deg", "cone_apex_z")
             if k in details})


def _tracked_structure(c: Cloud, rec: _Tracked) -> _Structure | None:
    """The ring structure of ``c`` about the optical centre of ``rec``, or None where ``c``
    does not verify against it (see :class:`SetupTracker`)."""
    xyz, valid = c.xyz, c.valid
    if not valid.size or not (valid[0] or valid.any()):   # no pass where the first is valid
        return None
    rows = _organised_rows(c)
    mapped = None
    if rec.source == "ring_field":
        if c.ring is None:
            return None
        raw, n = _ring_field_ids(c.ring)
    elif rec.source == "organized":
        if c.ring is not None or rows is None:
            return None
        raw, n = rows, int(rows[-1]) + 1
    else:  # scan order, cut as beam_structure cuts it (at the scan's start)
        if c.ring is not None or rows is not None:
            return None
        # the ids mapped through the remembered table in the same pass (taken where it
        # verifies)
        raw, n, splinter, top = _wrap(xyz, valid, _scan_start(xyz, valid), rec.top_of_raw,
                                      rec.prof.n_beams)
        if splinter:  # the full search merges it
            return None
        mapped = top
    if n != rec.n:
        return None
    fit_idx = _strided(xyz, valid, 4.0, 80.0, _TRACK_POINTS)
    r = raw[fit_idx]
    if mapped is None:   # a ring field's or the rows' ids: those in [0, n) only
        ok = (r >= 0) & (r < n)
        fit_idx, r = fit_idx[ok], r[ok]
    # (else wrap counts, every one in [0, n))
    if fit_idx.size < 10 * n:
        return None
    # the medians, their spread and their difference to the remembered ones in one call
    med, spread, n_both, diff = _ring_medians(xyz, fit_idx, r, n, rec.z0, rec.tilt,
                                              rec.medians)
    limit = RECUT_SPREAD_DEG if rec.source == "scan_order" else CONE_TOLERANCE_DEG
    if not spread <= limit:
        return None
    if n_both < max(2, n // 2):
        return None
    if not diff <= TRACK_MEDIAN_DEG:
        return None
    return _Structure(raw, n, rec.source, rec.z0, med, spread, True, rec.tilt, mapped)


class _Failed:
    """A job that failed before it started: ``result()`` raises its error."""

    def __init__(self, err: Exception) -> None:
        self._err = err

    def result(self):
        raise self._err


def detect_setup(cloud: Any, sensor: str | SensorProfile | None = AUTO, *,
                 sensor_height: float | None = None, roll_deg: float | None = None,
                 pitch_deg: float | None = None, need_rings: bool = True,
                 tracker: SetupTracker | None = None,
                 then: Callable[[], None] | None = None, plane: Any = None) -> SensorSetup:
    """Resolve the sensor of one scan: given values win, the rest is detected.

    Parameters
    ----------
    cloud : anything :func:`pcground.as_cloud` accepts
    sensor : str, SensorProfile, "auto" or None
        A profile name / profile (given), or ``"auto"`` / None (detected).
    sensor_height : float or None
        Height of the optical centre above the ground, metres; None detects it.
    roll_deg, pitch_deg : float or None
        Mount rotation, degrees; None detects it (a given one is kept, the other detected).
    need_rings : bool
        Also give top-down rings for every point (``SensorSetup.rings``).
    tracker : SetupTracker, optional
        The frames before this one from the same caller (a segmenter): where this scan's
        ring structure verifies against the sensor found on an earlier frame, the beam
        structure search, the profile match and the optical centre are taken from there
        (``details["setup_tracked"]``); the rings and the mounting are always this frame's.
    then : callable, optional
        Called with no arguments once the mounting's ground-plane fit has been handed to the
        helper thread (:func:`pcground.runtime.run_beside`), before the ring structure is
        searched: a caller's own work queued there (:func:`pcground.runtime.queue_beside`)
        runs after the fit, beside the search. Not called where nothing is detected (a setup
        resolved already, too few points).
    plane : job, optional
        The ground-plane fit started already on the points of ``cloud`` (the array it was
        made from, :func:`start_plane_fit`): taken instead of starting one here.

    Returns
    -------
    SensorSetup

    Raises
    ------
    DetectionError
        Something that must be detected could not be; the message names the parameter.
    """
    c = as_cloud(cloud)
    known = c.meta.get("_setup")
    if isinstance(known, SensorSetup) and (known.rings is not None or not need_rings):
        return known  # resolved on the whole cloud by GroundSegmenter.segment
    sources: dict[str, str] = {}
    details: dict[str, Any] = {}
    n_valid = c.n_valid
    given_prof = get_sensor(sensor) if _given(sensor) else None
    if n_valid < MIN_POINTS:
        prof = given_prof or get_sensor("HDL-64E")
        log.warning("only %d valid points: nothing detected, using %s mounted level at %.2f m",
                    n_valid, prof.name, float(sensor_height) if _given(sensor_height)
                    else prof.mount_height)
        rings = None
        if need_rings:
            from .rings import rings_of

            rings = rings_of(c, prof) if len(c) else np.zeros(0, np.int32)
        why = f"default(only {n_valid} valid points)"
        return SensorSetup(
            prof, 0.0,
            float(sensor_height) if _given(sensor_height) else prof.mount_height,
            float(roll_deg) if _given(roll_deg) else 0.0,
            float(pitch_deg) if _given(pitch_deg) else 0.0,
            float(c.meta.get("intensity_scale", 1.0)), rings,
            {k: ("given" if _given(v) else why) for k, v in
             (("sensor", sensor), ("sensor_height", sensor_height), ("roll_deg", roll_deg),
              ("pitch_deg", pitch_deg))} | {"origin_z": why, "rings": "profile"}, {})
    if given_prof is not None:
        sources["sensor"] = "given"
    need_plane = _needs_plane(sensor_height, roll_deg, pitch_deg)
    # the ground plane does not depend on the ring structure: fitted on a helper thread
    # beside it where a core is free
    plane_job = None
    if need_plane and plane is not None:
        plane_job = _EarlyPlane(plane, c.xyz, c.valid)
    elif need_plane:
        try:   # the sample gathered here: the helper thread reads none of the cloud
            plane_job = run_beside(n_valid, _fit_plane_sample, _plane_sample(c.xyz, c.valid))
        except DetectionError as err:
            plane_job = _Failed(err)
    if then is not None:
        then()
    rec = tracker.current(given_prof) if tracker is not None else None
    st = _tracked_structure(c, rec) if rec is not None else None
    if st is None:
        rec = None
        st = beam_structure(c)
    if tracker is not None:
        tracker._count(rec is not None)
    prof = given_prof
    rings = None
    origin_z = 0.0
    origin = np.zeros(3)
    normal = plane_c = None
    if st is not None:
        details["ring_source"] = st.source
        details["ring_spread_deg"] = round(st.spread, 4)
        details["beams_seen"] = int(np.isfinite(st.medians).sum())
    if st is not None and rec is not None:  # the sensor of an earlier frame, verified
        details.update(rec.details)
        details["setup_tracked"] = True
        sources.update(rec.sources)
        prof, origin_z = rec.prof, rec.origin_z
        origin = np.array([0.0, 0.0, origin_z])
        if need_rings:
            rings = _rings_from_structure(c, st, prof, rec.top_of_raw, None, st.z0)
    elif st is not None:
        med, n = st.medians, st.n
        present = np.flatnonzero(np.isfinite(med))
        place = None
        # ids in elevation order (one way or the other); a laser-number field (HDL-32E /
        # HDL-64E / VLP-32C laser ids interleave in elevation) is ordered by its angles
        ordered = st.ordered and _monotonic(med[present])
        if st.ordered and not ordered:
            details["ring_order"] = "by elevation (the ids are not in elevation order)"
        if ordered:
            falling = present.size < 2 or np.polyfit(present, med[present], 1)[0] < 0
            top_of_raw = np.arange(n) if falling else (n - 1 - np.arange(n))
            measured = np.full(n, np.nan)
            measured[top_of_raw] = med
            built, err, worst = match_profile(measured, n)
            custom = lambda: _custom(_fill_absent(measured))  # noqa: E731
        else:
            order = present[np.argsort(-med[present], kind="stable")]
            top_of_raw = np.full(n, -1, dtype=np.int64)
            top_of_raw[order] = np.arange(order.size)
            measured = med[order]
            built, err, worst = match_profile(measured, n, positional=order.size == n)
            custom = lambda: _custom(measured)  # noqa: E731
        if prof is None:
            if _accept(built, err, worst):
                prof = built
                sources["sensor"] = f"matched({st.source})"
                details["profile_error_deg"] = round(err, 3)
            else:
                prof = custom()
                sources["sensor"] = f"custom({st.source})"
                if built is not None:
                    details["nearest_profile"] = f"{built.name} ({err:.2f} deg)"
        if not ordered and prof.n_beams > measured.size:
            place = _place_in_profile(measured, prof)
        apex = st.z0
        (_, _, origin_z), sources["origin_z"] = optical_centre(c, st)
        origin = np.array([0.0, 0.0, origin_z])
        tilt = float(np.degrees(np.arctan(np.hypot(*st.tilt))))
        if tilt >= 0.05:
            details["cones_tilted_deg"] = round(tilt, 3)
        details["cone_apex_z"] = round(apex, 4)
        fits = prof.n_beams == n if ordered else prof.n_beams >= measured.size
        if need_rings:
            if fits:
                rings = _rings_from_structure(c, st, prof, top_of_raw, place, apex)
                sources["rings"] = st.source
            else:  # a given profile the structure does not fit
                from .rings import rings_of

                rings = rings_of(c, prof)
                sources["rings"] = "profile"
        if tracker is not None:
            tracker._remember(st, prof, top_of_raw, origin_z, given_prof, fits, sources,
                              details)
    if (need_plane or st is None) and normal is None:
        normal, plane_c, inliers = (plane_job.result() if plane_job is not None
                                    else fit_ground_plane(c.xyz, c.valid))
        details["plane_inliers"] = inliers
    if normal is not None and st is not None:
        plane_c -= float(normal @ origin)  # into the frame of the optical centre
    if st is None:
        off = c.valid & ((c.xyz.astype(np.float64) @ normal - plane_c) > 0.3)
        centre, how = optical_centre(c, None, off)
        origin = np.array(centre, dtype=np.float64)
        origin_z = float(origin[2])
        sources["origin_z"] = how
        if origin[0] or origin[1]:
            sources["origin_xy"] = how
        plane_c -= float(normal @ origin)
        if prof is None:
            rel = (c.xyz - np.float32([origin[0], origin[1], 0.0])) if (origin[0] or origin[1]) \
                else c.xyz
            far = np.flatnonzero(c.valid & (np.hypot(rel[:, 0], rel[:, 1]) > 4.0))
            el = _elevations(rel, _subsample(far, 4 * _FIT_POINTS), origin_z)
            peaks = _histogram_peaks(el) if el.size > 100 else np.zeros(0)
            if peaks.size < 2:
                raise DetectionError("the sensor could not be detected: no ring field, no scan "
                                     "or firing order and no beam peaks in the elevation "
                                     "angles; give sensor=<profile name> "
                                     f"({', '.join(list_sensors())})")
            built, err, worst = match_fan(peaks)
            if _accept(built, err, worst):
                prof, sources["sensor"] = built, "matched(elevation_histogram)"
                details["profile_error_deg"] = round(err, 3)
            else:
                prof, sources["sensor"] = _custom(peaks), "custom(elevation_histogram)"
        if need_rings:
            from .rings import estimate_rings

            rings = estimate_rings(c, prof, method="elevation", origin=tuple(origin))
            sources["rings"] = "elevation"
    assert prof is not None
    if normal is not None:
        roll0, pitch0 = roll_pitch_of_normal(normal)
    else:
        roll0 = pitch0 = 0.0
    roll = float(roll_deg) if _given(roll_deg) else roll0
    pitch = float(pitch_deg) if _given(pitch_deg) else pitch0
    sources["roll_deg"] = "given" if _given(roll_deg) else "plane_fit"
    sources["pitch_deg"] = "given" if _given(pitch_deg) else "plane_fit"
    if _given(sensor_height):
        height = float(sensor_height)
        sources["sensor_height"] = "given"
    else:
        height = float(-plane_c)  # the optical centre is the origin; the plane is below it
        sources["sensor_height"] = "plane_fit"
        if not height > 0.05:
            raise DetectionError(
                f"the sensor height could not be detected: the fitted ground plane lies "
                f"{-height:.2f} m above the optical centre; give sensor_height")
    # the scan's start azimuth in the levelled frame (the first valid point's)
    first = _first_valid(c.valid)
    p0 = rotation_rpy(roll, pitch) @ (c.xyz[first].astype(np.float64) - origin)
    yaw = float(np.degrees(np.arctan2(p0[1], p0[0]))) if np.hypot(p0[0], p0[1]) > 0 else 0.0
    return SensorSetup(prof, float(origin[2]), height, roll, pitch,
                       float(c.meta.get("intensity_scale", 1.0)), rings, sources, details, yaw,
                       (float(origin[0]), float(origin[1])))


def _custom(measured: np.ndarray) -> SensorProfile:
    el = np.sort(np.asarray(measured, dtype=np.float64))[::-1]
    keep = np.r_[True, np.diff(el) < -1e-6]
    el = np.clip(el[keep], -89.0, 89.0)
    return custom_sensor(f"custom-{el.size}", el, mount_height=1.73)


def detected_rings(cloud: Any, sensor: str | SensorProfile | None = AUTO) -> np.ndarray:
    """Top-down ring ids of every point: with a given profile :func:`pcground.rings.rings_of`,
    otherwise the rings :func:`detect_setup` finds (the mounting is not needed, so a frame
    whose ground cannot be fitted still gets its rings when it has a ring structure)."""
    from .rings import rings_of

    if _given(sensor):
        return rings_of(cloud, sensor)
    c = as_cloud(cloud)
    if not len(c):
        return np.zeros(0, np.int32)
    setup = detect_setup(c, AUTO, sensor_height=1.0, roll_deg=0.0, pitch_deg=0.0)
    return setup.rings
