"""PCD (Point Cloud Library) files: ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._atomic import atomic_write_bytes
from ._values import check_integers, is_number
from .errors import FormatError

__all__ = ["read_pcd", "write_pcd"]

_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
          ("U", 8): "u8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


def _parse_header(path: Path, raw: bytes) -> tuple[dict, int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise FormatError(f"{path}: PCD header ends before a DATA line ({len(raw)} bytes)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, pos


def _int(path: Path, h: dict, key: str, default: int | None = None, lo: int = 0) -> int:
    """An integer header value, checked (``lo`` is the smallest one allowed)."""
    vals = h.get(key)
    if vals is None:
        if default is None:
            raise FormatError(f"{path}: PCD header lacks {key}")
        return default
    if len(vals) != 1:
        raise FormatError(f"{path}: PCD header {key} needs one value, got {' '.join(vals)!r}")
    try:
        v = int(vals[0])
    except ValueError:
        raise FormatError(f"{path}: PCD header {key} {vals[0]!r} is not an integer") from None
    if v < lo:
        raise FormatError(f"{path}: PCD header {key} {v} must be >= {lo}")
    return v


def _dtype(path: Path, h: dict) -> np.dtype:
    for key in ("FIELDS", "SIZE", "TYPE"):
        if not h.get(key):
            raise FormatError(f"{path}: PCD header lacks {key}")
    fields, sizes, types = h["FIELDS"], h["SIZE"], h["TYPE"]
    counts = h.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise FormatError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    desc = []
    seen: dict[str, int] = {}
    for name, size, typ, count in zip(fields, sizes, types, counts):
        try:
            size_i, c = int(size), int(count)
        except ValueError:
            raise FormatError(f"{path}: PCD SIZE {size!r} / COUNT {count!r} of field {name!r} "
                              "is not an integer") from None
        key = (typ.upper(), size_i)
        if key not in _TYPES:
            raise FormatError(f"{path}: unsupported PCD field type {typ}{size} for {name!r}")
        if not 1 <= c <= 4096:
            raise FormatError(f"{path}: PCD COUNT {c} of field {name!r} must be in [1, 4096]")
        if name == "_":  # PCL padding
            name = f"_pad{len(desc)}"
        if name in seen:
            seen[name] += 1
            name = f"{name}_{seen[name]}"
        else:
            seen[name] = 0
        desc.append((name, "<" + _TYPES[key]) if c == 1 else (name, "<" + _TYPES[key], (c,)))
    return np.dtype(desc)


def _ascii_values(path: Path, text: list[str], dt: np.dtype, n: int, ncols: int) -> np.ndarray:
    try:
        vals = np.array(text[: n * ncols], dtype=np.float64).reshape(n, ncols)
    except ValueError:
        bad = next((t for t in text[: n * ncols] if not is_number(t)), "?")
        raise FormatError(f"{path}: ascii PCD value {bad!r} is not a number") from None
    pts = np.empty(n, dtype=dt)
    col = 0
    for f in dt.names:
        c = int(np.prod(dt[f].shape or (1,)))
        v = vals[:, col] if c == 1 else vals[:, col:col + c]
        if dt[f].base.kind in "iu":
            check_integers(path, f"ascii PCD field {f!r}", v, dt[f].base)
        pts[f] = v
        col += c
    return pts



def read_pcd(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """Read a PCD file.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    points : structured ndarray, shape (N,)
        One field per PCD field with its own dtype (e.g. ``ring`` uint16, ``timestamp``
        float64). Organised clouds keep row-major order.
    meta : dict
        ``width``, ``height``, ``viewpoint`` (7 floats), ``data`` (the storage kind).

    Raises
    ------
    FormatError
        Malformed header, truncated data or a corrupt compressed block; the message names the
        file, its size and what was expected.
    """
    from .. import limits

    path = Path(path)
    raw = path.read_bytes()
    h, pos = _parse_header(path, raw)
    dt = _dtype(path, h)
    width = _int(path, h, "WIDTH", lo=0)
    height = _int(path, h, "HEIGHT", default=1, lo=0)
    n = _int(path, h, "POINTS", default=width * height, lo=0)
    if width * height != n:
        raise FormatError(f"{path}: WIDTH*HEIGHT = {width * height} but POINTS = {n}")
    if n * dt.itemsize > limits.MAX_DECODED_BYTES:
        raise FormatError(f"{path}: {n} points of {dt.itemsize} bytes exceed the cap "
                          f"pcground.limits.MAX_DECODED_BYTES = {limits.MAX_DECODED_BYTES}")
    kind = h["DATA"][0].lower() if h["DATA"] else ""
    body = memoryview(raw)[pos:]
    if kind == "ascii":
        text = bytes(body).decode("ascii", errors="replace").split()
        ncols = sum(int(np.prod(dt[f].shape or (1,))) for f in dt.names)
        if len(text) < n * ncols:
            raise FormatError(
                f"{path}: ascii PCD ({len(raw)} bytes) holds {len(text)} values, expected "
                f"{n} points x {ncols} values"
            )
        pts = _ascii_values(path, text, dt, n, ncols)
    elif kind == "binary":
        need = n * dt.itemsize
        if len(body) < need:
            raise FormatError(
                f"{path}: binary PCD is {len(raw)} bytes; its {n} points of {dt.itemsize} bytes "
                f"need {pos + need} (truncated)"
            )
        pts = np.frombuffer(body, dtype=dt, count=n).copy()
    elif kind == "binary_compressed":
        if len(body) < 8:
            raise FormatError(f"{path}: binary_compressed PCD ({len(raw)} bytes) lacks sizes")
        csize, usize = np.frombuffer(body[:8], dtype="<u4")
        if usize != n * dt.itemsize:
            raise FormatError(
                f"{path}: uncompressed size {usize} != {n} points x {dt.itemsize} bytes"
            )
        if len(body) < 8 + csize:
            raise FormatError(
                f"{path}: binary_compressed PCD is {len(raw)} bytes; the compressed block needs "
                f"{pos + 8 + int(csize)} (truncated)"
            )
        from .._kernels import kernels
        lzf_decompress = kernels("lzf", "lzf_decompress")

        src = np.frombuffer(body[8:8 + int(csize)], dtype=np.uint8)
        out = np.empty(int(usize), dtype=np.uint8)
        got = lzf_decompress(src, out) if usize else 0
        if got != usize:
            raise FormatError(f"{path}: corrupt LZF block (got {got} of {usize} bytes)")
        pts = np.empty(n, dtype=dt)
        off = 0
        for f in dt.names:  # column-major ("structure of arrays") layout
            fdt = dt.fields[f][0]
            nbytes = n * fdt.itemsize
            pts[f] = np.frombuffer(out[off:off + nbytes].tobytes(), dtype=fdt.base,
                                   count=n * max(1, int(np.prod(fdt.shape)))).reshape(
                (n, *fdt.shape))
            off += nbytes
    else:
        raise FormatError(f"{path}: unsupported PCD DATA kind {kind!r}")
    try:
        vp = [float(v) for v in h.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])]
    except ValueError:
        raise FormatError(f"{path}: PCD VIEWPOINT {' '.join(h['VIEWPOINT'])!r} is not numbers") \
            from None
    if len(vp) != 7:
        raise FormatError(f"{path}: PCD VIEWPOINT needs 7 numbers, got {len(vp)}")
    return pts, {"width": width, "height": height, "viewpoint": vp, "data": kind}


def write_pcd(
    path: str | os.PathLike,
    points: np.ndarray,
    *,
    data: str = "binary",
    width: int | None = None,
    height: int = 1,
    protect: tuple = (),
) -> Path:
    """Write a structured array (or an (N, 3|4) float array) as PCD, atomically.

    Parameters
    ----------
    path : path-like
    points : ndarray
        Structured array (one PCD field per scalar field) or an (N, 3) / (N, 4) float array
        (x y z [intensity]).
    data : {"ascii", "binary", "binary_compressed"}
    width, height : int, optional
        Organisation; default ``width = N``, ``height = 1``.
    protect : tuple of path-like
        Paths never to overwrite.
    """
    if points.dtype.names is None:
        a = np.asarray(points, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] not in (3, 4):
            raise ValueError(f"points has shape {a.shape}, expected (N, 3) or (N, 4)")
        names = ["x", "y", "z", "intensity"][: a.shape[1]]
        pts = np.empty(a.shape[0], dtype=[(nm, "<f4") for nm in names])
        for j, nm in enumerate(names):
            pts[nm] = a[:, j]
    else:
        pts = np.ascontiguousarray(points)
    n = pts.shape[0]
    width = n if width is None else int(width)
    if width * height != n:
        raise ValueError(f"width*height = {width * height} != {n} points")
    inv = {v: k for k, v in _TYPES.items()}
    fields, sizes, types, counts = [], [], [], []
    for f in pts.dtype.names:
        fdt = pts.dtype.fields[f][0]
        base = fdt.base.newbyteorder("<") if fdt.base.byteorder == ">" else fdt.base
        key = inv.get(base.str.lstrip("<|=")) or inv.get(base.str[1:])
        if key is None:
            raise ValueError(f"field {f!r} has dtype {fdt} which PCD cannot store")
        fields.append(f)
        types.append(key[0])
        sizes.append(str(key[1]))
        counts.append(str(int(np.prod(fdt.shape)) if fdt.shape else 1))
    le = pts.astype(np.dtype([(f, pts.dtype.fields[f][0].base.newbyteorder("<"),
                               pts.dtype.fields[f][0].shape) for f in pts.dtype.names]))
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join(counts)}\nWIDTH {width}\nHEIGHT {height}\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode("ascii")
    if data == "ascii":
        rows = []
        for rec in le:
            vals = []
            for f in fields:
                v = np.atleast_1d(rec[f])
                vals.extend(repr(float(x)) if np.issubdtype(v.dtype, np.floating) else str(int(x))
                            for x in v)
            rows.append(" ".join(vals))
        body = ("\n".join(rows) + ("\n" if rows else "")).encode("ascii")
    elif data == "binary":
        body = le.tobytes()
    elif data == "binary_compressed":
        from .._kernels import kernels
        lzf_compress = kernels("lzf", "lzf_compress")

        soa = b"".join(np.ascontiguousarray(le[f]).tobytes() for f in fields)
        src = np.frombuffer(soa, dtype=np.uint8)
        out = np.empty(src.size + src.size // 32 + 16, dtype=np.uint8)
        got = lzf_compress(src, out) if src.size else 0
        if got < 0:  # pragma: no cover - the buffer bound above is the codec's worst case
            raise RuntimeError("LZF output buffer too small")
        body = np.array([got, src.size], dtype="<u4").tobytes() + out[:got].tobytes()
    else:
        raise ValueError(f"unknown PCD data kind {data!r}; use ascii, binary or binary_compressed")
    return atomic_write_bytes(path, head + body, protect=protect)
