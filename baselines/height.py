"""``height``: a fixed height band above the assumed ground plane (Mertz et al.).

A point is ground when its height above the plane ``z = -sensor_height`` (in the levelled
frame) lies in ``[min_height, max_height]``. The score is a logistic function of the signed
distance to the nearer band edge, so it is 0.5 exactly at the edges and the mask equals
``score >= 0.5``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pcground.cloud import Cloud
from pcground.methods import GroundSegmenter

from ._common import MountConfig, resolve_mount


@dataclass(frozen=True)
class HeightConfig(MountConfig):
    """Configuration of :class:`HeightSegmenter` (plus the fields of ``MountConfig``).

    Attributes
    ----------
    max_height : float
        Upper edge of the ground band above the assumed ground plane, metres (default 0.25).
    min_height : float
        Lower edge, metres (default -0.6; returns far below the plane are not ground).
    softness : float
        Logistic scale of the score, metres (default 0.05).
    """

    max_height: float = 0.25
    min_height: float = -0.6
    softness: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_finite("max_height", "min_height")
        self._check_positive("softness")
        self._check("min_height", self.min_height < self.max_height, "must be < max_height")


def _levelled_z(xyz: np.ndarray, setup) -> np.ndarray:
    """z of the levelled frame only (float64): one row of the rotation."""
    r = setup.rotation[2]
    p = xyz.astype(np.float64)
    return r[0] * p[:, 0] + r[1] * p[:, 1] + r[2] * (p[:, 2] - setup.origin_z)


class HeightSegmenter(GroundSegmenter):
    """Height-band thresholding; see the module notes."""

    name = "height"
    Config = HeightConfig
    detects_sensor = True

    def _segment(self, cloud: Cloud, timings: dict[str, float]):
        cfg: HeightConfig = self.config
        setup = resolve_mount(cloud, cfg, timings)
        t0 = time.perf_counter()
        z = _levelled_z(cloud.xyz, setup) + setup.height
        margin = np.minimum(cfg.max_height - z, z - cfg.min_height)
        score = 1.0 / (1.0 + np.exp(-np.clip(margin / cfg.softness, -60, 60)))
        timings["threshold"] = (time.perf_counter() - t0) * 1e3
        return score.astype(np.float32), margin >= 0, {"detected": setup.to_dict()}
