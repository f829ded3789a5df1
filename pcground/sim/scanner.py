"""The scanner: beams of a sensor profile ray-cast into a :class:`~pcground.sim.Scene`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cloud import Cloud, as_cloud
from ..geometry import rotation_rpy
from ..sensors import SensorProfile, get_sensor
from .scenes import CLASSES, GROUND_CLASSES, Scene

__all__ = ["Mount", "scan", "to_semantickitti", "write_dataset"]


@dataclass(frozen=True)
class Mount:
    """Sensor mount pose.

    Attributes
    ----------
    height : float or None
        Optical centre above the terrain at the origin, metres; ``None`` takes the profile's.
    roll_deg, pitch_deg, yaw_deg : float
        Rotation of the sensor relative to level (roll about x, pitch about y, yaw about z),
        degrees. A point in the sensor frame maps to the levelled frame by
        ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (the same convention the baselines' ``roll_deg`` /
        ``pitch_deg`` undo).
    """

    height: float | None = None
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def rotation(self) -> np.ndarray:
        """(3, 3) float64 sensor-to-world rotation."""
        return rotation_rpy(self.roll_deg, self.pitch_deg, self.yaw_deg)


def _azimuth_bins(prims: np.ndarray, origin: np.ndarray, n_bins: int):
    """CSR lists of the primitives whose xy footprint overlaps each azimuth bin."""
    lists: list[list[int]] = [[] for _ in range(n_bins)]
    width = 2 * np.pi / n_bins
    for j, p in enumerate(prims):
        reach = float(np.hypot(p[4], p[5])) + 0.05
        dx, dy = p[1] - origin[0], p[2] - origin[1]
        d = float(np.hypot(dx, dy))
        if d <= reach * 1.05:
            bins = range(n_bins)
        else:
            half = np.arcsin(min(1.0, reach / d))
            az = np.arctan2(dy, dx)
            lo = int(np.floor((az - half + np.pi) / width))
            hi = int(np.floor((az + half + np.pi) / width))
            bins = [k % n_bins for k in range(lo, hi + 1)]
        for k in bins:
            lists[k].append(j)
    start = np.zeros(n_bins + 1, dtype=np.int64)
    start[1:] = np.cumsum([len(v) for v in lists])
    items = np.fromiter((j for v in lists for j in v), dtype=np.int64, count=int(start[-1]))
    return start, items


def scan(
    scene: Scene,
    sensor: str | SensorProfile = "HDL-64E",
    *,
    seed: int = 0,
    mount: Mount | None = None,
    return_semantic: bool = True,
) -> tuple[Cloud, np.ndarray]:
    """Simulate one revolution of ``sensor`` in ``scene``.

    Parameters
    ----------
    scene : Scene
        From :mod:`pcground.sim.scenes`.
    sensor : str or SensorProfile
        Beam elevations, azimuth resolution, range limits and noise, dropout, intensity.
    seed : int
        Seeds range noise, dropout, intensity noise and per-beam azimuth offsets; the same
        (scene, sensor, seed, mount) always gives the same cloud.
    mount : Mount, optional
        Sensor height and tilt (default: profile height, level).

    Returns
    -------
    cloud : Cloud
        Points in the **sensor frame** (metres), in native sensor order (ring by ring from the
        top beam, azimuth increasing from straight ahead, as KITTI stores scans), with
        attributes ``intensity`` in [0, 1], ``ring`` (0 = top beam), ``time`` (s within the
        revolution, 10 Hz) and ``semantic`` (class ids, :data:`pcground.sim.CLASSES`).
    ground : ndarray, bool, (N,)
        Exact ground truth: the return hit a traversable surface (road, parking, sidewalk,
        curb, other-ground, lane marking, terrain).
    """
    from .._kernels import kernels
    cast_rays = kernels("raycast", "cast_rays")

    prof = get_sensor(sensor)
    mount = mount or Mount()
    rng = np.random.default_rng(seed)
    height = prof.mount_height if mount.height is None else float(mount.height)
    if not np.isfinite(height) or height <= 0:
        raise ValueError(f"mount height must be positive, got {height}")
    n_az = prof.points_per_ring
    el = prof.elevation_rad
    offsets = rng.uniform(0, 2 * np.pi / n_az, prof.n_beams)  # per-beam firing phase
    az = (np.arange(n_az)[None, :] * (2 * np.pi / n_az) + offsets[:, None])  # (R, A) in [0, 2pi)
    az = np.where(az >= np.pi, az - 2 * np.pi, az)  # atan2 convention, order kept (0 -> 2pi)
    ce = np.cos(el)[:, None]
    d_sensor = np.stack([ce * np.cos(az), ce * np.sin(az),
                         np.broadcast_to(np.sin(el)[:, None], az.shape)], axis=-1).reshape(-1, 3)
    rot = mount.rotation()
    d_world = np.ascontiguousarray(d_sensor @ rot.T)
    origin = np.array([0.0, 0.0, float(scene.ground_height(0.0, 0.0)) + height])
    start, items = _azimuth_bins(scene.prims, origin, 720)
    hf = scene.height
    gy, gx = np.gradient(hf.astype(np.float64), scene.res)
    lip = float(max(np.abs(gx).max(), np.abs(gy).max()) * 1.25 + 0.05)
    t, cls, alb, cosi = cast_rays(
        d_world, origin, np.ascontiguousarray(hf, dtype=np.float64), scene.classes,
        np.ascontiguousarray(scene.albedo, dtype=np.float64), scene.x0, scene.y0, scene.res,
        lip, np.ascontiguousarray(scene.prims, dtype=np.float64), start, items, 720,
        prof.max_range * 1.05,
    )
    m = t.shape[0]
    noisy = t + rng.normal(0.0, prof.range_noise, m)
    # Dropout grows with range and at grazing incidence; dark surfaces drop more far out.
    p_drop = prof.dropout + 0.25 * (t / prof.max_range) ** 2 + 0.3 * np.clip(0.08 - cosi, 0, 1)
    keep = (t > 0) & (noisy >= prof.min_range) & (noisy <= prof.max_range)
    keep &= rng.random(m) >= p_drop
    keep &= alb * cosi / np.maximum(t / 40.0, 1.0) ** 2 > 0.003  # too faint to return
    idx = np.flatnonzero(keep)
    xyz = (d_sensor[idx] * noisy[idx, None]).astype(np.float32)
    inten = np.clip(alb[idx] * (0.35 + 0.65 * cosi[idx]) + rng.normal(0, 0.03, idx.size), 0, 1)
    rings = (idx // n_az).astype(np.int32)
    time = ((az.reshape(-1)[idx] % (2 * np.pi)) / (2 * np.pi) * 0.1).astype(np.float64)
    semantic = cls[idx].astype(np.int32)
    ground = np.isin(semantic, np.fromiter(GROUND_CLASSES, dtype=np.int32))
    attrs = {"intensity": inten.astype(np.float32), "ring": rings, "time": time}
    if return_semantic:
        attrs["semantic"] = semantic
    meta = {"source": "pcground.sim", "scene": scene.name, "scene_seed": scene.seed,
            "seed": seed, "sensor": prof.name, "mount_height": height,
            "mount": {"roll_deg": mount.roll_deg, "pitch_deg": mount.pitch_deg,
                      "yaw_deg": mount.yaw_deg}}
    return as_cloud(xyz, attrs=attrs, meta=meta), ground


def to_semantickitti(semantic: np.ndarray) -> np.ndarray:
    """Map simulator class ids to SemanticKITTI ids (curb 47 -> sidewalk 48), uint32."""
    out = np.asarray(semantic).astype(np.uint32).copy()
    out[out == CLASSES["curb"]] = CLASSES["sidewalk"]
    return out


def write_dataset(out, n_frames: int = 5, *, scene: str = "urban",
                  sensor: str | SensorProfile = "HDL-64E", seed: int = 0,
                  mount: Mount | None = None) -> list:
    """Write ``n_frames`` simulated scans as KITTI ``<i>.bin`` with SemanticKITTI ``.label``
    ground truth (curb mapped to sidewalk), seeds ``seed .. seed + n_frames - 1``.

    Returns the list of written ``.bin`` paths. Files are written atomically.
    """
    from pathlib import Path

    from ..io import write_kitti_bin, write_label
    from .scenes import make_scene

    out = Path(out)
    paths = []
    for k in range(int(n_frames)):
        s = seed + k
        cloud, _ = scan(make_scene(scene, seed=s), sensor=sensor, seed=s, mount=mount)
        p = out / f"{scene}_{s:06d}.bin"
        write_kitti_bin(p, cloud.to_numpy(("intensity",)))
        write_label(out / f"{scene}_{s:06d}.label", to_semantickitti(cloud.attrs["semantic"]))
        paths.append(p)
    return paths
