"""Method comparison over a dataset: the paper's Tables I-II and PR plot for any data.

:func:`compare` runs every method over the frames of a :class:`~pcground.datasets.Dataset`
that have ground truth and writes into ``out``:

* ``results.md`` / ``results.csv`` -- per method: per-frame mean precision, recall, F1, IoU;
  pooled AP and best F; the paper's precision at recall 0.992 and recall at precision 0.924;
  median and 90th-percentile ms per frame; frames;
* ``per_frame.csv`` -- every method x frame;
* ``pr.png`` -- pooled PR curves, single points for methods without a score;
* ``config.json`` -- the effective configuration.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .datasets import Dataset
from .io import atomic_write_text
from .reporting import METRIC_COLUMNS, Column, format_table, write_config, write_table

log = logging.getLogger(__name__)

__all__ = ["compare", "MethodSummary"]


@dataclass
class MethodSummary:
    """Results of one method over a dataset."""

    name: str
    mean: dict
    pooled: dict
    ms: list[float]
    per_frame: list[tuple[str, object]] = field(default_factory=list)
    curve: tuple | None = None
    has_score: bool = True

    @property
    def ms_median(self) -> float:
        return float(np.median(self.ms)) if self.ms else float("nan")

    @property
    def ms_p90(self) -> float:
        return float(np.percentile(self.ms, 90)) if self.ms else float("nan")


def compare(
    frames: Dataset | str | Path | Sequence[Path],
    methods: Sequence[str],
    out: Path,
    *,
    protocol: str = "patchworkpp",
    max_range: float | None = None,
    xyz_only: bool | None = None,
    sensor: str | None = None,
    params: dict[str, dict] | None = None,
    ref_recall: float = 0.992,
    ref_precision: float = 0.924,
    progress: bool = True,
    write: bool = True,
) -> list[MethodSummary]:
    """Run ``methods`` over the labelled frames and write the comparison into ``out``.

    Parameters
    ----------
    frames : Dataset, path, or sequence of frame paths
        The frames; those without ground truth are skipped with a warning.
    methods : sequence of str
        Registered method names.
    sensor : str, optional
        Passed to every method that takes a ``sensor``.
    params : dict, optional
        Per-method parameters, ``{"mrf": {"iterations": 8}}``.

    Raises
    ------
    ValueError
        No frame has ground truth, or an unknown method or parameter.
    """
    from tqdm import tqdm

    from .evaluation import Accumulator
    from .methods import make_segmenter
    from .registry import applicable_params

    datasets = _as_datasets(frames, xyz_only=xyz_only, protocol=protocol)
    missing = [r.name for ds in datasets for r in ds.frames if r.gt_path is None]
    datasets = [ds.with_ground_truth() for ds in datasets]
    datasets = [ds for ds in datasets if len(ds)]
    if missing:
        log.warning("%d frame(s) without ground truth skipped: %s", len(missing),
                    ", ".join(missing[:5]))
    if not datasets:
        raise ValueError("no frame has ground truth (<stem>.label, <file>.ann or <stem>.gt.npy)")
    params = params or {}
    unknown = sorted(set(params) - set(methods))
    if unknown:
        raise ValueError(f"parameters given for methods not compared: {', '.join(unknown)}")
    segs = [make_segmenter(m, **{**applicable_params(m, {"sensor": sensor}),
                                 **params.get(m, {})}) for m in methods]
    paths = [str(r.path) for ds in datasets for r in ds.frames]
    summaries = []
    total = len(segs) * len(paths)
    bar = tqdm(total=total, desc="compare", unit="run", disable=not progress)
    for seg in segs:
        acc = Accumulator()
        ms, per = [], []
        has_score = True
        warm = False
        # one frame in memory at a time (a whole sequence fits any machine), read again for
        # every method so that each method's frames run back to back as before
        for cloud, gt, name in _labelled(datasets):
            if not warm:
                seg.segment(cloud)  # warm-up: compilation, weights
                warm = True
            res = seg.segment(cloud)
            ms.append(res.timings["total"])
            if len(np.unique(res.score[res.valid])) <= 2:
                has_score = False
            m = acc.add(res, gt, valid=res.valid, xyz=cloud.xyz, max_range=max_range)
            per.append((name, m))
            bar.update()
        pooled = acc.pooled(ref_recall, ref_precision)
        if not has_score:
            for k in ("ap", "best_f", "best_threshold", "precision_at_recall",
                      "recall_at_precision"):
                pooled[k] = float("nan")
        summaries.append(MethodSummary(seg.name, acc.mean(), pooled, ms, per,
                                       acc.curve() if has_score else None, has_score))
    bar.close()
    if write:
        _write(summaries, Path(out), paths, protocol, max_range, ref_recall, ref_precision,
               {s.name: s.params for s in segs})
    return summaries


def _labelled(datasets: Sequence[Dataset]):
    """(cloud, ground truth, frame name) of every frame, one pass over each dataset (a
    recording read once); a frame that cannot be read raises, naming it."""
    for ds in datasets:
        for i, ref, cloud in ds.stream():
            if isinstance(cloud, Exception):
                raise ValueError(f"{ref.name}: {cloud}") from cloud
            yield cloud, ds.ground_truth(i, cloud), ref.name


def _as_datasets(frames, *, xyz_only: bool | None, protocol: str) -> list[Dataset]:
    if isinstance(frames, Dataset):
        return [frames]
    if isinstance(frames, (str, Path)):
        return [Dataset(frames, xyz_only=xyz_only, protocol=protocol)]
    return [Dataset(f, xyz_only=xyz_only, protocol=protocol) for f in frames]


#: Columns of ``results.md`` / ``results.csv``.
SUMMARY_COLUMNS = (
    Column("method", "method", "", ""), *METRIC_COLUMNS, Column("ap", "AP"),
    Column("best_f", "best F"), Column("precision_at_recall", "P@R"),
    Column("recall_at_precision", "R@P"), Column("ms_median", "ms median", ".2f", ".3f"),
    Column("ms_p90", "ms p90", ".2f", ".3f"), Column("frames", "frames", "d", "d"),
)
#: Columns of ``per_frame.csv``.
FRAME_COLUMNS = (
    Column("method", "method", "", ""), Column("frame", "frame", "", ""), *METRIC_COLUMNS,
    Column("accuracy", "accuracy"), Column("ap", "AP"), Column("ms", "ms", ".2f", ".3f"),
)


def _write(summaries, out, paths, protocol, max_range, ref_recall, ref_precision, params):
    from .viz import plot_pr

    out.mkdir(parents=True, exist_ok=True)
    rng = "all points" if max_range is None else f"points within {max_range:g} m"
    preamble = [
        f"# Method comparison: {len(paths)} frames, protocol `{protocol}`, {rng}", "",
        "Precision, recall, F1 and IoU are per-frame means; AP, best F and the reference points "
        f"are pooled over all points (P@R = precision at recall {ref_recall}, R@P = recall at "
        f"precision {ref_precision}); '-' = the method gives no score.",
    ]
    rows = []
    for s in summaries:
        rows.append({"method": s.name, **{k: s.mean[k] for k in ("precision", "recall", "f1",
                                                                  "iou")},
                     **{k: s.pooled[k] for k in ("ap", "best_f", "precision_at_recall",
                                                 "recall_at_precision")},
                     "ms_median": s.ms_median, "ms_p90": s.ms_p90, "frames": len(s.ms)})
    write_table(out, rows, SUMMARY_COLUMNS, preamble=preamble)
    per = [{"method": s.name, "frame": name, **m.to_dict(), "ms": t}
           for s in summaries for (name, m), t in zip(s.per_frame, s.ms)]
    _, per_csv = format_table(per, FRAME_COLUMNS)
    atomic_write_text(out / "per_frame.csv", per_csv)
    curves = {s.name: (*s.curve, s.pooled["ap"]) for s in summaries if s.curve is not None}
    points = {s.name: (s.pooled["precision"], s.pooled["recall"]) for s in summaries
              if s.curve is None}
    plot_pr(curves, out / "pr.png", points=points,
            title=f"{len(paths)} frames, {protocol}, {rng}")
    write_config(out, {"command": "compare", "frames": paths,
                       "protocol": protocol, "max_range": max_range, "ref_recall": ref_recall,
                       "ref_precision": ref_precision, "methods": params})
