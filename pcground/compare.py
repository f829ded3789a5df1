"""Method comparison over a dataset: the paper's Tables I-II and PR plot for any data.

:func:`compare` runs every method over the frames that have ground truth (see
:func:`pcground.evaluation.find_gt`) and writes into ``out``:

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


def _params_for(name: str, sensor: str | None) -> dict:
    import dataclasses

    from .methods import get_method

    fields = {f.name for f in dataclasses.fields(get_method(name).Config)}
    return {"sensor": sensor} if sensor and "sensor" in fields else {}


def compare(
    frames: Sequence[Path],
    methods: Sequence[str],
    out: Path,
    *,
    protocol: str = "patchworkpp",
    max_range: float | None = None,
    xyz_only: bool = False,
    sensor: str | None = None,
    ref_recall: float = 0.992,
    ref_precision: float = 0.924,
    progress: bool = True,
    write: bool = True,
) -> list[MethodSummary]:
    """Run ``methods`` over ``frames`` and write the comparison into ``out``.

    Raises
    ------
    ValueError
        No frame has ground truth, or an unknown method.
    """
    from tqdm import tqdm

    from . import io
    from .evaluation import Accumulator, find_gt, load_gt
    from .methods import make_segmenter

    pairs = [(f, find_gt(f)) for f in frames]
    missing = [f.name for f, g in pairs if g is None]
    pairs = [(f, g) for f, g in pairs if g is not None]
    if missing:
        log.warning("%d frame(s) without ground truth skipped: %s", len(missing),
                    ", ".join(missing[:5]))
    if not pairs:
        raise ValueError("no frame has ground truth (<stem>.label, <file>.ann or <stem>.gt.npy)")
    segs = [make_segmenter(m, **_params_for(m, sensor)) for m in methods]
    data = []
    for f, g in pairs:
        cloud = io.read_cloud(f, xyz_only=xyz_only)
        gt = load_gt(g, len(cloud), xyz=cloud.xyz, protocol=protocol)
        data.append((f, cloud, gt))
    summaries = []
    total = len(segs) * len(data)
    bar = tqdm(total=total, desc="compare", unit="run", disable=not progress)
    for seg in segs:
        acc = Accumulator()
        ms, per = [], []
        seg.segment(data[0][1])  # warm-up: compilation, weights
        has_score = True
        for f, cloud, gt in data:
            res = seg.segment(cloud)
            ms.append(res.timings["total"])
            if len(np.unique(res.score[res.valid])) <= 2:
                has_score = False
            m = acc.add(res, gt, valid=res.valid, xyz=cloud.xyz, max_range=max_range)
            per.append((f.name, m))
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
        _write(summaries, Path(out), data, protocol, max_range, ref_recall, ref_precision,
               {s.name: s.params for s in segs})
    return summaries


def _fmt(v: float) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.4f}"


def _write(summaries, out, data, protocol, max_range, ref_recall, ref_precision, params):
    from .cli import write_config
    from .io import atomic_write_text
    from .viz import plot_pr

    out.mkdir(parents=True, exist_ok=True)
    rng = "all points" if max_range is None else f"points within {max_range:g} m"
    lines = [
        f"# Method comparison: {len(data)} frames, protocol `{protocol}`, {rng}", "",
        "Precision, recall, F1 and IoU are per-frame means; AP, best F and the reference points "
        f"are pooled over all points (P@R = precision at recall {ref_recall}, R@P = recall at "
        f"precision {ref_precision}); '-' = the method gives no score.", "",
        "| method | precision | recall | F1 | IoU | AP | best F | P@R | R@P | ms median | ms p90 "
        "| frames |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    csv = ["method,precision,recall,f1,iou,ap,best_f,precision_at_recall,recall_at_precision,"
           "ms_median,ms_p90,frames"]
    for s in summaries:
        m, p = s.mean, s.pooled
        vals = [m["precision"], m["recall"], m["f1"], m["iou"], p["ap"], p["best_f"],
                p["precision_at_recall"], p["recall_at_precision"]]
        lines.append(f"| {s.name} | " + " | ".join(_fmt(v) for v in vals)
                     + f" | {s.ms_median:.2f} | {s.ms_p90:.2f} | {len(s.ms)} |")
        csv.append(",".join([s.name] + [f"{v:.6f}" for v in vals]
                            + [f"{s.ms_median:.3f}", f"{s.ms_p90:.3f}", str(len(s.ms))]))
    atomic_write_text(out / "results.md", "\n".join(lines) + "\n")
    atomic_write_text(out / "results.csv", "\n".join(csv) + "\n")
    rows = ["method,frame,precision,recall,f1,iou,accuracy,ap,ms"]
    for s in summaries:
        for (name, m), t in zip(s.per_frame, s.ms):
            rows.append(f"{s.name},{name},{m.precision:.6f},{m.recall:.6f},{m.f1:.6f},"
                        f"{m.iou:.6f},{m.accuracy:.6f},{m.ap:.6f},{t:.3f}")
    atomic_write_text(out / "per_frame.csv", "\n".join(rows) + "\n")
    curves = {s.name: (*s.curve, s.pooled["ap"]) for s in summaries if s.curve is not None}
    points = {s.name: (s.pooled["precision"], s.pooled["recall"]) for s in summaries
              if s.curve is None}
    plot_pr(curves, out / "pr.png", points=points,
            title=f"{len(data)} frames, {protocol}, {rng}")
    write_config(out, {"command": "compare", "frames": [str(f) for f, _, _ in data],
                       "protocol": protocol, "max_range": max_range, "ref_recall": ref_recall,
                       "ref_precision": ref_precision, "methods": params})
