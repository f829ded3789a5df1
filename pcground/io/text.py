"""Text point clouds: ``.xyz`` / ``.txt`` (and ``.csv``) -- one point per line.

Columns ``x y z [intensity [ring]]`` separated by white space, commas or semicolons; lines
starting with ``#`` or ``//`` are comments. A first line of names (``x,y,z,intensity,ring`` or
``X Y Z reflectivity laser_id``, any :data:`pcground.cloud.FIELD_ALIASES`) names the columns.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ._values import is_number
from .errors import FormatError

__all__ = ["read_text"]

_SPLIT = re.compile(r"[\s,;]+")


def read_text(path: str | os.PathLike) -> np.ndarray:
    """Read a text point cloud: (N, 3..5) float64, or a structured array when the file names
    its columns.

    Raises
    ------
    FormatError
        Ragged rows, values that are not numbers, fewer than 3 columns, or a file beyond
        :data:`pcground.limits.MAX_DECODED_BYTES` (counting 8 bytes a value).
    """
    from .. import limits

    path = Path(path)
    size = path.stat().st_size
    if size * 2 > limits.MAX_DECODED_BYTES:
        raise FormatError(f"{path}: {size} bytes of text exceed the cap "
                          "pcground.limits.MAX_DECODED_BYTES / 2")
    lines = [ln.strip() for ln in path.read_text(encoding="utf-8", errors="replace").splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith(("#", "//"))]
    names = None
    if lines and not is_number(_SPLIT.split(lines[0])[0]):
        names = [n.strip().strip('"').lower() for n in _SPLIT.split(lines[0]) if n.strip()]
        lines = lines[1:]
    rows = [[t for t in _SPLIT.split(ln) if t] for ln in lines]
    width = len(names) if names else (len(rows[0]) if rows else 3)
    for no, r in enumerate(rows, 2 if names else 1):
        if len(r) != width:
            raise FormatError(f"{path}: data line {no} has {len(r)} values, expected {width}")
    if width < 3:
        raise FormatError(f"{path}: {width} columns; a point needs at least x y z")
    try:
        a = np.array(rows, dtype=np.float64).reshape(len(rows), width)
    except ValueError:
        bad = next((t for r in rows for t in r if not is_number(t)), "?")
        raise FormatError(f"{path}: value {bad!r} is not a number") from None
    if names is None:
        if width > 5:
            raise FormatError(f"{path}: {width} unnamed columns; name them in a first line "
                              "(x y z intensity ring ...) or keep x y z [intensity [ring]]")
        return a
    if len(set(names)) != len(names):
        raise FormatError(f"{path}: repeated column names {names}")
    out = np.empty(len(a), dtype=[(n, "<f8") for n in names])
    for j, n in enumerate(names):
        out[n] = a[:, j]
    return out



def looks_like_points(path: str | os.PathLike) -> bool:
    """Whether a text file starts like a point cloud (so a folder listing can pass over
    ``calib.txt``, ``times.txt`` and notes): its first data line has at least 3 numbers, or
    names columns x, y and z."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096).decode("utf-8", errors="replace")
    except OSError:
        return False
    for ln in head.splitlines():
        ln = ln.strip()
        if not ln or ln.startswith(("#", "//")):
            continue
        toks = [t for t in _SPLIT.split(ln) if t]
        if len(toks) >= 3 and all(is_number(t) for t in toks):
            return True
        names = {t.strip('"').lower() for t in toks}
        return {"x", "y", "z"} <= names
    return False
