"""Ring (laser index) recovery for clouds that come without a ring attribute.

Four strategies, chosen automatically by :func:`estimate_rings` (``method="auto"``):

``"organized"``
    The cloud is an organised image (``cloud.meta`` has ``width`` and ``height`` with
    ``height`` equal to the beam count): the ring is row index arithmetic, ``i // width``,
    flipped when row 0 turns out to be the lowest beam.
``"scan_order"``
    KITTI-ordered frames (ring by ring, azimuth increasing within a ring): the ring id is the
    number of times the azimuth crossed straight ahead going from [-90 deg, 0) into
    [0, 90 deg). Accepted only when it yields the profile's beam count (within two) with
    elevations falling ring by ring.
``"firing_order"``
    Firing-order clouds (nuScenes): point ``i`` comes from laser slot ``i % n_beams``; the
    slot-to-ring map is learnt from the elevation assignment of the points beyond the minimum
    range, which also gives near-range returns (ego body, no-return placeholders) the right
    ring.
``"elevation"``
    Anything else (firing-order clouds such as nuScenes or VLP-32C, merged clouds): each point
    goes to the beam whose elevation angle is nearest, after a 1-D Lloyd refinement of the
    beam centres on the data (absorbs per-unit calibration).

Rings are numbered **top beam = 0** unless ``numbering="native"`` asks for the sensor
profile's own numbering (e.g. nuScenes' HDL-32E counts from the bottom beam).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .cloud import Cloud, as_cloud
from .sensors import SensorProfile, get_sensor

__all__ = ["rings_of", "with_rings", "estimate_rings", "elevation_deg", "RING_METHODS"]

log = logging.getLogger(__name__)

RING_METHODS = ("auto", "organized", "scan_order", "firing_order", "elevation")


def elevation_deg(xyz: np.ndarray, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)):
    """Elevation angle in degrees of each point seen from ``origin``.

    Parameters
    ----------
    xyz : ndarray, (N, 3)
    origin : 3-tuple of float, metres

    Returns
    -------
    ndarray, float64, (N,)
    """
    d = np.asarray(xyz, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    return np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))


def _ring_elevation_medians(el: np.ndarray, rings: np.ndarray, n: int) -> np.ndarray:
    med = np.full(n, np.nan)
    order = np.argsort(rings, kind="stable")
    r_sorted = rings[order]
    bounds = np.searchsorted(r_sorted, np.arange(n + 1))
    for r in range(n):
        seg = el[order[bounds[r]:bounds[r + 1]]]
        if seg.size:
            med[r] = np.median(seg)
    return med


def _falls(med: np.ndarray, tolerance: float = 0.9) -> bool:
    """Whether at least ``tolerance`` of the steps between consecutive finite values of
    ``med`` (the rings' mean slopes, top first) go down; True with fewer than two. In Python
    over the rings' few values: the five numpy calls it took before cost 0.1 ms a frame after
    another method's work had run (2026-12-25)."""
    m = [v for v in np.asarray(med, dtype=np.float64).tolist() if math.isfinite(v)]
    if len(m) < 2:
        return True
    down = sum(1 for a, b in zip(m, m[1:]) if b - a < 0.0)
    return down / (len(m) - 1) >= tolerance


def _scan_order(cloud: Cloud, sensor: SensorProfile) -> np.ndarray | None:
    from ._kernels import kernels
    front_crossing_rings = kernels("rings", "front_crossing_rings")

    valid = np.ascontiguousarray(cloud.valid)
    rings = front_crossing_rings(cloud.xyz, valid)
    # the kernel's ids never fall along the scan (a count of crossings), so the last one is
    # the largest: no pass over every point's id (about 20 us less per KITTI frame of the
    # encoding alternated with Patchwork++, 2026-12-25)
    n = int(rings[-1]) + 1 if rings.size else 0
    if n > sensor.n_beams:
        rings, n = _merge_splinters(rings, valid, n)
    if n > sensor.n_beams or n < sensor.n_beams - 2:
        log.debug("scan order gives %d rings for a %d-beam sensor: rejected", n, sensor.n_beams)
        return None
    # the elevation check needs a hundred points per ring, not all of them
    stride = max(1, len(cloud) // (100 * max(n, 1)))
    mean = _ring_mean_slope(cloud.xyz, valid, rings, n, stride)
    if not _falls(mean):
        log.debug("scan-order rings do not fall in elevation: rejected")
        return None
    return rings


def _ring_mean_slope(xyz: np.ndarray, valid: np.ndarray, rings: np.ndarray, n: int,
                     stride: int) -> np.ndarray:
    """Per-ring mean of z / ||(x, y)|| (the tangent of the elevation) over every
    ``stride``-th point; NaN for rings without such a point (the kernel
    ``rings.ring_mean_slopes``: one pass over the sample, against about a dozen numpy passes
    over its copies, 158 us per KITTI frame)."""
    from ._kernels import kernels

    return kernels("rings", "ring_mean_slopes")(
        np.ascontiguousarray(xyz, dtype=np.float32), np.ascontiguousarray(valid, np.bool_),
        np.ascontiguousarray(rings, np.int32), int(n), int(stride))


def _merge_splinters(rings: np.ndarray, valid: np.ndarray, n: int, share: float = 0.02):
    """Fold "rings" of a handful of points into their neighbour in scan order.

    A stray point appended to (or inserted into) a scan-ordered cloud makes one more front
    crossing and so one more ring of a point or two; without this the whole frame would fall
    back to elevation rings. Rings with fewer valid points than ``share`` of the median ring
    join the ring before them (the first one: the ring after it).
    """
    counts = np.bincount(rings[valid], minlength=n)
    big = counts >= max(3.0, share * float(np.median(counts)))
    if big.all() or not big.any():
        return rings, n
    keep = np.flatnonzero(big)
    # each ring -> the nearest big ring at or before it, else the first big ring
    pos = np.searchsorted(keep, np.arange(n), side="right") - 1
    target = keep[np.maximum(pos, 0)]
    new_id = np.searchsorted(keep, target).astype(np.int32)
    log.debug("scan order: %d splinter ring(s) merged", int((~big).sum()))
    return new_id[rings], int(keep.size)


def _organized(cloud: Cloud, sensor: SensorProfile, elev) -> np.ndarray | None:
    w, h = cloud.meta.get("width"), cloud.meta.get("height")
    if not w or not h or int(w) * int(h) != len(cloud) or int(h) < 2:
        return None
    w, h = int(w), int(h)
    el = elev()
    rings = (np.arange(len(cloud), dtype=np.int64) // w).astype(np.int32)
    v = cloud.valid
    med = _ring_elevation_medians(el[v], rings[v], h)
    fin = np.isfinite(med)
    if fin.sum() >= 2:
        idx = np.flatnonzero(fin)
        # Row 0 lower than the last row: the rows count bottom-up, flip to top-down.
        if np.polyfit(idx, med[idx], 1)[0] > 0:
            rings = (h - 1 - rings).astype(np.int32)
    return rings


def _elevation(el: np.ndarray, fit: np.ndarray, sensor: SensorProfile,
               iterations: int = 10) -> np.ndarray:
    """Nearest-beam assignment after fitting the beam centres to the data.

    ``fit`` selects the points used to fit (valid and beyond the minimum range). The fit is a
    global offset followed by 1-D Lloyd steps with *medians*: in 1-D the nearest-centre cells
    are intervals, so on sorted elevations each step is a binary search.
    """
    centres = np.asarray(sensor.elevation_deg, dtype=np.float64)[::-1].copy()  # ascending
    nb = centres.size
    rings = np.zeros(el.shape[0], dtype=np.int32)
    ev = np.sort(el[fit & np.isfinite(el)])
    if nb == 1 or ev.size == 0:
        return rings

    def bounds(c: np.ndarray) -> np.ndarray:
        mids = 0.5 * (c[1:] + c[:-1])
        return np.concatenate([[0], np.searchsorted(ev, mids), [ev.size]])

    b = bounds(centres)
    lab = np.repeat(np.arange(nb), np.diff(b))
    centres = centres + np.median(ev - centres[lab])
    for _ in range(iterations):
        b = bounds(centres)
        lo, hi = b[:-1], b[1:]
        has = hi > lo
        new = centres.copy()
        new[has] = ev[(lo[has] + hi[has] - 1) // 2]
        if not np.all(np.diff(new) > 0):
            break
        moved = np.abs(new - centres).max()
        centres = new
        if moved < 1e-4:
            break
    fin = np.isfinite(el)
    mids = 0.5 * (centres[1:] + centres[:-1])
    rings[fin] = (nb - 1 - np.searchsorted(mids, el[fin])).astype(np.int32)
    return rings


def _firing_order(el_rings: np.ndarray, el: np.ndarray, reliable: np.ndarray, fallback: np.ndarray,
                  n_beams: int, agreement: float = 0.75) -> np.ndarray | None:
    """Rings of a firing-order cloud: point ``i`` comes from laser slot ``i % n_beams``.

    The slot-to-ring map is the per-slot majority of the elevation-assigned rings of the
    ``reliable`` points (slots without any fall back to the votes of ``fallback`` points); it is
    accepted when it is a permutation and agrees with at least ``agreement`` of the reliable
    votes. This also gives near-range returns, whose elevation is meaningless, the right ring.
    """
    n = el_rings.shape[0]
    if n < 4 * n_beams or n % n_beams:
        return None
    slots = np.arange(n) % n_beams
    if reliable.sum() < 2 * n_beams:
        return None
    strict = np.zeros((n_beams, n_beams), dtype=np.int64)
    np.add.at(strict, (slots[reliable], el_rings[reliable]), 1)
    support = strict.sum(axis=1)
    mapping = np.full(n_beams, -1, dtype=np.int64)
    known = support >= 3
    mapping[known] = strict[known].argmax(axis=1)
    if len(np.unique(mapping[known])) != known.sum():
        return None
    if strict[np.flatnonzero(known), mapping[known]].sum() < agreement * reliable.sum():
        return None
    # Slots without reliable returns: the free rings, in the order of the slots' median
    # elevation over whatever valid returns they have.
    rest = np.flatnonzero(~known)
    if rest.size:
        free = np.setdiff1d(np.arange(n_beams), mapping[known])  # ascending = top first
        med = np.array([
            np.median(el[(slots == k) & fallback]) if np.any((slots == k) & fallback) else -np.inf
            for k in rest
        ])
        mapping[rest[np.argsort(-med, kind="stable")]] = free
    return mapping[slots].astype(np.int32)


def estimate_rings(
    cloud,
    sensor: str | SensorProfile = "HDL-64E",
    *,
    method: str = "auto",
    numbering: str = "top_down",
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Recover the ring (laser) index of every point.

    Parameters
    ----------
    cloud : Cloud or anything :func:`pcground.as_cloud` accepts
        The scan. Organised clouds carry ``meta["width"]`` / ``meta["height"]`` (set by the
        PCD reader).
    sensor : str or SensorProfile
        The sensor profile: beam count and nominal elevations.
    method : {"auto", "organized", "scan_order", "firing_order", "elevation"}
        Strategy; ``"auto"`` tries organised, scan order, firing order, then elevation.
    numbering : {"top_down", "native"}
        ``"top_down"``: ring 0 is the top beam (pcground's convention). ``"native"``: the
        sensor profile's own numbering.
    origin : 3-tuple of float
        Optical centre in the cloud's frame, metres (used by elevation-based steps).

    Returns
    -------
    ndarray, int32, (N,)
        Ring ids in ``[0, sensor.n_beams)``. Invalid points get the ring of their neighbours in
        scan order (``scan_order``) or 0.

    Raises
    ------
    ValueError
        Unknown method/numbering, or a method that cannot apply (e.g. ``"organized"`` on an
        unorganised cloud, ``"scan_order"`` on a cloud not in scan order).
    """
    if method not in RING_METHODS:
        raise ValueError(f"unknown ring method {method!r}; valid: {', '.join(RING_METHODS)}")
    if numbering not in ("top_down", "native"):
        raise ValueError("numbering must be 'top_down' or 'native'")
    cloud = as_cloud(cloud)
    prof = get_sensor(sensor)
    if len(cloud) == 0:
        return np.zeros(0, dtype=np.int32)
    _el: list[np.ndarray] = []

    def el() -> np.ndarray:  # elevation angles, computed once and only when needed
        if not _el:
            with np.errstate(invalid="ignore"):
                _el.append(elevation_deg(cloud.xyz, origin))
        return _el[0]

    rings = None
    used = method
    if method in ("auto", "organized"):
        rings = _organized(cloud, prof, el)
        used = "organized"
        if rings is None and method == "organized":
            raise ValueError("cloud is not organised (needs meta width*height == N, height > 1)")
    if rings is None and method in ("auto", "scan_order"):
        rings = _scan_order(cloud, prof)
        used = "scan_order"
        if rings is None and method == "scan_order":
            raise ValueError(
                f"the cloud is not in {prof.n_beams}-ring scan order (front crossings do not give "
                f"{prof.n_beams} rings of falling elevation); use method='elevation'"
            )
    if rings is None:
        d = np.hypot(cloud.xyz[:, 0] - origin[0], cloud.xyz[:, 1] - origin[1])
        # Elevation is only meaningful well beyond the optical head's own radius.
        reliable = cloud.valid & (d >= max(prof.min_range, 5.0))
        if reliable.sum() < 8 * prof.n_beams:
            reliable = cloud.valid & (d >= prof.min_range)
        if reliable.sum() < 8 * prof.n_beams:
            reliable = cloud.valid
        el_rings = _elevation(el(), reliable, prof)
        used = "elevation"
        if method in ("auto", "firing_order"):
            rings = _firing_order(el_rings, el(), reliable, cloud.valid, prof.n_beams)
            used = "firing_order"
            if rings is None and method == "firing_order":
                raise ValueError(
                    f"the cloud is not in {prof.n_beams}-laser firing order (point i from laser "
                    f"slot i % {prof.n_beams}); use method='elevation'"
                )
        if rings is None:
            rings, used = el_rings, "elevation"
    log.debug("rings recovered by %s", used)
    if numbering == "native":
        rings = prof.to_native_rings(rings).astype(np.int32)
    return np.ascontiguousarray(rings, dtype=np.int32)


def rings_of(cloud, sensor: str | SensorProfile = "HDL-64E", rings=None) -> np.ndarray:
    """The one ring rule: top-down ring ids (top beam 0) of every point.

    ``rings`` when given, else the cloud's own ring attribute (converted from the sensor's
    native numbering where ``cloud.meta["ring_numbering"] == "native"``), else recovered by
    :func:`estimate_rings` with ``sensor``.

    Returns
    -------
    ndarray, int32, (N,), C-contiguous

    Raises
    ------
    ValueError
        ``rings`` of the wrong shape or not integers.
    """
    cloud = as_cloud(cloud)
    prof = get_sensor(sensor)
    if rings is None:
        rings = cloud.ring
        if rings is not None and cloud.meta.get("ring_numbering") == "native":
            rings = prof.from_native_rings(rings)
    if rings is None:
        return estimate_rings(cloud, prof)
    rings = np.asarray(rings)
    if rings.shape != (len(cloud),):
        raise ValueError(f"rings has shape {rings.shape}, expected ({len(cloud)},)")
    if rings.dtype.kind not in "iu":
        raise ValueError(f"rings must be integers, got {rings.dtype}")
    return np.ascontiguousarray(rings, dtype=np.int32)


def with_rings(cloud, sensor: str | SensorProfile = "HDL-64E"):
    """The cloud with top-down rings attached (``meta["ring_numbering"] = "top_down"``)."""
    cloud = as_cloud(cloud)
    return as_cloud(cloud, ring=rings_of(cloud, sensor), meta={"ring_numbering": "top_down"})
