"""KITTI-family files: velodyne ``.bin``, SemanticKITTI ``.label``, the paper's ``.bin.ann``
and nuScenes ``.pcd.bin``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..labels import SEMANTIC_MASK
from ._atomic import atomic_write_bytes, atomic_write_text
from .errors import FormatError

__all__ = [
    "read_kitti_bin", "write_kitti_bin", "read_label", "write_label", "read_ann", "write_ann",
    "read_nuscenes_bin", "kitti_bin_layout", "SEMANTIC_MASK",
]


def _read_floats(path: Path, columns: int, what: str) -> np.ndarray:
    size = path.stat().st_size
    rec = 4 * columns
    if size % rec:
        hint = ""
        if columns == 4 and size % 12 == 0:
            hint = ("; if the file holds x y z only, read it with xyz_only=True "
                    "(command line: --xyz-only)")
        elif columns == 3 and size % 16 == 0:
            hint = "; it may hold x y z intensity: drop xyz_only / --xyz-only"
        raise FormatError(
            f"{path}: {size} bytes is not a whole number of {what} records of {rec} bytes "
            f"(float32 x {columns}); truncated or wrong format{hint}"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)


def _intensity_like(col: np.ndarray) -> bool:
    """Whether a column reads as intensity: finite, in [0, 1], or 8-bit whole numbers."""
    fin = np.isfinite(col)
    if fin.mean() < 0.999:
        return False
    c = col[fin]
    if c.size == 0:
        return True
    if c.min() >= 0 and c.max() <= 1.0:
        return True
    return bool(c.min() >= 0 and c.max() <= 255 and np.all(c == np.round(c)))


def kitti_bin_layout(path: str | os.PathLike) -> int:
    """Columns of a ``.bin`` of float32 records: 4 (x y z intensity) or 3 (x y z).

    The file size decides when it divides by only one of 16 and 12 bytes. When it divides
    by both, 4 columns are taken when the fourth reads as intensity (finite, in [0, 1] or
    8-bit whole numbers), 3 when it holds negative or non-finite values (coordinates), and the
    file is refused otherwise.

    Raises
    ------
    FormatError
        The size fits neither, or both layouts are plausible (the message names
        ``xyz_only`` and ``--xyz-only``).
    """
    path = Path(path)
    size = path.stat().st_size
    four, three = size % 16 == 0, size % 12 == 0
    if four != three:
        return 4 if four else 3
    if not four:
        raise FormatError(f"{path}: {size} bytes is neither whole float32 x 4 (x y z "
                          "intensity) nor float32 x 3 (x y z) records; truncated or not a "
                          "KITTI .bin")
    a = np.fromfile(path, dtype="<f4")
    col = a.reshape(-1, 4)[:, 3]
    if a.size == 0 or _intensity_like(col):
        return 4
    fin = col[np.isfinite(col)]
    if fin.size < col.size or (fin.size and fin.min() < 0):
        return 3  # the 4th column of a x y z file cycles through coordinates, signs included
    raise FormatError(f"{path}: {size} bytes fit both float32 x 4 and x 3 records and the "
                      "values do not tell; say which: xyz_only=True / --xyz-only for x y z, "
                      "xyz_only=False for x y z intensity")


def read_kitti_bin(path: str | os.PathLike, *, xyz_only: bool | None = False) -> np.ndarray:
    """Read a KITTI velodyne scan.

    Parameters
    ----------
    path : path-like
    xyz_only : bool or None
        True: the file holds float32 x 3 (x, y, z) per point; False: float32 x 4 (with
        remission); None: detect from the size and the values (:func:`kitti_bin_layout`).

    Returns
    -------
    ndarray, float32, (N, 4) or (N, 3)
        x, y, z in metres and remission in [0, 1].
    """
    if xyz_only is None:
        xyz_only = kitti_bin_layout(path) == 3
    return _read_floats(Path(path), 3 if xyz_only else 4, "point")


def write_kitti_bin(path: str | os.PathLike, points: np.ndarray, *, protect: tuple = ()) -> Path:
    """Write an (N, 4) (or (N, 3)) array as float32 KITTI ``.bin``, atomically."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise ValueError(f"points has shape {a.shape}, expected (N, 4) or (N, 3)")
    return atomic_write_bytes(path, np.ascontiguousarray(a, dtype="<f4").tobytes(),
                              protect=protect)


def read_nuscenes_bin(path: str | os.PathLike) -> np.ndarray:
    """Read a nuScenes ``.pcd.bin``: float32 x 5 (x, y, z, intensity 0-255, ring)."""
    return _read_floats(Path(path), 5, "nuScenes point")


def read_label(path: str | os.PathLike, n_points: int | None = None) -> np.ndarray:
    """Read a SemanticKITTI ``.label`` file.

    Parameters
    ----------
    path : path-like
    n_points : int, optional
        Number of points of the scan; checked against the file size.

    Returns
    -------
    ndarray, uint32, (N,)
        Raw labels: ``label & 0xFFFF`` is the semantic class, ``label >> 16`` the instance.
    """
    path = Path(path)
    size = path.stat().st_size
    if size % 4:
        raise FormatError(f"{path}: {size} bytes is not a whole number of uint32 labels")
    if n_points is not None and size != 4 * n_points:
        raise FormatError(
            f"{path}: {size} bytes hold {size // 4} labels, expected {n_points} (4 * {n_points}"
            f" = {4 * n_points} bytes)"
        )
    return np.fromfile(path, dtype="<u4")


def write_label(path: str | os.PathLike, labels: np.ndarray, *, protect: tuple = ()) -> Path:
    """Write uint32 SemanticKITTI labels atomically."""
    a = np.asarray(labels)
    if a.ndim != 1:
        raise ValueError(f"labels has shape {a.shape}, expected (N,)")
    if a.size and (a.min() < 0 or a.max() > 0xFFFFFFFF):
        raise ValueError("labels must fit in uint32")
    return atomic_write_bytes(path, a.astype("<u4").tobytes(), protect=protect)


def read_ann(path: str | os.PathLike, n_points: int | None = None) -> np.ndarray:
    """Read the paper's ``.bin.ann`` ground annotation: one ``0`` / ``1`` per line.

    The file labels the first ``64 * floor(N / 64)`` points of the scan.

    Parameters
    ----------
    path : path-like
    n_points : int, optional
        Number of points of the scan. When given, the result has length ``n_points`` with
        ``-1`` (unlabelled) for the tail beyond ``64 * floor(N / 64)``, and the line count is
        checked.

    Returns
    -------
    ndarray, int8
        1 ground, 0 not ground, -1 unlabelled.
    """
    path = Path(path)
    text = path.read_text(encoding="ascii", errors="replace").split()
    bad = sorted(set(text) - {"0", "1"})
    if bad:
        raise FormatError(f"{path}: annotation values must be 0 or 1, found {bad[:5]}")
    lab = np.array([t == "1" for t in text], dtype=np.int8)
    if n_points is None:
        return lab
    expect = 64 * (n_points // 64)
    if lab.size != expect:
        raise FormatError(
            f"{path}: {lab.size} annotation lines, expected 64 * floor({n_points} / 64) = {expect}"
        )
    out = np.full(n_points, -1, dtype=np.int8)
    out[:expect] = lab
    return out


def write_ann(path: str | os.PathLike, ground: np.ndarray, *, protect: tuple = ()) -> Path:
    """Write the paper's ``.bin.ann`` format for the first ``64 * floor(N / 64)`` points."""
    g = np.asarray(ground).astype(bool)
    n = 64 * (g.size // 64)
    return atomic_write_text(path, "".join("1\n" if v else "0\n" for v in g[:n]),
                             protect=protect)
