"""LAS / LAZ files through ``laspy`` (``pip install 'pcground[las]'``; LAZ needs ``lazrs``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .errors import FormatError

__all__ = ["read_las"]

log = logging.getLogger(__name__)


def _check_header(path: Path) -> None:
    """Check the LAS public header block before laspy reads it: a mutated VLR count or point
    count would have laspy loop over billions of records (or allocate for them)."""
    from .. import limits

    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        raise FormatError(f"{path} ({size} bytes): not a LAS file (no LASF header)")
    major, minor = head[24], head[25]
    header_size = int.from_bytes(head[94:96], "little")
    offset = int.from_bytes(head[96:100], "little")
    n_vlrs = int.from_bytes(head[100:104], "little")
    rec_len = int.from_bytes(head[105:107], "little")
    count = int.from_bytes(head[107:111], "little")
    if (major, minor) >= (1, 4) and len(head) >= 255:
        count = max(count, int.from_bytes(head[247:255], "little"))
    if major != 1 or minor > 4:
        raise FormatError(f"{path}: LAS version {major}.{minor} is not 1.0-1.4")
    if not 227 <= header_size <= offset <= size:
        raise FormatError(f"{path}: LAS header size {header_size} / point data offset {offset} "
                          f"do not fit the file ({size} bytes)")
    if n_vlrs * 54 > offset - header_size:
        raise FormatError(f"{path}: {n_vlrs} VLRs cannot fit in the {offset - header_size} "
                          "bytes before the point data")
    if rec_len == 0 or count * rec_len > limits.MAX_DECODED_BYTES:
        raise FormatError(f"{path}: {count} points of {rec_len} bytes: empty records or above "
                          "the cap pcground.limits.MAX_DECODED_BYTES")
    compressed = bool(head[104] & 0x80) or path.name.lower().endswith(".laz")
    if not compressed and count * rec_len > size - offset:
        raise FormatError(f"{path}: the header claims {count} points of {rec_len} bytes but "
                          f"only {size - offset} bytes follow (truncated)")
    if compressed:
        _check_chunk_table(path, offset, size)


def _check_chunk_table(path: Path, offset: int, size: int) -> None:
    """LAZ: the chunk table (its offset is the first 8 bytes of the point data) must lie in the
    file and count no more chunks than the file has bytes; lazrs would otherwise try to
    allocate for the count it reads, and abort the process when that fails."""
    with open(path, "rb") as f:
        f.seek(offset)
        raw = f.read(8)
        if len(raw) < 8:
            raise FormatError(f"{path}: LAZ point data ends before its chunk-table offset")
        table = int.from_bytes(raw, "little", signed=True)
        if table == -1:
            return  # written without a chunk table (streamed)
        if not offset + 8 <= table <= size - 8:
            raise FormatError(f"{path}: LAZ chunk table offset {table} is outside the file "
                              f"({size} bytes)")
        f.seek(table)
        version_chunks = f.read(8)
    n_chunks = int.from_bytes(version_chunks[4:8], "little")
    if n_chunks > size:
        raise FormatError(f"{path}: LAZ chunk table claims {n_chunks} chunks in a {size}-byte "
                          "file")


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
    _check_header(path)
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
        if "backend" in str(err).lower():
            raise ValueError(f"{path}: {err} (LAZ needs a backend: pip install "
                             "'pcground[las]')") from None
        raise FormatError(f"{path}: not a readable LAS / LAZ file: {err}") from None
    except Exception as err:  # the LAZ backend raises its own types (LazrsError ...)
        raise FormatError(f"{path}: not a readable LAS / LAZ file: {type(err).__name__}: "
                          f"{err}") from None
    dims = set(las.point_format.dimension_names)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if "intensity" in dims:
        fields.append(("intensity", "<u2"))
    if "gps_time" in dims:
        fields.append(("time", "<f8"))
    if "return_number" in dims:
        fields.append(("return_number", "u1"))
    pts = np.empty(len(las.points), dtype=fields)
    with np.errstate(over="ignore", invalid="ignore"):  # absurd scales: inf, invalid points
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
