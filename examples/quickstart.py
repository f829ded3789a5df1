"""Segment a frame (a file, or a simulated scan when none is given) and report the result.

    python examples/quickstart.py [FRAME] [--method height] [--png out.png]
"""

from __future__ import annotations

import argparse

import pcground
from pcground import io, sim
from pcground.viz import plot_bev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("frame", nargs="?", help="a point-cloud file (default: a simulated scan)")
    ap.add_argument("--method", default=None)
    ap.add_argument("--png", default=None, help="write a bird's-eye view here")
    args = ap.parse_args()
    if args.frame:
        cloud, truth = io.read_cloud(args.frame), None
    else:
        cloud, truth = sim.scan(sim.scenes.urban(seed=0), seed=0)
    res = pcground.segment_ground(cloud, method=args.method)
    print(res.summary())
    if truth is not None:
        from pcground.evaluation import evaluate

        m = evaluate(res, truth)
        print(f"precision {m.precision:.4f}  recall {m.recall:.4f}  F1 {m.f1:.4f}")
    if args.png:
        plot_bev(cloud.xyz, res.mask, truth, args.png, title=res.method)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
