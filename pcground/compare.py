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
import time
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
    resume: bool = False,
    checkpoint_s: float = 60.0,
) -> list[MethodSummary]:
    """Run ``methods`` over the labelled frames and write the comparison into ``out``.

    A long run keeps a checkpoint in ``out/.compare-checkpoint/`` (every ``checkpoint_s``
    seconds and after each method: the frames done, their metrics and times, the pooled
    scores); with ``resume`` a run of the same methods, parameters, frames, protocol and range
    goes on from it (another configuration is refused). The folder is removed once the
    results are written.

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
    names = [r.name for ds in datasets for r in ds.frames]
    ck = _Checkpoint(Path(out), {
        "methods": [[s.name, s.params] for s in segs], "frames": [[p, n] for p, n in
                                                                  zip(paths, names)],
        "protocol": protocol, "max_range": max_range}, resume, enabled=write)
    summaries = []
    total = len(segs) * len(paths)
    bar = tqdm(total=total, desc="compare", unit="run", disable=not progress)
    for k, seg in enumerate(segs):
        acc, ms, has_score = ck.load(k)
        start = len(ms)
        per = list(zip(names, acc.frames))
        bar.update(start)
        warm = False
        saved = time.monotonic()
        # one frame in memory at a time (a whole sequence fits any machine), read again for
        # every method so that each method's frames run back to back as before
        for cloud, gt, name in _labelled(datasets, start):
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
            if time.monotonic() - saved > checkpoint_s:
                ck.save(k, acc, ms, has_score)
                saved = time.monotonic()
        if len(ms) > start:
            ck.save(k, acc, ms, has_score)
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
        ck.remove()
    return summaries


def _labelled(datasets: Sequence[Dataset], start: int = 0):
    """(cloud, ground truth, frame name) of every frame from the ``start``-th on, one pass
    over each dataset (a recording read once); a frame that cannot be read raises, naming
    it."""
    for ds in datasets:
        if start >= len(ds):
            start -= len(ds)
            continue
        ds, start = ds.select(ds.frames[start:]), 0
        for smp in ds.stream_samples():
            yield smp.cloud, smp.gt, smp.name


class _Checkpoint:
    """``out/.compare-checkpoint/``: the run's configuration (``run.json``) and, per method,
    what its frames so far gave (``<k>.npz``: the accumulator's state, the times, whether it
    scores)."""

    NAME = ".compare-checkpoint"

    def __init__(self, out: Path, run: dict, resume: bool, enabled: bool = True) -> None:
        import json
        import shutil

        self.dir = out / self.NAME
        self.run = json.loads(json.dumps(run, default=str))
        self.enabled = enabled
        if not enabled:  # nothing written (compare(write=False))
            return
        stored = self.dir / "run.json"
        if resume and stored.is_file():
            try:
                old = json.loads(stored.read_text())
            except (OSError, ValueError) as err:
                raise ValueError(f"--resume: cannot read {stored}: {err}") from None
            for key in self.run:
                if old.get(key) != self.run[key]:
                    raise ValueError(f"--resume: {stored} records another {key} than this run "
                                     "has; use another output folder or drop --resume")
            return
        if self.dir.exists():
            shutil.rmtree(self.dir)  # a fresh run: an old checkpoint is not this run's
        atomic_write_text(stored, json.dumps(self.run, indent=1) + "\n")

    def load(self, k: int):
        """(accumulator, ms list, has_score) of method ``k`` so far (empty: none saved)."""
        from .evaluation import Accumulator

        f = self.dir / f"{k}.npz"
        if not self.enabled or not f.is_file():
            return Accumulator(), [], True
        try:
            with np.load(f, allow_pickle=False) as z:
                acc = Accumulator.from_state(z)
                ms = [float(v) for v in z["ms"]]
                has_score = bool(z["has_score"])
        except (OSError, ValueError, KeyError) as err:
            raise ValueError(f"--resume: {f} is not a readable checkpoint ({err}); remove "
                             f"{self.dir} to start again") from None
        if len(ms) != len(acc.frames) or len(ms) > len(self.run["frames"]):
            raise ValueError(f"--resume: {f} does not match this run's frames; remove "
                             f"{self.dir} to start again")
        log.info("method %d: resuming after %d frame(s)", k, len(ms))
        return acc, ms, has_score

    def save(self, k: int, acc, ms: list[float], has_score: bool) -> None:
        if not self.enabled:
            return
        from .io import atomic_open

        with atomic_open(self.dir / f"{k}.npz") as fh:
            np.savez(fh, ms=np.asarray(ms, np.float64), has_score=np.array(has_score),
                     **acc.state())

    def remove(self) -> None:
        import shutil

        shutil.rmtree(self.dir, ignore_errors=True)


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
