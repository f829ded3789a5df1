"""Scoring ground segmentations against ground truth.

:func:`evaluate` gives the binary metrics of a mask (precision, recall, F1, IoU, accuracy) and,
from a continuous score, the precision-recall curve's average precision (scikit-learn). Ground
truth is a per-point array: 1 ground, 0 not ground, and any negative value (or ``valid=False``)
ignored. ``max_range`` keeps only points within that horizontal range (the paper's 60 m "near"
evaluation).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["Metrics", "evaluate", "confusion", "semantickitti_gt", "PROTOCOLS",
           "SEMANTICKITTI_GROUND", "SEMANTICKITTI_IGNORE", "VEGETATION"]

#: SemanticKITTI ground classes: road, parking, sidewalk, other-ground, lane-marking, terrain.
SEMANTICKITTI_GROUND = frozenset({40, 44, 48, 49, 60, 72})
#: Never scored: unlabeled, outlier.
SEMANTICKITTI_IGNORE = frozenset({0, 1})
#: Vegetation, treated per protocol.
VEGETATION = 70
#: Ground-truth protocols of :func:`semantickitti_gt`.
PROTOCOLS = ("patchworkpp", "patchwork", "strict")


@dataclass(frozen=True)
class Metrics:
    """Binary ground-segmentation metrics of one frame (or pooled frames).

    Attributes
    ----------
    precision, recall, f1, iou, accuracy : float
        Of the ground class; NaN where undefined (e.g. no predicted ground for precision).
    ap : float
        Average precision of ``score`` (NaN without a score or without both classes).
    tp, fp, fn, tn : int
        Confusion counts over the scored points.
    n : int
        Points scored.
    """

    precision: float
    recall: float
    f1: float
    iou: float
    accuracy: float
    ap: float
    tp: int
    fp: int
    fn: int
    tn: int
    n: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def semantickitti_gt(
    labels: np.ndarray,
    xyz: np.ndarray | None = None,
    *,
    protocol: str = "patchworkpp",
    sensor_height: float = 1.73,
    class_map: dict[int, int] | None = None,
) -> np.ndarray:
    """Per-point binary ground truth from SemanticKITTI labels.

    Parameters
    ----------
    labels : uint32 (N,)
        Raw ``.label`` values (the semantic class is ``& 0xFFFF``) or semantic ids.
    xyz : (N, 3), optional
        Needed by the ``patchwork`` protocol.
    protocol : {"patchworkpp", "patchwork", "strict"}
        ``patchworkpp``: ground = {40, 44, 48, 49, 60, 72}, vegetation (70) and {0, 1} ignored
        (Patchwork++ paper). ``patchwork``: as above but vegetation counts as ground where
        ``z < -0.75 * sensor_height`` and as not ground elsewhere (Patchwork paper).
        ``strict``: vegetation is not ground.
    sensor_height : float
        Metres, for ``patchwork``.
    class_map : dict, optional
        Custom map from semantic id to 1 (ground), 0 (not ground) or -1 (ignored); ids not in
        the map fall back to the protocol.

    Returns
    -------
    int8 (N,)
        1 ground, 0 not ground, -1 ignored.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}")
    sem = np.asarray(labels).astype(np.int64) & 0xFFFF
    gt = np.zeros(sem.shape, dtype=np.int8)
    gt[np.isin(sem, list(SEMANTICKITTI_GROUND))] = 1
    gt[np.isin(sem, list(SEMANTICKITTI_IGNORE))] = -1
    veg = sem == VEGETATION
    if protocol == "patchworkpp":
        gt[veg] = -1
    elif protocol == "patchwork":
        if xyz is None:
            raise ValueError("the 'patchwork' protocol needs xyz (vegetation height test)")
        z = np.asarray(xyz)[:, 2]
        gt[veg & (z < -0.75 * sensor_height)] = 1
    if class_map:
        for cid, v in class_map.items():
            if v not in (-1, 0, 1):
                raise ValueError(f"class_map values must be -1, 0 or 1, got {v!r} for {cid}")
            gt[sem == int(cid)] = v
    return gt


def _ratio(a: float, b: float) -> float:
    return float(a) / float(b) if b else float("nan")


def confusion(pred: np.ndarray, gt: np.ndarray) -> tuple[int, int, int, int]:
    """(tp, fp, fn, tn) of bool arrays ``pred`` and ``gt``."""
    pred = np.asarray(pred, dtype=bool)
    gt = np.asarray(gt, dtype=bool)
    tp = int(np.count_nonzero(pred & gt))
    fp = int(np.count_nonzero(pred & ~gt))
    fn = int(np.count_nonzero(~pred & gt))
    tn = int(pred.size - tp - fp - fn)
    return tp, fp, fn, tn


def _metrics_from_counts(tp: int, fp: int, fn: int, tn: int, ap: float) -> Metrics:
    p = _ratio(tp, tp + fp)
    r = _ratio(tp, tp + fn)
    f1 = _ratio(2 * tp, 2 * tp + fp + fn)
    iou = _ratio(tp, tp + fp + fn)
    acc = _ratio(tp + tn, tp + fp + fn + tn)
    return Metrics(p, r, f1, iou, acc, ap, tp, fp, fn, tn, tp + fp + fn + tn)


def evaluate(
    result: Any,
    gt: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    score: np.ndarray | None = None,
    xyz: np.ndarray | None = None,
    max_range: float | None = None,
) -> Metrics:
    """Score a segmentation.

    Parameters
    ----------
    result : GroundResult or ndarray of bool, (N,)
        A result (its ``mask`` and ``score`` are used) or a plain mask.
    gt : ndarray, (N,)
        Ground truth: bool, or integers with 1 ground, 0 not ground, < 0 ignored.
    valid : ndarray of bool, (N,), optional
        Points to score (others ignored).
    score : ndarray of float, (N,), optional
        Ground confidence, for AP; taken from ``result`` when it is a GroundResult.
    xyz : ndarray, (N, 3), optional
        Coordinates, needed for ``max_range``.
    max_range : float, optional
        Score only points with horizontal range <= ``max_range`` metres.

    Returns
    -------
    Metrics
    """
    if hasattr(result, "mask"):
        mask = np.asarray(result.mask, dtype=bool)
        if score is None:
            score = result.score
    else:
        mask = np.asarray(result)
        if mask.dtype != bool:
            raise ValueError(f"mask must be bool, got {mask.dtype}")
    gt = np.asarray(gt)
    n = mask.shape[0]
    if mask.ndim != 1 or gt.shape != (n,):
        raise ValueError(f"mask has shape {mask.shape} but ground truth has {gt.shape}")
    keep = (gt >= 0) if gt.dtype != bool else np.ones(n, dtype=bool)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (n,):
            raise ValueError(f"valid has shape {valid.shape}, expected ({n},)")
        keep &= valid
    if max_range is not None:
        if xyz is None:
            raise ValueError("max_range needs xyz")
        xyz = np.asarray(xyz)
        if xyz.shape != (n, 3):
            raise ValueError(f"xyz has shape {xyz.shape}, expected ({n}, 3)")
        keep &= np.hypot(xyz[:, 0], xyz[:, 1]) <= max_range
    g = gt[keep].astype(bool) if gt.dtype != bool else gt[keep]
    m = mask[keep]
    tp, fp, fn, tn = confusion(m, g)
    ap = float("nan")
    if score is not None:
        s = np.asarray(score, dtype=np.float64)
        if s.shape != (n,):
            raise ValueError(f"score has shape {s.shape}, expected ({n},)")
        if g.any() and not g.all():
            from sklearn.metrics import average_precision_score

            ap = float(average_precision_score(g, s[keep]))
    return _metrics_from_counts(tp, fp, fn, tn, ap)
