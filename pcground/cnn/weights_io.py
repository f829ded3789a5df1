"""The weights file format of the ``cnn`` method.

A weights file is ``torch.save`` of a plain dict (loaded with ``weights_only=True``)::

    {"format": "pcground-cnn/1", "model": "L05+deconv", "state_dict": {...},
     "meta": {"in_channels": 3, "n_rings": 64, "columns": 360, "sensor": "HDL-64E",
              "height_norm": 3.0, "threshold": 0.5, "training": {...}, "metrics": {...}}}
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

FORMAT = "pcground-cnn/1"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

__all__ = ["ANYBEAM_MODEL", "FORMAT", "WEIGHTS_DIR", "shipped_weights", "shipped_onnx",
           "shipped_anybeam", "calibration_path", "check_meta", "load_weights", "save_weights"]


def shipped_onnx(model: str) -> Path:
    """Path of the ONNX export shipped for ``model`` (``weights/<model>.onnx``, made from the
    ``.pt`` by ``make weights``; runs with ``backend="onnxruntime"`` without torch)."""
    return WEIGHTS_DIR / f"{model}.onnx"


#: The topology whose any-beam-count weights are shipped (``anybeam="shipped"`` runs them
#: whatever the main model, where that model has none of its own).
ANYBEAM_MODEL = "L05+deconv"


def shipped_anybeam(model: str) -> Path:
    """Path of the any-beam-count weights shipped for ``model`` (``weights/<model>-anybeam.pt``,
    made by ``benchmarks/train_anybeam.py --install``; may be absent)."""
    return WEIGHTS_DIR / f"{model}-anybeam.pt"


def calibration_path(weights: str | os.PathLike) -> Path:
    """Where the int8 calibration of a weights file lives: beside it, ``<stem>.int8.json``
    (:mod:`pcground.cnn.quant`)."""
    p = Path(weights)
    return p.with_name(p.stem + ".int8.json")


def shipped_weights(model: str) -> Path:
    """Path of the weights shipped for ``model`` (``weights/<model>.pt``)."""
    return WEIGHTS_DIR / f"{model}.pt"


def load_weights(path: str | os.PathLike) -> dict[str, Any]:
    """Load and check a weights file.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Not a pcground CNN weights file, a corrupt file, or missing fields; the message names
        the file.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no CNN weights file at {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for corrupt archives
        raise ValueError(f"{path} ({path.stat().st_size} bytes) is not a readable torch "
                         f"weights file: {type(err).__name__}: {err}") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path} is not a pcground CNN weights file (format {FORMAT!r})")
    for key in ("model", "state_dict", "meta"):
        if key not in blob:
            raise ValueError(f"{path}: weights file lacks {key!r}")
    meta = blob["meta"]
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: weights meta is a {type(meta).__name__}, not a dict")
    check_meta(path, meta)
    return blob


def check_meta(path, meta: dict) -> None:
    """Refuse metadata that lacks a field, would allocate without bound or decide nothing
    sensible; the message names ``path``."""
    for key in ("in_channels", "n_rings", "columns", "sensor"):
        if key not in meta:
            raise ValueError(f"{path}: weights meta lacks {key!r}")
    from .. import limits

    def whole(key: str, lo: int, hi: int) -> int:
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ValueError(f"{path}: weights meta {key} = {v!r}, expected an integer in "
                             f"[{lo}, {hi}]")
        return v

    whole("in_channels", 1, 64)
    rows = whole("n_rings", 1, limits.MAX_RINGS)
    cols = whole("columns", 8, limits.MAX_COLUMNS)
    limits.check("MAX_GRID_CELLS", rows * cols, f"{path}: weights meta n_rings x columns")
    for key, ok, what in (("threshold", lambda v: 0.0 < v < 1.0, "in (0, 1)"),
                          ("height_norm", lambda v: 0.0 < v < 1e3, "a positive number")):
        if key in meta:
            v = meta[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not ok(float(v)):
                raise ValueError(f"{path}: weights meta {key} = {v!r}, expected {what}")
    rh = meta.get("refine_height")
    if rh is not None and (isinstance(rh, bool) or not isinstance(rh, (int, float))
                           or not 0.0 <= float(rh) < 10.0):
        raise ValueError(f"{path}: weights meta refine_height = {rh!r}, expected None or a "
                         "height in [0, 10) metres")
    ens = meta.get("ensemble")
    if ens is not None and (not isinstance(ens, (list, tuple)) or len(ens) > 8
                            or not all(isinstance(e, str) for e in ens)):
        raise ValueError(f"{path}: weights meta ensemble = {ens!r}, expected a list of up to "
                         "8 model names")
    if meta.get("fill", "ring") not in ("ring", "column"):
        raise ValueError(f"{path}: weights meta fill = {meta['fill']!r}, expected 'ring' or "
                         "'column'")
    if not isinstance(meta["sensor"], str):
        raise ValueError(f"{path}: weights meta sensor = {meta['sensor']!r}, expected a name")
    if "extra_channels" in meta:
        from ..encoding import check_extra

        extra = meta["extra_channels"]
        try:
            extra = check_extra(extra if isinstance(extra, (list, tuple)) else str(extra))
        except ValueError as err:
            raise ValueError(f"{path}: weights meta {err}") from None
        if meta["in_channels"] != 3 + len(extra):
            raise ValueError(f"{path}: weights meta in_channels = {meta['in_channels']} for "
                             f"the paper's 3 channels and {len(extra)} extra ones")


def _plain(obj: Any, where: str = "meta") -> Any:
    """``obj`` with NumPy scalars as Python numbers and NumPy arrays as lists: what
    ``torch.load(weights_only=True)`` reads back. Anything else that is not a str, int,
    float, bool or None raises ``TypeError`` naming where it is."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _plain(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist(), where)
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    raise TypeError(f"weights {where}: {type(obj).__name__} cannot be stored (plain numbers, "
                    "strings, lists and dicts only)")


def save_weights(path: str | os.PathLike, model_name: str, state_dict: dict,
                 meta: dict[str, Any], *, half_above: int = 1_000_000) -> Path:
    """Write a weights file atomically.

    ``meta`` is stored as plain Python values (NumPy numbers become floats and ints, arrays
    lists), so that the file loads with ``weights_only=True``. Nets with more than
    ``half_above`` parameters are stored in float16 (``meta["stored_dtype"]``) to keep the
    shipped files small; loading casts back to float32.
    """
    import io

    import torch

    from ..io import atomic_write_bytes

    n = sum(v.numel() for v in state_dict.values())
    half = n > half_above
    sd = {k: (v.detach().cpu().half() if half and v.is_floating_point() else v.detach().cpu())
          .contiguous() for k, v in state_dict.items()}
    meta = _plain({**meta, "stored_dtype": "float16" if half else "float32"})
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "model": model_name, "state_dict": sd, "meta": meta}, buf)
    return atomic_write_bytes(path, buf.getvalue())
