"""Shared driver of the vertical-slice baselines (``ring_breakpoint``, ``range_diff``)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pcground import limits

from ._common import LevelConfig, heights, resolve_mount


@dataclass(frozen=True)
class SliceConfig(LevelConfig):
    """Fields of the vertical-slice methods.

    Attributes
    ----------
    columns : int
        Azimuth slices per revolution (default 1024).
    step_tol : float
        Height step between adjacent rings that always continues the ground (range noise),
        metres (default 0.05).
    reacquire_rise : float
        After an obstacle, ground seen behind it may lie at most this much (plus
        ``level_tol``) above the last ground point, metres (default 0.3).
    """

    columns: int = 1024
    step_tol: float = 0.05
    reacquire_rise: float = 0.3

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("step_tol", "reacquire_rise")
        self._check("columns", isinstance(self.columns, int) and 8 <= self.columns <= 8192,
                    "must be an integer in [8, 8192]")


def segment_slices(cloud, cfg: SliceConfig, timings: dict, mode: int, ratio_min: float,
                   dot_min: float):
    from pcground._kernels import kernels
    label_by_level, slice_bins, walk_slices = kernels(
        "grid", "label_by_level", "slice_bins", "walk_slices")

    t0 = time.perf_counter()
    setup = resolve_mount(cloud, cfg, None, need_rings=True)
    rings = setup.rings
    t1 = time.perf_counter()
    xyz, h = heights(cloud, setup)
    n_rings = max(setup.sensor.n_beams, int(rings.max()) + 1 if rings.size else 1)
    limits.check("MAX_GRID_CELLS", n_rings * int(cfg.columns),
                 f"rings x columns ({n_rings} x {cfg.columns})")
    bins, low_h, low_d, ring_tan = slice_bins(xyz, h, rings, n_rings, int(cfg.columns))
    key = np.where(np.isfinite(ring_tan), ring_tan, np.inf)
    order = np.argsort(key, kind="stable").astype(np.int64)  # lowest beam first
    order = order[np.isfinite(key[order])]
    level = walk_slices(low_h, low_d, ring_tan, order, mode, setup.height, cfg.max_slope,
                        float(cfg.level_tol), ratio_min, dot_min, float(cfg.step_tol),
                        float(cfg.reacquire_rise))
    t2 = time.perf_counter()
    score, mask = label_by_level(bins, h, level.reshape(-1), 0.0, float(cfg.point_tol),
                                 float(cfg.softness))
    timings.update(detect=(t1 - t0) * 1e3, slices=(t2 - t1) * 1e3,
                   label=(time.perf_counter() - t2) * 1e3)
    return score, mask, {"detected": setup.to_dict()}
