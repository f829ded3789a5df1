"""``polar_grid``: grid-cell height statistics (Li et al.; Asvadi et al. as a variant).

``variant="li"`` (Li et al.): a polar cell is ground-like when its mean height lies in
``[-mean_band, mean_band]`` around the assumed plane, **or** its height std is below
``std_max``, **or** its max - min is below ``range_max``. ``variant="asvadi"`` (Asvadi et
al.): square cells of ``cell_size``; ground-like when the mean height is below ``mean_band``
**and** the std below ``std_max``.

The cell tests alone call flat car roofs and walls' tops ground, so the candidate level of
each ground-like cell (its lowest point) is accepted only when it continues the ground of the
cells nearer to the sensor within the slope limit (a walk outward along each sector, from the
assumed plane at the sensor; orthogonal cells use the polar walk of their centre's sector).
Points at most ``point_tol`` above their cell's accepted (or carried) level are ground; the
score is the logistic of that margin.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pcground import limits
from pcground.methods import GroundSegmenter

from ._common import LevelConfig, heights, resolve_mount


@dataclass(frozen=True)
class PolarGridConfig(LevelConfig):
    """Configuration of :class:`PolarGridSegmenter` (plus ``LevelConfig`` / ``MountConfig``).

    Attributes
    ----------
    variant : {"li", "asvadi"}
        Cell test and grid (polar or square), see the module notes.
    r_step : float
        Radial size of a polar cell, metres (default 1.0).
    n_sectors : int
        Angular sectors (default 180, i.e. 2 degrees).
    max_range : float
        Grid extent, metres (default 100); farther points use the assumed plane.
    cell_size : float
        Square cell side for ``asvadi``, metres (default 0.5).
    mean_band : float
        Mean-height test, metres (default 0.3).
    std_max : float
        Height std test, metres (default 0.05).
    range_max : float
        Max - min test, metres (default 0.15).
    """

    variant: str = "li"
    r_step: float = 1.0
    n_sectors: int = 180
    max_range: float = 100.0
    cell_size: float = 0.5
    mean_band: float = 0.3
    std_max: float = 0.05
    range_max: float = 0.15

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check("variant", self.variant in ("li", "asvadi"), "must be 'li' or 'asvadi'")
        self._check_positive("r_step", "max_range", "cell_size", "mean_band", "std_max",
                             "range_max")
        self._check("n_sectors", isinstance(self.n_sectors, int) and 4 <= self.n_sectors <= 4096,
                    "must be an integer in [4, 4096]")
        limits.check("MAX_GRID_CELLS", np.ceil(self.max_range / self.r_step) * self.n_sectors,
                     "PolarGridConfig polar cells (max_range / r_step x n_sectors)")
        if self.variant == "asvadi":
            limits.check("MAX_GRID_CELLS", np.ceil(2 * self.max_range / self.cell_size) ** 2,
                         "PolarGridConfig square cells ((2 max_range / cell_size)^2)")


class PolarGridSegmenter(GroundSegmenter):
    """Cell statistics plus slope-consistent ground level; see the module notes."""

    name = "polar_grid"
    Config = PolarGridConfig
    detects_sensor = True

    def _segment(self, cloud, timings):
        from pcground._kernels import kernels
        cell_stats, label_by_level, polar_cells, propagate_levels, square_cells = kernels(
            "grid", "cell_stats", "label_by_level", "polar_cells", "propagate_levels",
            "square_cells")

        cfg: PolarGridConfig = self.config
        t0 = time.perf_counter()
        setup = resolve_mount(cloud, cfg, timings)
        t0 = time.perf_counter()
        xyz, h = heights(cloud, setup)
        n_rad = int(np.ceil(cfg.max_range / cfg.r_step))
        pcell, _ = polar_cells(xyz, float(cfg.r_step), n_rad, int(cfg.n_sectors), False)
        n_polar = n_rad * cfg.n_sectors
        if cfg.variant == "li":
            cnt, mean, std, mn, mx = cell_stats(pcell, h, n_polar)
            cand = (cnt > 0) & ((np.abs(mean) <= cfg.mean_band) | (std <= cfg.std_max)
                                | (mx - mn <= cfg.range_max))
            t1 = time.perf_counter()
            level, _ = propagate_levels(mn, cand, n_rad, cfg.n_sectors, float(cfg.r_step),
                                        cfg.max_slope, float(cfg.level_tol))
            bins = pcell
        else:
            qcell, k = square_cells(xyz, float(cfg.cell_size), float(cfg.max_range))
            cnt, mean, std, mn, mx = cell_stats(qcell, h, k * k)
            q_ok = (cnt > 0) & (mean <= cfg.mean_band) & (std <= cfg.std_max)
            # the polar walk checks slope consistency of the square cells' minima
            pq = np.where(qcell >= 0, qcell, 0)
            cand_pts = q_ok[pq] & (qcell >= 0)
            cand_level = np.full(n_polar, np.inf)
            np.minimum.at(cand_level, pcell[(pcell >= 0) & cand_pts],
                          mn[pq][(pcell >= 0) & cand_pts])
            cand = np.isfinite(cand_level)
            t1 = time.perf_counter()
            level, _ = propagate_levels(np.where(cand, cand_level, 0.0), cand, n_rad,
                                        cfg.n_sectors, float(cfg.r_step), cfg.max_slope,
                                        float(cfg.level_tol))
            # a point's level: its square cell's minimum when that is consistent, else polar
            qlevel = np.where(q_ok, mn, np.nan)
            pl = np.where(pcell >= 0, level[np.maximum(pcell, 0)], 0.0)
            ql = qlevel[pq]
            use_q = (qcell >= 0) & np.isfinite(ql) & (np.abs(ql - pl) <= cfg.level_tol)
            per_point = np.where(use_q, ql, pl)
            bins = np.arange(len(h), dtype=np.int32)
            level = per_point
        t2 = time.perf_counter()
        score, mask = label_by_level(bins, h, level, 0.0, float(cfg.point_tol),
                                     float(cfg.softness))
        timings.update(cells=(t1 - t0) * 1e3, levels=(t2 - t1) * 1e3,
                       label=(time.perf_counter() - t2) * 1e3)
        return score, mask, {"detected": setup.to_dict()}
