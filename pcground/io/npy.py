"""``.npy`` files: clouds (numbers or structured), and int8 per-point label files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._atomic import atomic_open
from .errors import FormatError

__all__ = ["read_npy", "read_labels", "write_labels"]


def _check_header(path: Path) -> None:
    """Refuse an ``.npy`` whose header claims more data than the file holds (or than the
    decoding cap), before numpy allocates it."""
    from .. import limits

    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            body = size - f.tell()
    except Exception as err:  # numpy's header parser raises many types on garbage
        raise FormatError(f"{path} ({size} bytes): not a valid .npy header: "
                          f"{type(err).__name__}: {err}") from None
    if dtype.hasobject:
        raise FormatError(f"{path}: .npy of Python objects is not read (no pickles)")
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if need > body:
        raise FormatError(f"{path}: .npy header claims {shape} of {dtype} ({need} bytes) but the "
                          f"file holds {body} bytes of data (truncated or corrupt)")
    if need > limits.MAX_DECODED_BYTES:
        raise FormatError(f"{path}: {need} bytes of data exceed the cap "
                          f"pcground.limits.MAX_DECODED_BYTES = {limits.MAX_DECODED_BYTES}")


def read_npy(path: str | os.PathLike) -> np.ndarray:
    """Read an ``.npy`` cloud: (N, 3..5) numbers or a structured array (no pickles)."""
    path = Path(path)
    _check_header(path)
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as err:
        size = path.stat().st_size
        raise FormatError(f"{path} ({size} bytes): not a valid .npy: {err}") from None
    if a.dtype.names is None and (a.ndim != 2 or a.shape[1] not in (3, 4, 5)):
        raise FormatError(f"{path}: array of shape {a.shape}, expected (N, 3), (N, 4) or (N, 5)")
    return a


def read_labels(path: str | os.PathLike, n_points: int | None = None) -> np.ndarray:
    """Read a per-point label file (int8 ``.npy``: 1 ground, 0 not ground, -1 abstain /
    unlabelled), as written by ``pcground label``, ``pcground annotate`` and
    :func:`write_labels`; its length is checked against ``n_points``.

    Raises
    ------
    FormatError
        Not an integer (N,) array, the wrong length, or values other than -1, 0, 1.
    """
    path = Path(path)
    _check_header(path)
    try:
        lab = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise FormatError(f"{path}: not a label .npy file: {err}") from None
    if lab.ndim != 1 or lab.dtype.kind not in "iub":
        raise FormatError(f"{path}: labels of shape {lab.shape} / dtype {lab.dtype}, "
                          "expected (N,) integers")
    if n_points is not None and lab.shape[0] != n_points:
        raise FormatError(f"{path}: {lab.shape[0]} labels for a {n_points}-point frame")
    bad = set(np.unique(lab).tolist()) - {-1, 0, 1}
    if bad:
        raise FormatError(f"{path}: label values must be -1, 0 or 1, found {sorted(bad)[:5]}")
    return lab.astype(np.int8)


def write_labels(path: str | os.PathLike, labels: np.ndarray, *, protect: tuple = ()) -> Path:
    """Write int8 per-point labels (1 / 0 / -1) as ``.npy``, atomically."""
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"labels has shape {lab.shape}, expected (N,)")
    if lab.size and (lab.min() < -1 or lab.max() > 1):
        raise ValueError("label values must be -1, 0 or 1")
    with atomic_open(path, protect=protect) as f:
        np.save(f, lab.astype(np.int8), allow_pickle=False)
    return Path(path)
