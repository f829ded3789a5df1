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

from .datasets import find_gt
from .geometry import within_range
from .io import read_ground_truth as load_gt
from .labels import (
    PROTOCOLS,
    SEMANTICKITTI_GROUND,
    SEMANTICKITTI_IGNORE,
    VEGETATION,
    semantickitti_gt,
)

__all__ = ["Metrics", "evaluate", "confusion", "semantickitti_gt", "PROTOCOLS", "pr_curve",
           "precision_at_recall", "recall_at_precision", "best_f", "Accumulator", "find_gt",
           "load_gt", "EXACT_POINTS", "SCORE_BINS",
           "SEMANTICKITTI_GROUND", "SEMANTICKITTI_IGNORE", "VEGETATION"]

@dataclass(frozen=True)
class Metrics:
    """Binary ground-segmentation metrics of one frame (or pooled frames).

    Attributes
    ----------
    precision, recall, f1, iou, accuracy : float
        Of the ground class; NaN where undefined (e.g. no predicted ground for precision).
    ap : float
        Average precision of ``score`` (NaN without a score or without both classes).
    best_f : float
        Highest F1 over the score thresholds of the PR curve (the mask's F1 without a score).
    best_threshold : float
        Score threshold giving ``best_f`` (predict ground where ``score >= threshold``; NaN
        without a score).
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
    best_f: float
    best_threshold: float
    tp: int
    fp: int
    fn: int
    tn: int
    n: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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


def _metrics_from_counts(tp: int, fp: int, fn: int, tn: int, ap: float = float("nan"),
                         bf: float | None = None, bt: float = float("nan")) -> Metrics:
    p = _ratio(tp, tp + fp)
    r = _ratio(tp, tp + fn)
    f1 = _ratio(2 * tp, 2 * tp + fp + fn)
    iou = _ratio(tp, tp + fp + fn)
    acc = _ratio(tp + tn, tp + fp + fn + tn)
    return Metrics(p, r, f1, iou, acc, ap, f1 if bf is None else bf, bt, tp, fp, fn, tn,
                   tp + fp + fn + tn)


def pr_curve(score: np.ndarray, gt: np.ndarray):
    """Precision-recall curve of ``score`` for the bool ground truth ``gt`` (scikit-learn).

    Returns (precision, recall, thresholds) as :func:`sklearn.metrics.precision_recall_curve`.
    """
    from sklearn.metrics import precision_recall_curve

    return precision_recall_curve(np.asarray(gt, dtype=bool), np.asarray(score, np.float64))


def precision_at_recall(precision: np.ndarray, recall: np.ndarray, target: float) -> float:
    """Highest precision on the curve where recall >= ``target`` (the paper's Precision*)."""
    ok = np.asarray(recall) >= target
    return float(np.max(np.asarray(precision)[ok])) if ok.any() else float("nan")


def recall_at_precision(precision: np.ndarray, recall: np.ndarray, target: float) -> float:
    """Highest recall on the curve where precision >= ``target`` (the paper's Recall*)."""
    ok = np.asarray(precision) >= target
    return float(np.max(np.asarray(recall)[ok])) if ok.any() else float("nan")


def best_f(precision: np.ndarray, recall: np.ndarray, thresholds: np.ndarray):
    """(best F1, its threshold) over a PR curve (the paper's best F-score)."""
    p = np.asarray(precision[:-1], np.float64)
    r = np.asarray(recall[:-1], np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(p + r > 0, 2 * p * r / (p + r), 0.0)
    if f.size == 0:
        return float("nan"), float("nan")
    k = int(np.argmax(f))
    return float(f[k]), float(thresholds[k])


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
        keep &= within_range(xyz, max_range)
    g = gt[keep].astype(bool) if gt.dtype != bool else gt[keep]
    m = mask[keep]
    tp, fp, fn, tn = confusion(m, g)
    ap, bf, bt = float("nan"), None, float("nan")
    if score is not None:
        s = np.asarray(score, dtype=np.float64)
        if s.shape != (n,):
            raise ValueError(f"score has shape {s.shape}, expected ({n},)")
        if g.any() and not g.all():
            from sklearn.metrics import average_precision_score

            ap = float(average_precision_score(g, s[keep]))
            bf, bt = best_f(*pr_curve(s[keep], g))
    return _metrics_from_counts(tp, fp, fn, tn, ap, bf, bt)


#: Pooled scores are kept point by point up to this many points (the PR curve, AP and best F
#: exactly as scikit-learn computes them); beyond, in a histogram of :data:`SCORE_BINS` bins.
EXACT_POINTS = 5_000_000
#: Bins of the pooled score histogram over [0, 1] (width 2**-20, about 1e-6).
SCORE_BINS = 1 << 20


class Accumulator:
    """Per-frame and pooled metrics over a dataset.

    ``add(result_or_mask, gt, ...)`` takes the same arguments as :func:`evaluate` and returns the
    frame's :class:`Metrics`. :meth:`mean` averages the frames' metrics (the Patchwork papers'
    per-frame mean); :meth:`pooled` sums confusion counts over all points ("micro" average) and
    computes AP, best F and the paper's precision / recall at reference points from the pooled
    scores.

    Memory stays bounded on whole sequences: the pooled scores are kept exactly up to
    ``exact_points`` points (5 bytes each), then folded into a histogram of
    :data:`SCORE_BINS` score bins per class (16 MiB), where a threshold falls on a bin's lower
    edge and the scores of one bin count as tied.

    Parameters
    ----------
    exact_points : int
        Pooled points kept exactly (default :data:`EXACT_POINTS`).
    """

    def __init__(self, exact_points: int = EXACT_POINTS) -> None:
        if not (isinstance(exact_points, int) and exact_points >= 0):
            raise ValueError(f"exact_points must be a non-negative integer, got {exact_points!r}")
        self.exact_points = exact_points
        self.frames: list[Metrics] = []
        self._scores: list[np.ndarray] = []
        self._gts: list[np.ndarray] = []
        self._kept = 0  # points in _scores
        self._scored = 0  # frames whose scores were added
        self._hist: np.ndarray | None = None  # (2, SCORE_BINS) int64: not ground, ground

    @property
    def binned(self) -> bool:
        """Whether the pooled scores are held as a histogram (more than ``exact_points``)."""
        return self._hist is not None

    def add(self, result, gt, *, valid=None, score=None, xyz=None, max_range=None) -> Metrics:
        m = evaluate(result, gt, valid=valid, score=score, xyz=xyz, max_range=max_range)
        self.frames.append(m)
        s = score if score is not None else getattr(result, "score", None)
        if s is not None:
            keep = np.asarray(gt) >= 0 if np.asarray(gt).dtype != bool else np.ones(len(gt), bool)
            if valid is not None:
                keep &= np.asarray(valid, bool)
            if max_range is not None:
                keep &= within_range(xyz, max_range)
            sk = np.asarray(s, np.float32)[keep]
            gk = np.asarray(gt)[keep].astype(bool)
            if not np.isfinite(sk).all():
                raise ValueError("score holds NaN or inf values among the scored points")
            self._scored += 1
            if self._hist is None and self._kept + sk.size > self.exact_points:
                self._hist = np.zeros((2, SCORE_BINS), dtype=np.int64)
                for a, b in zip(self._scores, self._gts):
                    self._bin(a, b)
                self._scores, self._gts, self._kept = [], [], 0
            if self._hist is not None:
                self._bin(sk, gk)
            else:
                self._scores.append(sk)
                self._gts.append(gk)
                self._kept += sk.size
        return m

    #: The float / int fields of :class:`Metrics`, in order (for :meth:`state`).
    _FIELDS = ("precision", "recall", "f1", "iou", "accuracy", "ap", "best_f", "best_threshold",
               "tp", "fp", "fn", "tn", "n")

    def state(self) -> dict[str, np.ndarray]:
        """Everything added so far as plain arrays (``np.savez``-able), for
        :meth:`from_state`: a long evaluation's checkpoint."""
        out = {"exact_points": np.array(self.exact_points, np.int64),
               "scored": np.array(self._scored, np.int64),
               "metrics": np.array([[getattr(m, f) for f in self._FIELDS] for m in self.frames],
                                   np.float64).reshape(-1, len(self._FIELDS))}
        if self._hist is not None:
            out["hist"] = self._hist
        else:
            sizes = np.array([a.size for a in self._scores], np.int64)
            out["sizes"] = sizes
            out["scores"] = np.concatenate(self._scores) if self._scores else np.zeros(0, "f4")
            out["gts"] = np.concatenate(self._gts) if self._gts else np.zeros(0, bool)
        return out

    @classmethod
    def from_state(cls, state) -> Accumulator:
        """The accumulator :meth:`state` described (a mapping of arrays, e.g. an npz file)."""
        acc = cls(int(state["exact_points"]))
        acc._scored = int(state["scored"])
        for row in np.asarray(state["metrics"], np.float64):
            vals = dict(zip(cls._FIELDS, row.tolist()))
            for f in ("tp", "fp", "fn", "tn", "n"):
                vals[f] = int(vals[f])
            acc.frames.append(Metrics(**vals))
        if "hist" in state:
            acc._hist = np.array(state["hist"], np.int64)
        else:
            cut = np.cumsum(np.asarray(state["sizes"], np.int64))[:-1]
            acc._scores = [a for a in np.split(np.asarray(state["scores"], np.float32), cut)]
            acc._gts = [a for a in np.split(np.asarray(state["gts"], bool), cut)]
            if not len(state["sizes"]):
                acc._scores, acc._gts = [], []
            acc._kept = int(np.asarray(state["sizes"]).sum())
        return acc

    def _bin(self, s: np.ndarray, g: np.ndarray) -> None:
        b = np.minimum((np.clip(s, 0.0, 1.0) * SCORE_BINS).astype(np.int64), SCORE_BINS - 1)
        self._hist[1] += np.bincount(b[g], minlength=SCORE_BINS)
        self._hist[0] += np.bincount(b[~g], minlength=SCORE_BINS)

    def mean(self) -> dict[str, float]:
        """Per-frame mean of every float metric."""
        if not self.frames:
            return {}
        keys = ("precision", "recall", "f1", "iou", "accuracy", "ap", "best_f")
        out = {}
        for k in keys:
            v = np.array([getattr(m, k) for m in self.frames], dtype=np.float64)
            out[k] = float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")
        return out

    def _curve(self):
        """(precision, recall, thresholds, AP) of the pooled scores as
        :func:`sklearn.metrics.precision_recall_curve` orders them, or None without scores for
        every frame or without both classes."""
        if not self.frames or self._scored != len(self.frames):
            return None
        if self._hist is None:
            if not self._scores:
                return None
            s = np.concatenate(self._scores)
            g = np.concatenate(self._gts)
            if not g.any() or g.all():
                return None
            from sklearn.metrics import average_precision_score

            p, r, t = pr_curve(s, g)
            return p, r, t, float(average_precision_score(g, s))
        neg, pos = self._hist
        n_pos = int(pos.sum())
        if n_pos == 0 or n_pos == int(neg.sum()) + n_pos:
            return None
        nz = np.flatnonzero(neg + pos)  # the thresholds: lower edges of the occupied bins
        tp = np.cumsum(pos[nz][::-1])[::-1].astype(np.float64)
        fp = np.cumsum(neg[nz][::-1])[::-1].astype(np.float64)
        p = np.r_[tp / (tp + fp), 1.0]
        r = np.r_[tp / n_pos, 0.0]
        ap = float(-np.sum(np.diff(r) * p[:-1]))  # scikit-learn's step-wise sum
        return p, r, nz / SCORE_BINS, ap

    def pooled(self, ref_recall: float = 0.992, ref_precision: float = 0.924) -> dict:
        """Pooled ("micro") metrics plus, with scores, AP, best F and the reference points."""
        tp = sum(m.tp for m in self.frames)
        fp = sum(m.fp for m in self.frames)
        fn = sum(m.fn for m in self.frames)
        tn = sum(m.tn for m in self.frames)
        out = _metrics_from_counts(tp, fp, fn, tn).to_dict()
        out.update(precision_at_recall=float("nan"), recall_at_precision=float("nan"))
        curve = self._curve()
        if curve is not None:
            p, r, t, ap = curve
            out["ap"] = ap
            out["best_f"], out["best_threshold"] = best_f(p, r, t)
            out["precision_at_recall"] = precision_at_recall(p, r, ref_recall)
            out["recall_at_precision"] = recall_at_precision(p, r, ref_precision)
        return out

    def curve(self):
        """Pooled (precision, recall) arrays, or None without scores."""
        curve = self._curve()
        return None if curve is None else (curve[0], curve[1])
