"""``pcground demo``: the embedded default job (no download needed).

Simulates a scene with :mod:`pcground.sim`, runs every registered method on it, prints a table
(precision, recall, F1, IoU, AP, ms/frame) and writes into ``--out``: ``results.md``,
``results.csv``, a bird's-eye view PNG per method, a PR plot and ``config.json``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ._common import CLIError, user_errors


def add_parsers(sub) -> None:
    s = sub.add_parser("demo", help="simulate a scene, run every method, print a result table")
    s.add_argument("--scene", default="urban", help="urban, suburban, hilly, offroad or flat")
    s.add_argument("--seed", type=int, default=0, help="scene and scan seed")
    s.add_argument("--sensor", default="HDL-64E", help="sensor profile")
    s.add_argument("--methods", "-m", default="all", help="comma-separated methods, or 'all'")
    s.add_argument("--param", "-p", action="append", metavar="METHOD.NAME=VALUE",
                   help="parameter of one method (JSON value), repeatable")
    s.add_argument("--out", "-o", default="results/demo", help="output folder")
    s.add_argument("--repeat", type=int, default=3, help="timed runs per method (median)")
    s.set_defaults(func=run_demo)

    s = sub.add_parser("warmup", help="compile the numba kernels ahead (fills the per-user "
                                      "cache, so later first calls start warm)")
    s.add_argument("--methods", "-m", default=None,
                   help="comma-separated methods (default: the CNN and the baselines)")
    s.add_argument("--backend", default=None, help="backend of the cnn method")
    s.add_argument("--aot", action="store_true",
                   help="also compile the kernels ahead of time into an extension module "
                        "(needs a C compiler; later processes then neither compile nor import "
                        "numba: a fast first call even with an empty cache)")
    s.add_argument("--status", action="store_true",
                   help="only say whether this process would run compiled-ahead kernels or the "
                        "JIT (and why), and the CPU's capabilities; builds nothing")
    s.set_defaults(func=run_warmup)

    s = sub.add_parser("simulate", help="write simulated scans with SemanticKITTI labels")
    s.add_argument("--scene", default="urban", help="urban, suburban, hilly, offroad or flat")
    s.add_argument("--frames", type=int, default=5)
    s.add_argument("--seed", type=int, default=0, help="first seed")
    s.add_argument("--sensor", default="HDL-64E")
    s.add_argument("--out", "-o", required=True)
    s.set_defaults(func=run_simulate)


def run_warmup(args: argparse.Namespace) -> int:
    if args.status:
        return _kernel_status()

    methods = args.methods.split(",") if args.methods else None
    res = None
    with user_errors():
        if args.aot:  # the build warms the JIT up itself (its dispatchers give the signatures)
            from ..warmup import compile_ahead

            try:
                res = compile_ahead(methods, backend=args.backend)
            except RuntimeError as exc:
                raise CLIError(str(exc)) from exc
            times = res["warmup"]
        else:
            from ..warmup import warmup

            times = warmup(methods, backend=args.backend)
    for name, sec in times.items():
        print(f"{name:>16}: {sec:6.2f} s")
    print(f"kernel cache: {os.environ.get('NUMBA_CACHE_DIR', 'numba default')}")
    if res is not None:
        print(f"compiled {res['signatures']} kernel signatures ahead in {res['seconds']:.1f} s: "
              f"{res['library']}")
        if res["skipped"]:
            print(f"left to the JIT (not compilable ahead): {', '.join(res['skipped'])}")
    return 0


def _kernel_status() -> int:
    from .._kernels import aot
    from ..runtime import cpu_info

    st = aot.status()
    print(f"CPU: {cpu_info().describe()}")
    if st["used"]:
        print(f"kernels: compiled ahead ({st['signatures']} signatures, target {st['target']}) "
              f"from {st['folder']}")
    else:
        from .._kernels import prewarm

        print(f"kernels: numba JIT, cache {os.environ.get('NUMBA_CACHE_DIR', 'numba default')} "
              f"(compiled-ahead library not used: {st['reason']})")
        if prewarm._off():
            print(f"first call with an empty cache: no helper process ({prewarm.ENV}=0)")
        else:
            print("first call with an empty cache: a helper process compiles the far end of "
                  f"the method's kernels beside it ({prewarm.ENV}=0 turns it off)")
    return 0


def run_simulate(args: argparse.Namespace) -> int:
    from .. import sim

    if args.frames < 1:
        raise CLIError("--frames must be >= 1")
    with user_errors():
        paths = sim.write_dataset(args.out, args.frames, scene=args.scene, sensor=args.sensor,
                                  seed=args.seed)
    print(f"wrote {len(paths)} simulated {args.scene} frames (.bin + .label) into {args.out}")
    return 0


def _columns():
    """Columns of the demo's ``results.md`` / ``results.csv``."""
    from ..reporting import METRIC_COLUMNS, Column

    return (Column("method", "method", "", ""), *METRIC_COLUMNS, Column("ap", "AP"),
            Column("ms_per_frame", "ms/frame", ".2f", ".3f"))


def run_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from .. import sim
    from ..evaluation import evaluate, pr_curve
    from ..methods import make_segmenter
    from ..registry import applicable_params, list_methods
    from ..reporting import write_config, write_table
    from ..viz import plot_bev, plot_pr
    from .evaluate import _per_method_params

    names = list_methods() if args.methods == "all" else [m.strip() for m in
                                                          args.methods.split(",") if m.strip()]
    with user_errors():
        params = _per_method_params(args.param, names)
        scene = sim.make_scene(args.scene, seed=args.seed)
        cloud, ground = sim.scan(scene, sensor=args.sensor, seed=args.seed)
        segs = [make_segmenter(n, **{**applicable_params(n, {"sensor": args.sensor}),
                                     **params.get(n, {})}) for n in names]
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
        rows.append({"method": seg.name, **met.to_dict(),
                     "ms_per_frame": float(np.median(times))})
        plot_bev(cloud.xyz, res.mask, ground, out / f"bev_{seg.name}.png",
                 title=f"{seg.name} on simulated {args.scene} (seed {args.seed})")
        if len(np.unique(res.score)) > 2:
            p, r, _ = pr_curve(res.score, ground)
            curves[seg.name] = (p, r, met.ap)
        else:
            points[seg.name] = (met.precision, met.recall)
    plot_pr(curves, out / "pr.png", points=points,
            title=f"simulated {args.scene}, {args.sensor}, {len(cloud)} points")
    table = write_table(out, rows, _columns(), preamble=[
        f"# pcground demo: simulated {args.scene} scene (seed {args.seed}), "
        f"{args.sensor}, {len(cloud)} points, {int(ground.sum())} ground"])
    write_config(out, {"command": "demo", "scene": args.scene, "seed": args.seed,
                       "sensor": args.sensor, "repeat": args.repeat,
                       "methods": {s.name: s.params for s in segs}})
    print(table)
    print(f"wrote {out}/results.md, results.csv, pr.png, bev_*.png, config.json")
    return 0
