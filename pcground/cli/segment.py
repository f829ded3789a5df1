"""``pcground methods``, ``pcground segment`` and ``pcground label``."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ..labels import LABEL_GROUND, LABEL_INVALID, LABEL_NONGROUND
from ._common import CLIError, add_param_option, parse_params, user_errors


def add_parsers(sub) -> None:
    s = sub.add_parser("methods", help="list registered methods and their parameters")
    s.set_defaults(func=cmd_methods)

    s = sub.add_parser("segment", help="segment a file or a folder of frames")
    s.add_argument("input", help="a point-cloud file, a folder of them or a SemanticKITTI "
                                 "sequences folder")
    s.add_argument("--method", "-m", default=None, help="method name (default: best available)")
    add_param_option(s)
    s.add_argument("--out", "-o", required=True, help="output folder")
    s.add_argument("--format", choices=("npy", "label", "both"), default="npy",
                   help="npy: uint8 0/1 per point; label: SemanticKITTI uint32 "
                        f"({LABEL_GROUND} ground, {LABEL_NONGROUND} not ground, "
                        f"{LABEL_INVALID} invalid)")
    s.add_argument("--scores", action="store_true", help="also write float32 <stem>.score.npy")
    s.add_argument("--xyz-only", action="store_true", help=".bin files hold float32 x 3")
    s.add_argument("--resume", action="store_true",
                   help="skip frames whose outputs exist (same method and parameters only)")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_segment)

    s = sub.add_parser("label", help="heuristic ground labels for a folder of frames")
    s.add_argument("data", help="a point-cloud file or a folder of them")
    s.add_argument("--out", "-o", required=True, help="output folder (<stem>.npy int8 labels)")
    s.add_argument("--methods", default=None,
                   help="comma-separated baselines to combine (default: polar_grid,"
                        "ring_breakpoint,range_diff,mrf)")
    s.add_argument("--ground-min", type=float, default=0.8, help="score for a ground label")
    s.add_argument("--nonground-max", type=float, default=0.2,
                   help="score below which a point is labelled not ground")
    s.add_argument("--max-range", type=float, default=None, help="abstain beyond, metres")
    s.add_argument("--sensor", default="HDL-64E", help="sensor profile")
    s.add_argument("--sensor-height", type=float, default=None, help="metres")
    s.add_argument("--workers", type=int, default=1, help="processes")
    s.add_argument("--shard", default=None, metavar="I/N", help="label every N-th frame from I")
    s.add_argument("--resume", action="store_true", help="skip frames already labelled")
    s.add_argument("--xyz-only", action="store_true", help=".bin files hold float32 x 3")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_label)


def cmd_methods(args: argparse.Namespace) -> int:
    from ..registry import default_method, get_method, list_methods

    default = default_method()
    for name in list_methods():
        cls = get_method(name)
        fields = dataclasses.fields(cls.Config)
        desc = ", ".join(f"{f.name}={getattr(cls.Config(), f.name)!r}" for f in fields)
        mark = " (default)" if name == default else ""
        print(f"{name}{mark}: {desc}")
    return 0


def cmd_segment(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from .. import io
    from ..datasets import Dataset, Outputs
    from ..labels import to_semantickitti_label
    from ..methods import make_segmenter
    from ..reporting import write_config

    suffix = {"npy": [".npy"], "label": [".label"], "both": [".npy", ".label"]}[args.format]
    if args.scores:
        suffix.append(".score.npy")
    with user_errors():
        ds = Dataset(args.input, xyz_only=args.xyz_only)
        if not len(ds):
            raise CLIError(f"no point-cloud files in {args.input}")
        seg = make_segmenter(args.method, **parse_params(args.param))
        plan = Outputs(ds, args.out, suffix, resume=args.resume)
        config = {"command": "segment", "method": seg.name, "params": seg.params,
                  "input": str(args.input), "layout": ds.layout, "frames": len(ds),
                  "format": args.format, "xyz_only": args.xyz_only, "scores": args.scores,
                  "label_values": {"npy": "uint8 1 ground, 0 not ground or invalid",
                                   "label": {"ground": LABEL_GROUND,
                                             "not_ground": LABEL_NONGROUND,
                                             "invalid": LABEL_INVALID}}}
        plan.prepare(config, config_keys=("method", "params", "format", "scores", "xyz_only"))
    write_config(plan.out, config)
    done = skipped = 0
    times = []
    for ref in tqdm(ds.frames, desc=f"segment[{seg.name}]", unit="frame", disable=args.quiet):
        if plan.done(ref):
            skipped += 1
            continue
        cloud = io.read_cloud(ref.path, xyz_only=ref.xyz_only)
        res = seg.segment(cloud)
        times.append(res.timings["total"])
        protect = plan.protect(ref)
        if ".npy" in suffix:
            with io.atomic_open(plan.path(ref, ".npy"), protect=protect) as fh:
                np.save(fh, res.mask.astype(np.uint8), allow_pickle=False)
        if ".label" in suffix:
            io.write_label(plan.path(ref, ".label"), to_semantickitti_label(res.mask, res.valid),
                           protect=protect)
        if args.scores:
            with io.atomic_open(plan.path(ref, ".score.npy"), protect=protect) as fh:
                np.save(fh, res.score, allow_pickle=False)
        done += 1
    med = float(np.median(times)) if times else float("nan")
    print(f"segmented {done} frame(s) with {seg.name} into {plan.out} "
          f"(skipped {skipped} finished; median {med:.1f} ms/frame)")
    return 0


def cmd_label(args: argparse.Namespace) -> int:
    from ..autolabel import DEFAULT_METHODS, AutoLabelConfig, AutoLabeler, label_dataset
    from ..datasets import Dataset
    from ..reporting import write_config

    with user_errors():
        ds = Dataset(args.data, xyz_only=args.xyz_only)
    if args.shard:
        try:
            i, n = (int(v) for v in args.shard.split("/"))
        except ValueError:
            raise CLIError(f"--shard expects I/N, got {args.shard!r}") from None
        if not 0 <= i < n:
            raise CLIError(f"--shard {args.shard}: need 0 <= I < N")
        ds = ds.shard(i, n)
    if not len(ds):
        raise CLIError(f"no point-cloud files to label in {args.data}")
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods else \
        DEFAULT_METHODS
    with user_errors():
        cfg = AutoLabelConfig(methods=methods, ground_min=args.ground_min,
                              nonground_max=args.nonground_max, max_range=args.max_range,
                              sensor=args.sensor, sensor_height=args.sensor_height)
        AutoLabeler(cfg)  # validates methods and parameters before any work
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out, {"command": "label", "input": str(args.data), "frames": len(ds),
                       "shard": args.shard, "xyz_only": args.xyz_only,
                       "autolabel": cfg.to_dict(),
                       "label_values": "int8 .npy: 1 ground, 0 not ground, -1 abstain"},
                 name="label_config.json")
    st = label_dataset(ds, out, cfg, workers=max(1, args.workers), resume=args.resume,
                       progress=not args.quiet)
    pts = max(1, st["points"])
    print(f"labelled {st['done']} frame(s) into {out} (skipped {st['skipped']} finished): "
          f"{st['ground'] / pts:.1%} ground, {st['abstain'] / pts:.1%} abstained")
    return 0
