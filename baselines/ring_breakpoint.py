"""``ring_breakpoint``: breakpoints along vertical slices (Petrovskaya & Thrun; Wojke &
Haeselich).

Each azimuth slice holds the lowest point of every ring in it. Walking the slice from the
lowest beam outward, points A, B, C of adjacent rings give vectors AB and BC; a breakpoint
(obstacle) is where the normalised dot product of AB and BC drops below ``cos(bend_deg)`` or
BC rises steeper than ``max_slope_deg``. Unlike the original, the walk does not stop there:
a later point whose step passes and whose height continues the last ground point within the
slope limit is ground again (ground seen behind an obstacle). Every point is then ground when
it lies at most ``point_tol`` above its bin's ground level.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcground.methods import GroundSegmenter

from ._slices import SliceConfig, segment_slices


@dataclass(frozen=True)
class RingBreakpointConfig(SliceConfig):
    """Configuration of :class:`RingBreakpointSegmenter` (plus the slice / level / mount
    fields).

    Attributes
    ----------
    bend_deg : float
        Largest bend between AB and BC that continues the ground, degrees (default 25).
    """

    bend_deg: float = 25.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("bend_deg")
        self._check("bend_deg", self.bend_deg < 90, "must be < 90 degrees")


class RingBreakpointSegmenter(GroundSegmenter):
    """Vertical-slice breakpoint detection; see the module notes."""

    name = "ring_breakpoint"
    Config = RingBreakpointConfig
    detects_sensor = True
    needs_rings = True

    def _segment(self, cloud, timings):
        cfg: RingBreakpointConfig = self.config
        return segment_slices(cloud, cfg, timings, 0, 0.0, float(np.cos(np.radians(cfg.bend_deg))))
