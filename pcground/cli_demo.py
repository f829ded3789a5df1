"""``pcground demo``: the embedded default job (no download needed).

Simulates a scene with :mod:`pcground.sim`, runs every registered method on it, prints a table
(precision, recall, F1, IoU, AP, ms/frame) and writes into ``--out``: ``results.md``,
``results.csv``, a bird's-eye view PNG per method, a PR plot and ``config.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_demo_parser(sub) -> None:
    s = sub.add_parser("demo", help="simulate a scene, run every method, print a result table")
    s.add_argument("--scene", default="urban", help="urban, suburban, hilly, offroad or flat")
    s.add_argument("--seed", type=int, default=0, help="scene and scan seed")
    s.add_argument("--sensor", default="HDL-64E", help="sensor profile")
    s.add_argument("--methods", default="all", help="comma-separated methods, or 'all'")
    s.add_argument("--out", "-o", default="results/demo", help="output folder")
    s.add_argument("--repeat", type=int, default=3, help="timed runs per method (median)")
    s.set_defaults(func=run_demo)

    s = sub.add_parser("simulate", help="write simulated scans with SemanticKITTI labels")
    s.add_argument("--scene", default="urban", help="urban, suburban, hilly, offroad or flat")
    s.add_argument("--frames", type=int, default=5)
    s.add_argument("--seed", type=int, default=0, help="first seed")
    s.add_argument("--sensor", default="HDL-64E")
    s.add_argument("--out", "-o", required=True)
    s.set_defaults(func=run_simulate)


def run_simulate(args: argparse.Namespace) -> int:
    from . import sim
    from .cli import CLIError

    if args.frames < 1:
        raise CLIError("--frames must be >= 1")
    try:
        paths = sim.write_dataset(args.out, args.frames, scene=args.scene, sensor=args.sensor,
                                  seed=args.seed)
    except ValueError as err:
        raise CLIError(str(err)) from None
    print(f"wrote {len(paths)} simulated {args.scene} frames (.bin + .label) into {args.out}")
    return 0


def run_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from . import sim
    from .cli import CLIError, write_config
    from .evaluation import evaluate
    from .io import atomic_write_text
    from .methods import list_methods, make_segmenter
    from .viz import plot_bev, plot_pr

    names = list_methods() if args.methods == "all" else [m.strip() for m in
                                                          args.methods.split(",") if m.strip()]
    try:
        scene = sim.make_scene(args.scene, seed=args.seed)
        cloud, ground = sim.scan(scene, sensor=args.sensor, seed=args.seed)
        segs = [make_segmenter(n, sensor=args.sensor) if _takes_sensor(n) else make_segmenter(n)
                for n in names]
    except ValueError as err:
        raise CLIError(str(err)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, curves, points = [], {}, {}
    for seg in segs:
        seg.segment(cloud)  # warm-up (JIT compilation, weights)
        times, res = [], None
        for _ in range(max(1, args.repeat)):
            res = seg.segment(cloud)
            times.append(res.timings["total"])
        met = evaluate(res, ground, valid=res.valid)
        rows.append((seg.name, met, float(np.median(times))))
        plot_bev(cloud.xyz, res.mask, ground, out / f"bev_{seg.name}.png",
                 title=f"{seg.name} on simulated {args.scene} (seed {args.seed})")
        from sklearn.metrics import precision_recall_curve

        if len(np.unique(res.score)) > 2:
            p, r, _ = precision_recall_curve(ground, res.score)
            curves[seg.name] = (p, r, met.ap)
        else:
            points[seg.name] = (met.precision, met.recall)
    plot_pr(curves, out / "pr.png", points=points,
            title=f"simulated {args.scene}, {args.sensor}, {len(cloud)} points")
    header = "| method | precision | recall | F1 | IoU | AP | ms/frame |"
    lines = [f"# pcground demo: simulated {args.scene} scene (seed {args.seed}), "
             f"{args.sensor}, {len(cloud)} points, {int(ground.sum())} ground", "", header,
             "|---|---:|---:|---:|---:|---:|---:|"]
    csv = ["method,precision,recall,f1,iou,ap,ms_per_frame"]
    for name, m, ms in rows:
        lines.append(f"| {name} | {m.precision:.4f} | {m.recall:.4f} | {m.f1:.4f} | "
                     f"{m.iou:.4f} | {m.ap:.4f} | {ms:.2f} |")
        csv.append(f"{name},{m.precision:.6f},{m.recall:.6f},{m.f1:.6f},{m.iou:.6f},"
                   f"{m.ap:.6f},{ms:.3f}")
    table = "\n".join(lines) + "\n"
    atomic_write_text(out / "results.md", table)
    atomic_write_text(out / "results.csv", "\n".join(csv) + "\n")
    write_config(out, {"command": "demo", "scene": args.scene, "seed": args.seed,
                       "sensor": args.sensor, "repeat": args.repeat,
                       "methods": {s.name: s.params for s in segs}})
    print(table)
    print(f"wrote {out}/results.md, results.csv, pr.png, bev_*.png, config.json")
    return 0


def _takes_sensor(name: str) -> bool:
    import dataclasses

    from .methods import get_method

    return "sensor" in {f.name for f in dataclasses.fields(get_method(name).Config)}
