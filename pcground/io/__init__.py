"""Reading and writing point clouds and labels.

=====================  ==============================================  =======================
kind                   reader / writer                                 notes
=====================  ==============================================  =======================
KITTI ``.bin``         :func:`read_kitti_bin` / :func:`write_kitti_bin`  float32 x 4, or x 3 with
                                                                       ``xyz_only=True``
nuScenes ``.pcd.bin``  :func:`read_nuscenes_bin`                       float32 x 5 with ring
SemanticKITTI          :func:`read_label` / :func:`write_label`        uint32; ``& 0xFFFF``
``.label``
paper ``.bin.ann``     :func:`read_ann` / :func:`write_ann`            0/1 per line, first
                                                                       64*floor(N/64) points
PCD                    :func:`read_pcd` / :func:`write_pcd`            ascii, binary,
                                                                       binary_compressed (LZF)
PLY                    :func:`read_ply` / :func:`write_ply`            vertex properties kept
``.npy``               :func:`read_npy`                                (N,3..5) or structured
=====================  ==============================================  =======================

:func:`read_cloud` reads any of them into a :class:`pcground.Cloud`; every writer is atomic
(temporary file, then rename) and refuses to overwrite the paths given in ``protect``.
Malformed, truncated or wrong-size files raise :class:`FormatError` naming the file, its size
and what was expected.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..cloud import Cloud, as_cloud
from ._atomic import atomic_open, atomic_write_bytes, atomic_write_text
from .errors import FormatError
from .kitti import (
    SEMANTIC_MASK,
    read_ann,
    read_kitti_bin,
    read_label,
    read_nuscenes_bin,
    write_ann,
    write_kitti_bin,
    write_label,
)
from .pcd import read_pcd, write_pcd
from .ply import read_ply, write_ply

__all__ = [
    "FormatError", "read_cloud", "write_cloud", "read_npy", "cloud_format", "find_frames",
    "CLOUD_SUFFIXES", "read_kitti_bin", "write_kitti_bin", "read_label", "write_label",
    "read_ann", "write_ann", "read_nuscenes_bin", "read_pcd", "write_pcd", "read_ply",
    "write_ply", "atomic_open", "atomic_write_bytes", "atomic_write_text", "SEMANTIC_MASK",
]

#: File name endings recognised as point clouds, longest first.
CLOUD_SUFFIXES = (".pcd.bin", ".bin", ".pcd", ".ply", ".npy")


def cloud_format(path: str | os.PathLike) -> str:
    """Name the format of a cloud file from its name: ``'nuscenes'``, ``'kitti'``, ``'pcd'``,
    ``'ply'`` or ``'npy'``.

    Raises
    ------
    ValueError
        For an unrecognised name.
    """
    name = Path(path).name.lower()
    for suffix, kind in ((".pcd.bin", "nuscenes"), (".bin", "kitti"), (".pcd", "pcd"),
                         (".ply", "ply"), (".npy", "npy")):
        if name.endswith(suffix):
            return kind
    raise ValueError(
        f"{path}: unknown point-cloud file type; expected one of {', '.join(CLOUD_SUFFIXES)}"
    )


def read_npy(path: str | os.PathLike) -> np.ndarray:
    """Read an ``.npy`` cloud: (N, 3..5) numbers or a structured array (no pickles)."""
    path = Path(path)
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as err:
        size = path.stat().st_size
        raise FormatError(f"{path} ({size} bytes): not a valid .npy: {err}") from None
    if a.dtype.names is None and (a.ndim != 2 or a.shape[1] not in (3, 4, 5)):
        raise FormatError(f"{path}: array of shape {a.shape}, expected (N, 3), (N, 4) or (N, 5)")
    return a


def _normalise_intensity(cloud: Cloud) -> Cloud:
    """Rescale intensity to [0, 1]: 8-bit (<= 255) and 16-bit scales are divided out."""
    inten = cloud.intensity
    if inten is None or inten.size == 0:
        return cloud
    top = float(np.nanmax(inten)) if np.isfinite(inten).any() else 0.0
    if top <= 1.0:
        return cloud
    scale = 255.0 if top <= 255.0 else (65535.0 if top <= 65535.0 else top)
    meta = {**cloud.meta, "intensity_scale": scale}
    return as_cloud(cloud.with_attrs(intensity=inten / np.float32(scale)), meta=meta)


def read_cloud(
    path: str | os.PathLike,
    *,
    format: str | None = None,
    xyz_only: bool = False,
    normalize_intensity: bool = True,
) -> Cloud:
    """Read a point-cloud file into a :class:`~pcground.Cloud`.

    Parameters
    ----------
    path : path-like
    format : {"kitti", "nuscenes", "pcd", "ply", "npy"}, optional
        Override the format inferred from the file name.
    xyz_only : bool
        KITTI ``.bin`` holding float32 x 3 per point.
    normalize_intensity : bool
        Rescale 0-255 (or 16-bit) intensities to [0, 1]; the divisor is kept in
        ``cloud.meta["intensity_scale"]``.

    Returns
    -------
    Cloud
        With ``meta["path"]``, and ``meta["width"]`` / ``meta["height"]`` for organised PCD.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such point-cloud file: {path}")
    kind = format or cloud_format(path)
    meta: dict = {"path": str(path), "format": kind}
    if kind == "kitti":
        cloud = as_cloud(read_kitti_bin(path, xyz_only=xyz_only), meta=meta)
    elif kind == "nuscenes":
        a = read_nuscenes_bin(path)
        cloud = as_cloud(a[:, :4], ring=a[:, 4], meta={**meta, "ring_numbering": "native"})
    elif kind == "pcd":
        pts, info = read_pcd(path)
        meta.update(width=info["width"], height=info["height"])
        cloud = as_cloud(pts, meta=meta)
    elif kind == "ply":
        cloud = as_cloud(read_ply(path), meta=meta)
    elif kind == "npy":
        cloud = as_cloud(read_npy(path), meta=meta)
    else:
        raise ValueError(f"unknown format {kind!r}; valid: kitti, nuscenes, pcd, ply, npy")
    return _normalise_intensity(cloud) if normalize_intensity else cloud


def write_cloud(path: str | os.PathLike, cloud, *, protect: tuple = ()) -> Path:
    """Write a cloud in the format named by the file's ending (``.bin``, ``.pcd``, ``.ply``,
    ``.npy``), atomically. Intensity and ring are kept where the format has room for them."""
    c = as_cloud(cloud)
    kind = cloud_format(path)
    if kind == "kitti":
        return write_kitti_bin(path, c.to_numpy(("intensity",)), protect=protect)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if c.intensity is not None:
        fields.append(("intensity", "<f4"))
    if c.ring is not None:
        fields.append(("ring", "<u2"))
    if c.time is not None:
        fields.append(("time", "<f8"))
    pts = np.empty(len(c), dtype=fields)
    pts["x"], pts["y"], pts["z"] = c.xyz[:, 0], c.xyz[:, 1], c.xyz[:, 2]
    for name, _ in fields[3:]:
        pts[name] = c.attrs[name]
    if kind == "pcd":
        return write_pcd(path, pts, data="binary", protect=protect)
    if kind == "ply":
        return write_ply(path, pts, protect=protect)
    if kind == "npy":
        with atomic_open(path, protect=protect) as f:
            np.save(f, pts, allow_pickle=False)
        return Path(path)
    raise ValueError(f"cannot write format {kind!r}")


def find_frames(path: str | os.PathLike) -> list[Path]:
    """List the point-cloud files of a folder (sorted, not recursive), or ``[path]`` for a file.

    Label files (``.label``, ``.ann``) are not clouds and are skipped.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"no such file or folder: {path}")
    out = []
    for p in sorted(path.iterdir()):
        if not p.is_file() or p.name.startswith("."):
            continue
        try:
            cloud_format(p)
        except ValueError:
            continue
        out.append(p)
    return out
