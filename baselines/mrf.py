"""``mrf``: ground height by loopy belief propagation on a polar grid (Zhang et al. 2015).

The scan is binned into a polar grid whose cells hold vertical columns of height labels
(``label_step`` apart between ``label_min`` and ``label_max`` around the assumed plane): the
3-D polar grid of the paper. Each cell gets one of Zhang et al.'s slope-based initial
categories -- unknown (empty), probably ground, probably obstacle, probably obstacle border --
which set its unary cost over the height labels (see :func:`pcground._kernels.grid.mrf_unary`).
A truncated-linear pairwise cost makes neighbouring ground heights agree; min-sum loopy
belief propagation (``iterations`` sweeps, messages in O(L) by the distance transform)
estimates the ground height of every cell, including cells where the ground is hidden. Points
at most ``point_tol`` above their cell's ground height are ground; the score is the logistic of
that margin. Points beyond ``max_range`` use the outermost cell of their sector.

The paper's MATLAB reference took 145 s and 11 GB per HDL-64E frame; this implementation
keeps a few MB of messages and runs in tens of milliseconds (see ``docs/baselines.md``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pcground import limits
from pcground.methods import GroundSegmenter

from ._common import LevelConfig, heights, resolve_mount


@dataclass(frozen=True)
class MRFConfig(LevelConfig):
    """Configuration of :class:`MRFSegmenter` (plus ``LevelConfig`` / ``MountConfig``).

    Attributes
    ----------
    r_step : float
        Radial cell size, metres (default 1.0).
    n_sectors : int
        Angular sectors (default 120, i.e. 3 degrees).
    max_range : float
        Grid extent, metres (default 80).
    label_min, label_max, label_step : float
        Height labels around the assumed plane, metres (default -3, 4, 0.1).
    obstacle_range : float
        Height spread that makes a cell "probably obstacle", metres (default 0.3).
    smoothness : float
        Pairwise cost per label step between neighbouring cells (default 0.6).
    truncation : float
        Pairwise cost stops growing beyond this height difference, metres (default 1.0).
    w_ground, w_border, w_obstacle, w_below : float
        Unary weights per label step (defaults 2, 1, 0.2, 4).
    iterations : int
        Belief-propagation sweeps (default 12).
    """

    r_step: float = 1.0
    n_sectors: int = 120
    max_range: float = 80.0
    label_min: float = -3.0
    label_max: float = 4.0
    label_step: float = 0.1
    obstacle_range: float = 0.3
    smoothness: float = 0.6
    truncation: float = 1.0
    w_ground: float = 2.0
    w_border: float = 1.0
    w_obstacle: float = 0.2
    w_below: float = 4.0
    iterations: int = 12

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("r_step", "max_range", "label_step", "obstacle_range",
                             "smoothness", "truncation", "w_ground", "w_border", "w_below")
        self._check_positive("w_obstacle", allow_zero=True)
        self._check_finite("label_min", "label_max")
        self._check("label_max", self.label_max > self.label_min + self.label_step,
                    "must exceed label_min by more than one label_step")
        self._check("n_sectors", isinstance(self.n_sectors, int) and 4 <= self.n_sectors <= 2048,
                    "must be an integer in [4, 2048]")
        self._check("iterations", isinstance(self.iterations, int) and 1 <= self.iterations <= 200,
                    "must be an integer in [1, 200]")
        n_lab = (self.label_max - self.label_min) / self.label_step
        self._check("label_step", n_lab <= 400, "gives more than 400 height labels")
        n_cells = np.ceil(self.max_range / self.r_step) * self.n_sectors
        limits.check("MAX_GRID_CELLS", n_cells,
                     f"MRFConfig max_range / r_step x n_sectors ({self.max_range:g} / "
                     f"{self.r_step:g} x {self.n_sectors})")
        limits.check("MAX_MRF_STATES", n_cells * (n_lab + 1), "MRF cells x height labels")


class MRFSegmenter(GroundSegmenter):
    """Loopy-BP ground height on a polar grid; see the module notes."""

    name = "mrf"
    Config = MRFConfig
    detects_sensor = True

    def _segment(self, cloud, timings):
        from pcground._kernels import kernels
        cell_stats, label_by_level, lbp_ground, mrf_unary, polar_cells = kernels(
            "grid", "cell_stats", "label_by_level", "lbp_ground", "mrf_unary", "polar_cells")

        cfg: MRFConfig = self.config
        t0 = time.perf_counter()
        setup = resolve_mount(cloud, cfg, timings)
        t0 = time.perf_counter()
        xyz, h = heights(cloud, setup)
        n_rad = int(np.ceil(cfg.max_range / cfg.r_step))
        cells, _ = polar_cells(xyz, float(cfg.r_step), n_rad, int(cfg.n_sectors), True)
        n_cells = n_rad * cfg.n_sectors
        cnt, _, _, mn, mx = cell_stats(cells, h, n_cells)
        labels = np.arange(cfg.label_min, cfg.label_max + 1e-9, cfg.label_step)
        unary, _ = mrf_unary(cnt, mn, mx, n_rad, cfg.n_sectors, float(cfg.r_step), labels,
                             cfg.max_slope, float(cfg.obstacle_range), float(cfg.w_ground),
                             float(cfg.w_obstacle), float(cfg.w_border), float(cfg.w_below))
        t1 = time.perf_counter()
        best, _ = lbp_ground(unary, n_rad, cfg.n_sectors, float(cfg.smoothness),
                             float(cfg.truncation / cfg.label_step), int(cfg.iterations))
        level = labels[best]
        t2 = time.perf_counter()
        score, mask = label_by_level(cells, h, level, 0.0, float(cfg.point_tol),
                                     float(cfg.softness))
        timings.update(grid=(t1 - t0) * 1e3, bp=(t2 - t1) * 1e3,
                       label=(time.perf_counter() - t2) * 1e3)
        return score, mask, {"detected": setup.to_dict()}
