"""``range_diff``: expected vs observed range difference of adjacent rings (Choi et al.).

On a flat surface at height ``H`` below the sensor, rings of elevations a and b (below the
horizon) land ``e = H / tan(-b) - H / tan(-a)`` apart in range; the observed step ``o`` shrinks
on rising surfaces and vanishes on vertical obstacles. Walking each azimuth slice from the
lowest beam outward, a step with ``o / e < ratio_min`` starts an obstacle (the border of Choi's
figure). ``H`` is the sensor height above the last ground point, so the test follows slopes;
the ring elevations are measured on the frame itself (any sensor, any calibration). As in
``ring_breakpoint``, ground seen again behind an obstacle is recovered, and points at most
``point_tol`` above their bin's ground level are ground.
"""

from __future__ import annotations

from dataclasses import dataclass

from pcground.methods import GroundSegmenter

from ._slices import SliceConfig, segment_slices


@dataclass(frozen=True)
class RangeDiffConfig(SliceConfig):
    """Configuration of :class:`RangeDiffSegmenter` (plus the slice / level / mount fields).

    Attributes
    ----------
    ratio_min : float
        Smallest observed / expected range step that continues the ground (default 0.4).
    """

    ratio_min: float = 0.4

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("ratio_min")


class RangeDiffSegmenter(GroundSegmenter):
    """Choi et al.'s range-difference test along vertical slices; see the module notes."""

    name = "range_diff"
    Config = RangeDiffConfig
    detects_sensor = True
    needs_rings = True

    def _segment(self, cloud, timings):
        cfg: RangeDiffConfig = self.config
        return segment_slices(cloud, cfg, timings, 1, float(cfg.ratio_min), 0.0)
