"""PLY vertex files (ascii, binary little / big endian) keeping every scalar vertex property."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import limits
from ._atomic import atomic_write_bytes
from ._values import check_integers
from .errors import FormatError

__all__ = ["read_ply", "write_ply"]

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
              "u4": "uint", "f4": "float", "f8": "double"}


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """Read the ``vertex`` element of a PLY file as a structured array.

    Elements before ``vertex`` must have fixed-size properties; elements after it are ignored.

    Raises
    ------
    FormatError
        Not a PLY file, unsupported layout, or fewer bytes/values than the header declares.
    """
    path = Path(path)
    raw = path.read_bytes()
    if not raw.startswith(b"ply"):
        raise FormatError(f"{path}: not a PLY file (no 'ply' magic)")
    end = raw.find(b"end_header")
    if end < 0:
        raise FormatError(f"{path}: PLY header has no end_header")
    nl = raw.find(b"\n", end)
    body = raw[nl + 1:]
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for no, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        need = {"format": 3, "element": 3, "property": 3}.get(parts[0], 0)
        if len(parts) < need or (parts[0] == "property" and parts[1] == "list"
                                 and len(parts) < 5):
            raise FormatError(f"{path}: PLY header line {no} {line.strip()!r} is incomplete")
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            try:
                count = int(parts[2])
            except ValueError:
                raise FormatError(f"{path}: PLY element {parts[1]!r} count {parts[2]!r} is not "
                                  "an integer") from None
            if count < 0:
                raise FormatError(f"{path}: PLY element {parts[1]!r} count {count} is negative")
            elements.append((parts[1], count, []))
        elif parts[0] == "property":
            if not elements:
                raise FormatError(f"{path}: property before any element")
            if parts[1] == "list":
                elements[-1][2].append((parts[4], None))
            else:
                if parts[1] not in _PLY_TYPES:
                    raise FormatError(f"{path}: unknown PLY type {parts[1]!r}")
                if parts[2] in {p for p, _ in elements[-1][2]}:
                    raise FormatError(f"{path}: PLY property {parts[2]!r} appears twice")
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FormatError(f"{path}: unsupported PLY format {fmt!r}")
    order = "<" if fmt != "binary_big_endian" else ">"
    offset = 0
    text = body.decode("ascii", errors="replace").split() if fmt == "ascii" else None
    for name, count, props in elements:
        if any(t is None for _, t in props):
            if name == "vertex":
                raise FormatError(f"{path}: list properties in 'vertex' are not supported")
            raise FormatError(f"{path}: element {name!r} with list properties precedes 'vertex'")
        if not props:
            raise FormatError(f"{path}: PLY element {name!r} has no properties")
        dt = np.dtype([(p, order + t) for p, t in props])
        if count * dt.itemsize > limits.MAX_DECODED_BYTES:
            raise FormatError(f"{path}: {count} {name} records of {dt.itemsize} bytes exceed "
                              "the cap pcground.limits.MAX_DECODED_BYTES = "
                              f"{limits.MAX_DECODED_BYTES}")
        if name == "vertex":
            if text is not None:
                need = count * len(props)
                if len(text) - offset < need:
                    raise FormatError(
                        f"{path}: ascii PLY has {len(text) - offset} values, expected {need}"
                    )
                try:
                    vals = np.array(text[offset:offset + need], dtype=np.float64)
                except ValueError:
                    raise FormatError(f"{path}: ascii PLY vertex values are not all numbers") \
                        from None
                vals = vals.reshape(count, len(props))
                out = np.empty(count, dtype=dt.newbyteorder("="))
                for j, (p, t) in enumerate(props):
                    v = vals[:, j]
                    if t[0] in "iu":
                        check_integers(path, f"ascii PLY property {p!r}", v, np.dtype(t))
                    out[p] = v
                return out
            need = count * dt.itemsize
            if len(body) - offset < need:
                raise FormatError(
                    f"{path}: PLY is {len(raw)} bytes; {count} vertices of {dt.itemsize} bytes "
                    f"need {len(raw) - len(body) + offset + need} (truncated)"
                )
            out = np.frombuffer(body, dtype=dt, count=count, offset=offset)
            return out.astype(dt.newbyteorder("="))
        if text is not None:
            offset += count * len(props)
        else:
            offset += count * dt.itemsize
    raise FormatError(f"{path}: PLY file has no 'vertex' element")


def write_ply(path: str | os.PathLike, points: np.ndarray, *, binary: bool = True,
              protect: tuple = ()) -> Path:
    """Write a structured array (or an (N, 3|4) float array) as a PLY vertex file, atomically."""
    if points.dtype.names is None:
        a = np.asarray(points, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] not in (3, 4):
            raise ValueError(f"points has shape {a.shape}, expected (N, 3) or (N, 4)")
        names = ["x", "y", "z", "intensity"][: a.shape[1]]
        pts = np.empty(a.shape[0], dtype=[(n, "<f4") for n in names])
        for j, n in enumerate(names):
            pts[n] = a[:, j]
    else:
        pts = points
    props = []
    for f in pts.dtype.names:
        fdt = pts.dtype.fields[f][0]
        key = fdt.str.lstrip("<>|=")
        if fdt.shape or key not in _NP_TO_PLY:
            raise ValueError(f"field {f!r} of dtype {fdt} cannot be stored in PLY")
        props.append((f, key))
    head = (
        "ply\nformat " + ("binary_little_endian" if binary else "ascii") + " 1.0\n"
        "comment written by pcground\n"
        f"element vertex {pts.shape[0]}\n"
        + "".join(f"property {_NP_TO_PLY[k]} {f}\n" for f, k in props)
        + "end_header\n"
    ).encode("ascii")
    le = pts.astype(np.dtype([(f, "<" + k) for f, k in props]))
    if binary:
        body = le.tobytes()
    else:
        rows = [" ".join(repr(float(v)) if k.startswith("f") else str(int(v))
                         for v, (_, k) in zip(rec, props)) for rec in le]
        body = ("\n".join(rows) + ("\n" if rows else "")).encode("ascii")
    return atomic_write_bytes(path, head + body, protect=protect)
