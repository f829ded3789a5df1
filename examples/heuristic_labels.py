"""Heuristic ground labels for a folder of unlabelled frames, and how good they are.

    python examples/heuristic_labels.py [FRAMES_DIR] [--out labels] [--workers 2]

Labels every frame (``pcground.autolabel``: confident agreement of the baselines, -1 where
they abstain). Where ground truth lies beside a frame it prints the precision of both classes
and the coverage. Without FRAMES_DIR it labels three simulated suburban frames.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from pcground import io, sim
from pcground.autolabel import AutoLabelConfig, label_dataset
from pcground.datasets import Dataset


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("frames", nargs="?")
    ap.add_argument("--out", default="results/labels")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(args.frames) if args.frames else Path(tmp)
        if not args.frames:
            sim.write_dataset(src, 3, scene="suburban", seed=50)
        ds = Dataset(src)
        out = Path(args.out)
        stats = label_dataset(ds, out, AutoLabelConfig(), workers=args.workers, progress=False)
        print(f"labelled {stats['done']} frames: {stats['ground'] / stats['points']:.1%} "
              f"ground, {stats['abstain'] / stats['points']:.1%} abstained")
        for smp in ds.with_ground_truth():
            gt = smp.gt
            lab = io.read_labels(out / (smp.ref.stem + ".npy"), len(smp.cloud))
            k = gt >= 0
            gp = ((lab == 1) & (gt == 1)).sum() / max(1, ((lab == 1) & k).sum())
            npr = ((lab == 0) & (gt == 0)).sum() / max(1, ((lab == 0) & k).sum())
            print(f"{smp.name}: ground precision {gp:.4f}, not-ground precision {npr:.4f}, "
                  f"coverage {np.mean(lab[k] >= 0):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
