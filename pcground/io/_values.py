"""Checks of values parsed from text formats (ASCII PCD and PLY, .xyz / .txt)."""

from __future__ import annotations

import numpy as np

from .errors import FormatError


def is_number(token: str) -> bool:
    """Whether ``token`` parses as a float."""
    try:
        float(token)
    except ValueError:
        return False
    return True


def check_integers(path, what: str, values: np.ndarray, dtype: np.dtype) -> None:
    """Refuse text values for an integer field that are not whole numbers within ``dtype``
    (``300`` or ``-5`` for a uint8 would wrap silently)."""
    info = np.iinfo(dtype)
    v = np.asarray(values, dtype=np.float64)
    if not np.isfinite(v).all() or (v != np.round(v)).any() or (v < info.min).any() \
            or (v > info.max).any():
        raise FormatError(f"{path}: {what} ({np.dtype(dtype)}) holds values that are not whole "
                          f"numbers in [{info.min}, {info.max}]")
