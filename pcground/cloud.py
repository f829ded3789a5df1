"""The point-cloud data model and the library's single input boundary, :func:`as_cloud`.

Every public entry point of pcground calls :func:`as_cloud` first, so every method sees the
same validated representation:

* ``xyz`` -- float32, shape (N, 3), C-contiguous, metres, sensor at the origin, x forward,
  y left, z up.
* ``attrs`` -- a dict of per-point attributes, each a 1-D array of length N (``intensity``,
  ``ring``, ``time``, ``semantic`` ...).
* ``valid`` -- (N,) bool: the point is finite in x, y, z and is not the all-zero "no return"
  placeholder that organised sensors (Ouster, some drivers) write.

Policy for bad rows: non-finite rows (NaN / inf in x, y or z) and all-zero rows are *kept* in
their input position so that every per-point output stays aligned with the caller's array;
they are marked ``valid=False`` and every segmenter labels them not-ground with score 0.

``as_cloud`` never imports open3d: Open3D objects are recognised by their type's module and
read through their public attributes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Cloud", "as_cloud", "FIELD_ALIASES", "input_kind", "intensity_scale",
           "INTENSITY_SCALES", "TINY_INTENSITY"]

#: Accepted field names (lower case) for each canonical attribute.
FIELD_ALIASES: dict[str, tuple[str, ...]] = {
    "intensity": ("intensity", "remission", "reflectivity", "signal", "i"),
    "ring": ("ring", "channel", "laser_id", "ring_id", "beam", "laser"),
    "time": ("time", "timestamp", "t", "time_offset"),
}
_XYZ_NAMES = ("x", "y", "z")


@dataclass(frozen=True, eq=False)
class Cloud:
    """A validated point cloud.

    Parameters
    ----------
    xyz : ndarray, float32, shape (N, 3)
        Point coordinates in metres (x forward, y left, z up), C-contiguous.
    attrs : dict of str to ndarray
        Per-point attributes, each of shape (N,).
    valid : ndarray, bool, shape (N,)
        Finite, non-placeholder points.
    meta : dict
        Free-form information about the source, e.g. ``{"width": W, "height": H}`` for an
        organised cloud, ``{"path": ...}`` for a file read by :mod:`pcground.io`.

    Notes
    -----
    Construct through :func:`as_cloud`, which validates. The arrays are made read-only so a
    ``Cloud`` can be shared safely between segmenters.
    """

    xyz: np.ndarray
    attrs: dict[str, np.ndarray] = field(default_factory=dict)
    valid: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.valid is None:
            object.__setattr__(self, "valid", _valid_rows(self.xyz, self.attrs.get("intensity")))

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def n(self) -> int:
        """Number of points."""
        return len(self)

    @property
    def intensity(self) -> np.ndarray | None:
        """(N,) float32 intensity, or None when the cloud has none."""
        return self.attrs.get("intensity")

    @property
    def ring(self) -> np.ndarray | None:
        """(N,) int32 laser (ring) index, or None when unknown.

        As given: pcground numbers the top (highest elevation) beam 0, except where
        ``meta["ring_numbering"] == "native"`` (the nuScenes reader sets it: the sensor's own
        numbering). :func:`pcground.rings.rings_of` gives top-down rings for any cloud.
        """
        return self.attrs.get("ring")

    @property
    def time(self) -> np.ndarray | None:
        """(N,) float64 per-point time stamp, or None."""
        return self.attrs.get("time")

    @property
    def all_valid(self) -> bool:
        """True when every point is valid."""
        return bool(self.valid.all())

    @property
    def n_valid(self) -> int:
        """Number of valid points, counted on first use (the cloud's arrays are not changed
        in place: :func:`as_cloud` makes them read-only)."""
        n = self.__dict__.get("_n_valid")
        if n is None:
            n = int(np.count_nonzero(self.valid))
            object.__setattr__(self, "_n_valid", n)
        return n

    def with_attrs(self, **attrs: np.ndarray) -> Cloud:
        """Return a new cloud sharing ``xyz`` with attributes added or replaced."""
        new = dict(self.attrs)
        for name, value in attrs.items():
            new[name] = _attr_array(name, value, len(self))
        valid = None if "intensity" in attrs else self.valid  # recomputed from the new values
        return Cloud(self.xyz, new, valid, dict(self.meta))

    def subset(self, index: np.ndarray) -> Cloud:
        """Return the points selected by a bool mask or an integer index array (copies)."""
        index = np.asarray(index)
        if index.dtype == bool and index.shape != (len(self),):
            raise ValueError(f"mask has shape {index.shape}, expected ({len(self)},)")
        xyz = np.ascontiguousarray(self.xyz[index])
        attrs = {k: _readonly(np.ascontiguousarray(v[index])) for k, v in self.attrs.items()}
        meta = {k: v for k, v in self.meta.items() if k not in ("width", "height")}
        return Cloud(_readonly(xyz), attrs, _readonly(self.valid[index]), meta)

    def to_numpy(self, columns: tuple[str, ...] = ("intensity",)) -> np.ndarray:
        """Return an (N, 3 + k) float32 array of xyz followed by the named attributes.

        A missing attribute is written as zeros.
        """
        out = np.zeros((len(self), 3 + len(columns)), dtype=np.float32)
        out[:, :3] = self.xyz
        for j, name in enumerate(columns):
            if name in self.attrs:
                out[:, 3 + j] = self.attrs[name]
        return out

    def __repr__(self) -> str:
        names = ", ".join(sorted(self.attrs)) or "none"
        n_bad = int((~self.valid).sum())
        return f"Cloud(n={len(self)}, attrs=[{names}], invalid={n_bad})"


def _readonly(a: np.ndarray) -> np.ndarray:
    """A read-only view: the caller's own array keeps its flags."""
    v = a.view()
    v.flags.writeable = False
    return v


#: From this many points on, the input boundary's copies and checks run as numba kernels
#: (one pass instead of several numpy passes; smaller clouds do not import numba).
KERNEL_POINTS = 20000


def _valid_rows(xyz: np.ndarray, intensity: np.ndarray | None = None) -> np.ndarray:
    if (xyz.shape[0] >= KERNEL_POINTS and xyz.dtype == np.float32 and xyz.flags.c_contiguous
            and (intensity is None or (intensity.dtype == np.float32
                                       and intensity.flags.c_contiguous))):
        from ._kernels import kernels
        valid_rows = kernels("cloud", "valid_rows")

        inten = intensity if intensity is not None else np.zeros(0, np.float32)
        return _readonly(valid_rows(xyz, inten, intensity is not None))
    # column by column: ~6x faster than .all(axis=1) / .any(axis=1) on (N, 3)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    ok = np.isfinite(x)
    ok &= np.isfinite(y)
    ok &= np.isfinite(z)
    nonzero = x != 0
    nonzero |= y != 0
    nonzero |= z != 0
    ok &= nonzero
    if intensity is not None:
        ok &= np.isfinite(intensity)  # a point with a NaN / inf intensity is not trusted
    return _readonly(ok)


#: Intensity scales recognised by :func:`intensity_scale`, in order.
INTENSITY_SCALES = (1.0, 255.0, 65535.0)
#: A largest intensity below this is a "tiny float" scale (divided by the largest value).
TINY_INTENSITY = 1.0 / 16.0


def intensity_scale(intensity: np.ndarray) -> float:
    """The divisor that brings ``intensity`` to [0, 1], by the documented rule.

    The largest finite value decides: below :data:`TINY_INTENSITY` the values are "tiny
    floats" (e.g. RELLIS-3D's Ouster frames, 0.00015-0.012: a 16-bit count divided twice) and
    the largest value itself is the divisor; up to 1 the values are already normalised
    (divisor 1); up to 255 they are 8-bit (255, KITTI-style readers and Velodyne/Ouster
    drivers); up to 65535 16-bit (65535); beyond that the maximum itself. NaN / inf values do
    not count (their points are invalid). An all-zero intensity stays as it is.
    """
    a = np.asarray(intensity)
    if a.size == 0:
        return 1.0
    top = float(a.max())
    if not np.isfinite(top):  # NaN / inf present: the largest finite value decides
        fin = a[np.isfinite(a)]
        if fin.size == 0:
            return 1.0
        top = float(fin.max())
    return _scale_of_top(top)


def _scale_of_top(top: float) -> float:
    """:func:`intensity_scale` of values whose largest finite one is ``top`` (-inf: none)."""
    if not math.isfinite(top):
        return 1.0
    if 0.0 < top < TINY_INTENSITY:
        return top
    for scale in INTENSITY_SCALES:
        if top <= scale:
            return scale
    return top


def _attr_array(name: str, value: Any, n: int) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1 or a.shape[0] != n:
        raise ValueError(f"attribute {name!r} has shape {a.shape}, expected ({n},) or ({n}, 1)")
    if name == "ring":
        if a.dtype.kind == "f":
            if not np.isfinite(a).all():
                raise ValueError("attribute 'ring' contains NaN or inf")
            if not np.array_equal(a, np.round(a)):
                raise ValueError("attribute 'ring' must hold whole numbers (laser indices)")
        elif a.dtype.kind not in "iub":
            raise ValueError(f"attribute 'ring' has dtype {a.dtype}, expected an integer type")
        from . import limits

        if a.size and (a.min() < 0 or a.max() >= limits.MAX_RINGS):
            raise ValueError(
                f"attribute 'ring' has values in [{a.min()}, {a.max()}], expected 0.."
                f"{limits.MAX_RINGS - 1} (pcground.limits.MAX_RINGS)"
            )
        return _readonly(np.ascontiguousarray(a, dtype=np.int32))
    if name == "time":
        return _readonly(np.ascontiguousarray(a, dtype=np.float64))
    if a.dtype.kind not in "fiub":
        raise ValueError(f"attribute {name!r} has non-numeric dtype {a.dtype}")
    if name == "intensity":
        return _readonly(np.ascontiguousarray(a, dtype=np.float32))
    return _readonly(np.ascontiguousarray(a))


def _xyz_array(a: np.ndarray, what: str) -> np.ndarray:
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{what} has dtype {a.dtype}, expected a real number type")
    if a.dtype == np.float32 and a.flags.c_contiguous:
        return _readonly(a)  # zero copy (read-only view)
    if a.dtype == np.float32 and a.shape[0] >= KERNEL_POINTS:
        from ._kernels import kernels
        copy_xyz = kernels("cloud", "copy_xyz")  # e.g. the x, y, z columns of an (N, 4) array

        return _readonly(copy_xyz(a))
    return _readonly(np.ascontiguousarray(a, dtype=np.float32))


def input_kind(obj: Any) -> str:
    """Name the kind of point-cloud object: ``'cloud'``, ``'numpy'``, ``'structured'``,
    ``'o3d_legacy'``, ``'o3d_tensor'``, ``'array_like'`` (another library's array with NumPy's
    array protocol: a torch tensor, a JAX array) or ``'unknown'``. Never imports open3d."""
    if isinstance(obj, Cloud):
        return "cloud"
    mod = type(obj).__module__ or ""
    name = type(obj).__name__
    if mod.startswith("open3d") and name == "PointCloud":
        return "o3d_tensor" if ".t." in mod or mod.endswith(".t.geometry") else "o3d_legacy"
    if isinstance(obj, np.ndarray):
        return "structured" if obj.dtype.names else "numpy"
    if not isinstance(obj, (str, bytes)) and (
            hasattr(type(obj), "__array__") or hasattr(obj, "__array_interface__")):
        return "array_like"  # a torch / JAX / other array speaking NumPy's array protocol
    return "unknown"


def _as_numpy(obj: Any) -> np.ndarray:
    """An array-protocol object (a torch tensor, a JAX array...) as a NumPy array (no copy
    where the object allows it)."""
    try:
        a = np.asarray(obj)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(
            f"cannot read a {type(obj).__module__}.{type(obj).__name__} as a point array: "
            f"{err} (a tensor on a GPU or one that requires grad: pass tensor.detach().cpu())"
        ) from None
    if a.dtype == object:
        raise ValueError(f"a {type(obj).__module__}.{type(obj).__name__} gave an array of "
                         "Python objects, not numbers")
    return a


def _from_structured(a: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    names = {n.lower(): n for n in a.dtype.names}
    missing = [c for c in _XYZ_NAMES if c not in names]
    if missing:
        raise ValueError(
            f"structured array lacks field(s) {missing}; it has {list(a.dtype.names)}"
        )
    a = a.reshape(-1)
    xyz = np.empty((a.shape[0], 3), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float32: inf, an invalid row
        for j, c in enumerate(_XYZ_NAMES):
            xyz[:, j] = a[names[c]]
    attrs: dict[str, np.ndarray] = {}
    used = {names[c] for c in _XYZ_NAMES}
    for canon, aliases in FIELD_ALIASES.items():
        for alias in aliases:
            if alias in names:
                attrs[canon] = a[names[alias]]
                used.add(names[alias])
                break
    for orig in a.dtype.names:
        if orig not in used and a.dtype[orig].shape == () and a.dtype[orig].kind in "fiub":
            attrs.setdefault(orig.lower(), a[orig])
    return xyz, attrs


def _from_o3d_legacy(pc: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    xyz = np.asarray(pc.points)
    return xyz, {}


def _from_o3d_tensor(pc: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    point = pc.point
    keys = [k for k in ("positions",) if k in point]
    if not keys:
        return np.zeros((0, 3), np.float32), {}
    xyz = point["positions"].numpy()
    attrs: dict[str, np.ndarray] = {}
    # TensorMap supports iteration over its keys in Open3D >= 0.17
    try:
        names = [str(k) for k in point]
    except TypeError:  # pragma: no cover - very old Open3D
        names = []
    lower = {n.lower(): n for n in names if n != "positions"}
    used = set()
    for canon, aliases in FIELD_ALIASES.items():
        for alias in aliases:
            if alias in lower:
                attrs[canon] = point[lower[alias]].numpy()
                used.add(lower[alias])
                break
    for low, orig in lower.items():
        if orig in used or low in ("colors", "normals"):
            continue
        val = point[orig].numpy()
        if val.ndim == 1 or (val.ndim == 2 and val.shape[1] == 1):
            attrs.setdefault(low, val)
    return xyz, attrs


def as_cloud(
    obj: Any,
    *,
    intensity: Any = None,
    ring: Any = None,
    time: Any = None,
    attrs: Mapping[str, Any] | None = None,
    meta: Mapping[str, Any] | None = None,
    normalize_intensity: bool = True,
) -> Cloud:
    """Convert any supported point-cloud object into a validated :class:`Cloud`.

    Parameters
    ----------
    obj : array_like or Cloud or open3d PointCloud
        * ndarray of shape (N, 3), (N, 4) or (N, 5): x, y, z [, intensity [, ring]]; any real
          dtype (float64 is converted to float32).
        * structured ndarray with fields ``x``, ``y``, ``z`` and optional aliases
          ``intensity|remission|reflectivity|signal``, ``ring|channel|laser_id``,
          ``time|timestamp``; other scalar numeric fields are kept as attributes.
        * ``open3d.geometry.PointCloud`` (xyz only) or ``open3d.t.geometry.PointCloud``
          (``positions`` plus any (N,) or (N, 1) attributes).
        * an existing :class:`Cloud` (returned as is unless attributes are added).
        * any object of NumPy's array protocol (a CPU torch tensor, a JAX array), read as
          the array it gives.
    intensity, ring, time : array_like, shape (N,) or (N, 1), optional
        Per-point attributes that override those found in ``obj``.
    attrs : mapping, optional
        Further per-point attributes.
    meta : mapping, optional
        Information about the source to keep in ``Cloud.meta``.
    normalize_intensity : bool
        Bring intensity to [0, 1] by :func:`intensity_scale`'s rule (8-bit and 16-bit scales
        divided out); the divisor goes to ``meta["intensity_scale"]``. Default True, so an
        array, a structured array, an Open3D cloud and a file reader all give one scale.

    Returns
    -------
    Cloud

    Raises
    ------
    ValueError
        Wrong shape or dtype, attribute of the wrong length, non-integer or negative ring ids.
    TypeError
        An object of an unsupported type.

    Notes
    -----
    The input is never modified. A C-contiguous float32 (N, 3) array is used without a copy
    (as a read-only view). Rows with NaN/inf coordinates are kept and flagged invalid.
    """
    kind = input_kind(obj)
    if kind == "array_like":
        obj = _as_numpy(obj)
        kind = input_kind(obj)
    extra: dict[str, Any] = dict(attrs or {})
    for name, value in (("intensity", intensity), ("ring", ring), ("time", time)):
        if value is not None:
            extra[name] = value
    if kind == "cloud":
        if not extra and not meta:
            return obj
        cloud = obj.with_attrs(**extra) if extra else obj
        if meta:
            cloud = Cloud(cloud.xyz, cloud.attrs, cloud.valid, {**cloud.meta, **dict(meta)})
        return _normalised(cloud) if normalize_intensity and "intensity" in extra else cloud

    found: dict[str, np.ndarray] = {}
    valid = None  # the valid rows, where a kernel found them with the copy
    scaled = None  # the intensity's divisor, where the kernel's copy was divided already
    if kind == "o3d_legacy":
        xyz, found = _from_o3d_legacy(obj)
    elif kind == "o3d_tensor":
        xyz, found = _from_o3d_tensor(obj)
    elif kind == "structured":
        xyz, found = _from_structured(obj)
    elif kind == "numpy" or isinstance(obj, (list, tuple)):
        a = np.asarray(obj)
        if a.dtype.names:
            xyz, found = _from_structured(a)
        else:
            if a.ndim == 1 and a.size == 0:
                a = a.reshape(0, 3)
            if a.ndim != 2 or a.shape[1] not in (3, 4, 5):
                raise ValueError(
                    f"point array has shape {a.shape}; expected (N, 3), (N, 4) or (N, 5) "
                    "with columns x, y, z[, intensity[, ring]]"
                )
            if a.dtype.kind not in "fiu":
                raise ValueError(f"point array has dtype {a.dtype}, expected a real number type")
            if (a.shape[1] >= 4 and a.dtype == np.float32 and a.shape[0] >= KERNEL_POINTS
                    and "intensity" not in extra):
                # x, y, z, intensity and the valid rows in one kernel pass (a KITTI scan)
                from ._kernels import kernel_or_form

                # (numpy while a kernel helper compiles it: the first call of a cold cache)
                if a.shape[1] == 4 and a.flags.c_contiguous:   # its loop vectorises
                    flat = a.reshape(-1)
                    xyz, inten, valid, top = kernel_or_form("cloud", "split_rows4")(
                        flat, flat.view(np.uint32))
                else:
                    xyz, inten, valid, top = kernel_or_form("cloud", "split_points")(a)
                if normalize_intensity:
                    # the scale from the copy's own largest intensity (intensity_scale's
                    # rule), divided in place in the kernel's fresh copy: no passes of
                    # _normalised's
                    scaled = _scale_of_top(top)
                    if scaled != 1.0:
                        with np.errstate(invalid="ignore", over="ignore"):
                            np.divide(inten, np.float32(scaled), out=inten)
                found["intensity"] = inten
            else:
                xyz = a[:, :3] if a.shape[1] > 3 else a
                if a.shape[1] >= 4:
                    found["intensity"] = a[:, 3]
            if a.shape[1] == 5:
                found["ring"] = a[:, 4]
    else:
        raise TypeError(
            f"cannot make a point cloud from {type(obj).__module__}.{type(obj).__name__}; "
            "pass an (N,3)/(N,4)/(N,5) array (or an object of NumPy's array protocol: a "
            "torch tensor...), a structured array with x/y/z fields, an open3d PointCloud or "
            "a pcground.Cloud"
        )
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz has shape {xyz.shape}, expected (N, 3)")
    xyz = _xyz_array(xyz, "xyz")
    n = xyz.shape[0]
    found.update(extra)
    out_attrs: dict[str, np.ndarray] = {}
    for name, value in found.items():
        out_attrs[name] = _attr_array(name, value, n)
    meta = dict(meta or {})
    if scaled is not None and scaled != 1.0:
        meta = _with_scale(meta, scaled)
    cloud = Cloud(xyz, out_attrs, None if valid is None else _readonly(valid), meta)
    return _normalised(cloud) if normalize_intensity and scaled is None else cloud


def _normalised(cloud: Cloud) -> Cloud:
    inten = cloud.intensity
    if inten is None or inten.size == 0:
        return cloud
    scale = intensity_scale(inten)
    if scale == 1.0:
        return cloud
    with np.errstate(invalid="ignore", over="ignore"):  # inf / NaN stay (their points invalid)
        attrs = {**cloud.attrs, "intensity": _readonly(inten / np.float32(scale))}
    return Cloud(cloud.xyz, attrs, cloud.valid, _with_scale(cloud.meta, scale))


def _with_scale(meta: dict, scale: float) -> dict:
    """``meta`` with the intensity's divisor ``scale`` folded into ``intensity_scale``."""
    return {**meta, "intensity_scale": meta.get("intensity_scale", 1.0) * scale}
