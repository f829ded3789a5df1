"""Accuracy and speed of the classical baselines beside Patchwork++, and the heuristic labels.

Run: ``python benchmarks/bench_baselines.py [--repeat 5]``. On the six labelled SemanticKITTI
frames of the shared data folder (Patchwork++-paper protocol: vegetation and unlabelled points
ignored) it prints the per-frame mean precision / recall / F1 of every baseline and of
Patchwork++, the median ms per frame of each measured in the same run and the ratio to
Patchwork++, and the precision of the heuristic labels (both classes) with their coverage.
"""

from __future__ import annotations

import argparse

import numpy as np
from _common import DATA, machine, median_ms

import pcground
from pcground import io
from pcground.autolabel import ABSTAIN, AutoLabeler
from pcground.evaluation import evaluate, semantickitti_gt

METHODS = ("height", "polar_grid", "ring_breakpoint", "range_diff", "mrf")


def patchworkpp_mask(pts: np.ndarray) -> np.ndarray:
    import pypatchworkpp

    p = pypatchworkpp.Parameters()
    p.verbose = False
    pw = pypatchworkpp.patchworkpp(p)
    pw.estimateGround(np.ascontiguousarray(pts, dtype=np.float32))
    mask = np.zeros(len(pts), dtype=bool)
    mask[np.asarray(pw.getGroundIndices(), dtype=np.int64)] = True
    return mask


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    paths = sorted((DATA / "semantickitti").glob("*.bin"))
    if not paths:
        raise SystemExit(f"no labelled frames under {DATA / 'semantickitti'}")
    frames = []
    for p in paths:
        pts = io.read_kitti_bin(p)
        gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(pts)))
        frames.append((p.stem, pts, pcground.as_cloud(pts), gt))
    rows = {}
    pw_ms = [median_ms(lambda pts=pts: patchworkpp_mask(pts), args.repeat)
             for _, pts, _, _ in frames]
    rows["patchworkpp"] = ([evaluate(patchworkpp_mask(pts), gt) for _, pts, _, gt in frames],
                           pw_ms)
    for name in METHODS:
        seg = pcground.make_segmenter(name)
        mets, ms = [], []
        for _, _, cloud, gt in frames:
            ms.append(median_ms(lambda cloud=cloud, seg=seg: seg.segment(cloud), args.repeat))
            mets.append(evaluate(seg.segment(cloud), gt))
        rows[name] = (mets, ms)
    pw = float(np.median(pw_ms))
    print(f"machine: {machine()}; {len(frames)} labelled SemanticKITTI frames "
          f"({', '.join(f[0] for f in frames)}), protocol patchworkpp, median of "
          f"{args.repeat} timed runs per frame")
    print("| method | precision | recall | F1 (mean) | F1 (min) | ms/frame | x Patchwork++ |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, (mets, ms) in rows.items():
        p = np.mean([m.precision for m in mets])
        r = np.mean([m.recall for m in mets])
        f = [m.f1 for m in mets]
        t = float(np.median(ms))
        print(f"| {name} | {p:.4f} | {r:.4f} | {np.mean(f):.4f} | {np.min(f):.4f} | "
              f"{t:.2f} | {t / pw:.2f} |")
    labeler = AutoLabeler()
    gp, npr, cov = [], [], []
    for _, _, cloud, gt in frames:
        lab = labeler.label(cloud)
        k = gt >= 0
        gp.append(((lab == 1) & (gt == 1)).sum() / max(1, ((lab == 1) & k).sum()))
        npr.append(((lab == 0) & (gt == 0)).sum() / max(1, ((lab == 0) & k).sum()))
        cov.append(float((lab[k] != ABSTAIN).mean()))
    print()
    print(f"heuristic labels ({', '.join(labeler.config.methods)}; ground >= "
          f"{labeler.config.ground_min}, not ground < {labeler.config.nonground_max}):")
    print("| frame | ground precision | not-ground precision | coverage |")
    print("|---|---:|---:|---:|")
    for (name, *_), a, b, c in zip(frames, gp, npr, cov):
        print(f"| {name} | {a:.4f} | {b:.4f} | {c:.3f} |")
    print(f"| min | {min(gp):.4f} | {min(npr):.4f} | {min(cov):.3f} |")


if __name__ == "__main__":
    main()
