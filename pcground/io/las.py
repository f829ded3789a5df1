"""LAS / LAZ files through ``laspy`` (``pip install 'pcground[las]'``; LAZ needs ``lazrs``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .errors import FormatError

__all__ = ["read_las"]

log = logging.getLogger(__name__)


def read_las(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """Read a LAS / LAZ file.

    Returns
    -------
    points : structured ndarray (N,)
        ``x y z`` (float64, metres, scaled and offset as the header says), ``intensity``
        (uint16, LAS's native 16-bit scale), ``time`` (GPS time, float64) and
        ``return_number`` where the point format has them; ``ring`` from ``scanner_channel``
        is not a laser index and is not read.
    info : dict
        ``point_format``, ``version``, ``offsets``.

    Raises
    ------
    ValueError
        laspy (or, for LAZ, a LAZ backend) is not installed; :class:`FormatError` for a file
        laspy cannot read.
    """
    from .. import limits

    try:
        import laspy
    except ImportError:
        raise ValueError(f"{path}: reading LAS / LAZ needs laspy: "
                         "pip install 'pcground[las]'") from None
    path = Path(path)
    try:
        with laspy.open(path) as reader:
            n = int(reader.header.point_count)
            rec = int(reader.header.point_format.size)
            if n * max(rec, 32) > limits.MAX_DECODED_BYTES:
                raise FormatError(f"{path}: {n} points exceed the cap "
                                  f"pcground.limits.MAX_DECODED_BYTES")
            las = reader.read()
    except FormatError:
        raise
    except laspy.errors.LaspyException as err:
        msg = str(err)
        if "backend" in msg.lower() or "laz" in msg.lower():
            raise ValueError(f"{path}: {msg} (LAZ needs a backend: pip install "
                             "'pcground[las]')") from None
        raise FormatError(f"{path}: not a readable LAS file: {msg}") from None
    except (OSError, ValueError) as err:
        raise FormatError(f"{path}: not a readable LAS file: {err}") from None
    dims = set(las.point_format.dimension_names)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if "intensity" in dims:
        fields.append(("intensity", "<u2"))
    if "gps_time" in dims:
        fields.append(("time", "<f8"))
    if "return_number" in dims:
        fields.append(("return_number", "u1"))
    pts = np.empty(len(las.points), dtype=fields)
    pts["x"], pts["y"], pts["z"] = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)
    if "intensity" in dims:
        pts["intensity"] = np.asarray(las.intensity)
    if "gps_time" in dims:
        pts["time"] = np.asarray(las.gps_time)
    if "return_number" in dims:
        pts["return_number"] = np.asarray(las.return_number)
    far = float(np.abs(np.c_[pts["x"], pts["y"]]).max()) if len(pts) else 0.0
    if far > 10_000:
        log.warning("%s: coordinates reach %.0f m from the origin: a georeferenced cloud, not "
                    "a scan in the sensor frame (ground methods assume the sensor at 0, 0, 0)",
                    path, far)
    info = {"point_format": int(las.header.point_format.id),
            "version": str(las.header.version), "offsets": list(map(float, las.header.offsets))}
    return pts, info
