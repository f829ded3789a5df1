"""The paper's Tables I-II for any data: accuracy and speed of every method, PR plot.

    python examples/compare_methods.py [DATA_DIR] [--out results/compare] [--max-range 60]

DATA_DIR holds frames with ground truth beside them (SemanticKITTI ``.label``, the paper's
``.bin.ann`` or ``.gt.npy``). Without it, five simulated urban frames are generated first.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from pcground import io, sim
from pcground.compare import compare
from pcground.methods import list_methods


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="?", help="labelled frames (default: simulated)")
    ap.add_argument("--out", default="results/compare")
    ap.add_argument("--methods", default="all")
    ap.add_argument("--max-range", type=float, default=None)
    ap.add_argument("--frames", type=int, default=5, help="simulated frames without DATA")
    args = ap.parse_args(argv)
    methods = list_methods() if args.methods == "all" else args.methods.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(args.data) if args.data else Path(tmp)
        if not args.data:
            sim.write_dataset(data, args.frames, scene="urban", seed=100)
        for max_range in ([args.max_range] if args.max_range else [None, 60.0]):
            out = Path(args.out) / ("all" if max_range is None else f"near{max_range:g}")
            rows = compare(io.find_frames(data), methods, out, max_range=max_range,
                           progress=False)
            print(f"\n{'all points' if max_range is None else f'within {max_range:g} m'}:")
            print("method            AP      P@R.992  R@P.924  best F   ms/frame")
            for s in rows:
                p = s.pooled
                print(f"{s.name:<16} {p['ap']:.4f}  {p['precision_at_recall']:.4f}   "
                      f"{p['recall_at_precision']:.4f}   {p['best_f']:.4f}   {s.ms_median:7.2f}")
            print(f"(tables and pr.png in {out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
