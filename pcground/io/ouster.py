"""Ouster scans as clouds (shared by the Ouster pcap source and ouster-ros packet bags)."""

from __future__ import annotations

import numpy as np

from ..cloud import as_cloud

__all__ = ["ouster_cloud"]


def ouster_cloud(scan, info, lut, index: int, source: str):
    """An Ouster scan (LidarScan / LidarFrame) as an organised Cloud: row = beam (top first),
    zero-range pixels as all-zero invalid points, reflectivity (else signal) as intensity,
    the column time stamps per point; the first return of dual-return profiles."""
    from ouster.sdk import core

    rng = scan.field(core.ChanField.RANGE)
    xyz = lut(rng).astype(np.float32)  # (rows, cols, 3), metres
    h, w = rng.shape
    xyz[rng <= 0] = 0.0  # the all-zero "no return" placeholder
    fields = set(scan.fields)
    native = "REFLECTIVITY" if "REFLECTIVITY" in fields else "SIGNAL"
    inten = scan.field(getattr(core.ChanField, native))
    times = np.broadcast_to(np.asarray(scan.timestamp, np.float64)[None, :], (h, w))
    meta = {"source": source, "index": index, "width": w, "height": h, "n_rings": h,
            "stamp_ns": int(scan.timestamp[0]), "product": str(info.prod_line),
            "partial": False, "dual_return": "RANGE2" in fields, "ring_numbering": "top_down",
            "native_intensity": native}
    ring = np.repeat(np.arange(h, dtype=np.int32), w)
    return as_cloud(xyz.reshape(-1, 3), intensity=inten.reshape(-1), ring=ring,
                    time=times.reshape(-1), meta=meta)
