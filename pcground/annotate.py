"""Semi-automatic ground annotation (paper Sec. III-B) and its browser tool.

The annotator marks a few ground points as seeds with a pen-like brush; from each seed the
label floods along its ring in both directions until a breakpoint: a point whose height
differs from the previous point's by more than ``t1`` (3 cm) or from the seed's by more than
``t2`` (7 cm), or (added here) a 3-D gap to the previous point larger than ``max_gap``. The
flood also stops at points that already carry the label, so strokes do not undo each other.

:func:`flood` is the library function; ``pcground annotate FILE --out LABELS`` serves the
interactive tool on the loopback interface (see :mod:`pcground.annotate_server`).

Labels are int8 per point: 1 ground, 0 not ground (the same files ``pcground label`` writes,
where -1 marks abstained points; flooding treats -1 as "not this label").
"""

from __future__ import annotations

import numpy as np

from .cloud import Cloud, as_cloud

__all__ = ["flood", "FloodIndex"]


class FloodIndex:
    """Ring / azimuth ordering of a cloud, computed once for many floods.

    Parameters
    ----------
    cloud : anything :func:`pcground.as_cloud` accepts
        Needs rings: the cloud's own, or recovered (:func:`pcground.autodetect.detected_rings`).
    sensor : str
        Sensor profile for ring recovery, or ``"auto"`` (default: detected).
    """

    def __init__(self, cloud, sensor: str = "auto") -> None:
        from ._kernels import kernels
        ring_order = kernels("flood", "ring_order")
        from .autodetect import detected_rings

        c = as_cloud(cloud)
        rings = detected_rings(c, sensor)
        self.cloud: Cloud = c
        self.rings = np.ascontiguousarray(rings, dtype=np.int64)
        self.n_rings = int(self.rings.max()) + 1 if self.rings.size else 0
        az = np.arctan2(c.xyz[:, 1].astype(np.float64), c.xyz[:, 0].astype(np.float64))
        az = np.where(np.isfinite(az), az, 0.0)
        self.order, self.start, self.pos = ring_order(self.rings, az,
                                                      np.ascontiguousarray(c.valid),
                                                      self.n_rings)


def flood(
    cloud,
    seeds,
    t1: float = 0.03,
    t2: float = 0.07,
    max_gap: float = 1.0,
    mode: str = "add",
    labels: np.ndarray | None = None,
    *,
    sensor: str = "HDL-64E",
    index: FloodIndex | None = None,
) -> np.ndarray:
    """Flood ground labels along the rings from seed points.

    Parameters
    ----------
    cloud : anything :func:`pcground.as_cloud` accepts
    seeds : int array
        Indices of the seed points.
    t1 : float
        Largest height step to the previous point along the ring, metres (paper: 0.03).
    t2 : float
        Largest height difference to the seed, metres (paper: 0.07).
    max_gap : float
        Largest 3-D distance to the previous point along the ring, metres.
    mode : {"add", "remove"}
        ``add`` floods 1 (ground), ``remove`` floods 0.
    labels : int8 array (N,), optional
        Current labels (not modified); default all 0.
    sensor : str
        Profile for ring recovery when the cloud has no rings.
    index : FloodIndex, optional
        Precomputed ordering (the annotation server keeps one per cloud).

    Returns
    -------
    int8 (N,)
        New labels.
    """
    from ._kernels import kernels
    flood_rings = kernels("flood", "flood_rings")

    if mode not in ("add", "remove"):
        raise ValueError(f"mode must be 'add' or 'remove', got {mode!r}")
    for name, v in (("t1", t1), ("t2", t2), ("max_gap", max_gap)):
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be a positive number of metres, got {v!r}")
    idx = index if index is not None else FloodIndex(cloud, sensor)
    n = len(idx.cloud)
    out = np.zeros(n, dtype=np.int8) if labels is None else np.array(labels, dtype=np.int8)
    if out.shape != (n,):
        raise ValueError(f"labels has shape {out.shape}, expected ({n},)")
    s = np.asarray(seeds).ravel()
    if s.size and (s.dtype.kind not in "iu" or s.min() < 0 or s.max() >= n):
        raise ValueError(f"seed indices must be integers in [0, {n})")
    flood_rings(idx.cloud.xyz, idx.rings, idx.order, idx.start, idx.pos,
                np.ascontiguousarray(s, dtype=np.int64), out, np.int8(1 if mode == "add" else 0),
                float(t1), float(t2), float(max_gap))
    return out
