"""``pcground methods``, ``pcground segment`` and ``pcground label``."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ..labels import LABEL_GROUND, LABEL_INVALID, LABEL_NONGROUND
from ._common import (
    CLIError,
    add_config_option,
    add_param_option,
    load_config,
    merged_params,
    report_failures,
    user_errors,
)


def add_parsers(sub) -> None:
    s = sub.add_parser("methods", help="list registered methods and their parameters")
    s.set_defaults(func=cmd_methods)

    s = sub.add_parser("segment", help="segment a file or a folder of frames")
    s.add_argument("input", help="a point-cloud file, a folder of them or a SemanticKITTI "
                                 "sequences folder")
    s.add_argument("--method", "-m", default=None, help="method name (default: best available)")
    add_param_option(s)
    add_config_option(s)
    s.add_argument("--sensor", default=None,
                   help="sensor profile for methods that take one (default: detected per frame)")
    s.add_argument("--sensor-height", type=float, default=None,
                   help="metres above the ground (default: fitted per frame)")
    s.add_argument("--out", "-o", required=True, help="output folder")
    s.add_argument("--format", choices=("npy", "label", "both"), default=None,
                   help="npy: uint8 0/1 per point; label: SemanticKITTI uint32 "
                        f"({LABEL_GROUND} ground, {LABEL_NONGROUND} not ground, "
                        f"{LABEL_INVALID} invalid); default npy")
    s.add_argument("--scores", action="store_const", const=True, default=None,
                   help="also write float32 <stem>.score.npy")
    s.add_argument("--topic", default=None,
                   help="the PointCloud2 topic of a bag with several (the output bag splits it "
                        "into <topic>/ground and <topic>/nonground)")
    s.add_argument("--xyz-only", action="store_const", const=True, default=None,
                   help=".bin files hold float32 x 3 (default: detected per file)")
    s.add_argument("--resume", action="store_true",
                   help="skip frames whose outputs exist (same method and parameters only)")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_segment)

    s = sub.add_parser("label", help="heuristic ground labels for a folder of frames")
    s.add_argument("data", help="a point-cloud file or a folder of them")
    s.add_argument("--out", "-o", required=True, help="output folder (<stem>.npy int8 labels)")
    s.add_argument("--methods", "-m", default=None,
                   help="comma-separated baselines to combine (default: polar_grid,"
                        "ring_breakpoint,range_diff,mrf)")
    s.add_argument("--ground-min", type=float, default=None,
                   help="score for a ground label (default 0.8)")
    s.add_argument("--nonground-max", type=float, default=None,
                   help="score below which a point is labelled not ground (default 0.2)")
    s.add_argument("--max-range", type=float, default=None, help="abstain beyond, metres")
    s.add_argument("--sensor", default=None, help="sensor profile (default: detected per frame)")
    s.add_argument("--sensor-height", type=float, default=None, help="metres")
    s.add_argument("--workers", type=int, default=1, help="processes")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask distributed cluster (e.g. tcp://10.0.0.5:8786); the "
                        "workers must see the same input and output paths")
    s.add_argument("--topic", default=None, help="the PointCloud2 topic of a bag")
    s.add_argument("--shard", default=None, metavar="I/N", help="label every N-th frame from I")
    s.add_argument("--resume", action="store_true", help="skip frames already labelled")
    add_config_option(s)
    s.add_argument("--xyz-only", action="store_const", const=True, default=None,
                   help=".bin files hold float32 x 3 (default: detected per file)")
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

    conf = load_config(args.config)
    fmt = args.format or conf.get("format") or "npy"
    if fmt not in ("npy", "label", "both"):
        raise CLIError(f"format {fmt!r}: use npy, label or both")
    scores = bool(args.scores if args.scores is not None else conf.get("scores", False))
    xyz_only = args.xyz_only if args.xyz_only is not None else conf.get("xyz_only")
    args.format, args.scores, args.xyz_only = fmt, scores, xyz_only
    suffix = {"npy": [".npy"], "label": [".label"], "both": [".npy", ".label"]}[fmt]
    if scores:
        suffix.append(".score.npy")
    with user_errors():
        ds = Dataset(args.input, xyz_only=xyz_only, topic=args.topic)
        if not len(ds):
            raise CLIError(f"no point-cloud files in {args.input}" + "".join(
                f"; {p}: {why}" for p, why in ds.unopened))
        from ..registry import applicable_params, default_method

        method = args.method or conf.get("method") or default_method()
        shared = applicable_params(method, {"sensor": args.sensor,
                                            "sensor_height": args.sensor_height})
        seg = make_segmenter(method, **{**shared, **merged_params(conf, args.param)})
        plan = Outputs(ds, args.out, suffix, resume=args.resume)
        config = {"command": "segment", "method": seg.name, "params": seg.params,
                  "input": str(args.input), "layout": ds.layout, "frames": len(ds),
                  "format": args.format, "xyz_only": args.xyz_only, "scores": args.scores,
                  "label_values": {"npy": "uint8 1 ground, 0 not ground or invalid",
                                   "label": {"ground": LABEL_GROUND,
                                             "not_ground": LABEL_NONGROUND,
                                             "invalid": LABEL_INVALID}}}
        plan.prepare(config, config_keys=("method", "params", "format", "scores", "xyz_only"))
    # every bag (given, or in the folder given) gets a copy with its clouds split in two
    split_bags = {path: plan.out / (path.name.removesuffix(".bag").removesuffix(".mcap")
                                    + "_ground_split")
                  for path, src in ds.sources.items() if getattr(src, "layout", "") == "bag"}
    if len(set(split_bags.values())) < len(split_bags):
        raise CLIError("two bags of the folder would write the same split bag: "
                       + ", ".join(sorted(str(p) for p in split_bags)))
    if ds.layout == "bag":
        config["output_bag"] = str(split_bags[ds.path])
    elif split_bags:
        config["output_bags"] = {str(k): str(v) for k, v in split_bags.items()}
    for split_bag in split_bags.values():
        if split_bag.exists() and not args.resume:
            raise CLIError(f"{split_bag} exists: a bag is never overwritten; choose another "
                           "--out")
    write_config(plan.out, config)
    done = 0
    times = []
    failed: list[tuple[str, str]] = [(str(p), why) for p, why in ds.unopened]
    masks: dict[Path, dict[int, np.ndarray]] = {p: {} for p in split_bags}
    detected: dict[str, dict] = {}
    todo = [r for r in ds.frames if not plan.done(r)
            and not (r.path in split_bags and split_bags[r.path].exists())]  # a finished bag
    skipped = len(ds.frames) - len(todo)
    bar = tqdm(total=len(todo), desc=f"segment[{seg.name}]", unit="frame", disable=args.quiet)
    for _, ref, cloud in ds.select(todo).stream():
        bar.update()
        if isinstance(cloud, Exception):  # this frame only: finish the others
            failed.append((ref.name if ref.index is not None else str(ref.path), str(cloud)))
            continue
        try:
            res = seg.segment(cloud)
        except (ValueError, OSError) as err:
            failed.append((ref.name if ref.index is not None else str(ref.path), str(err)))
            continue
        if ref.path in masks and ref.index is not None:
            masks[ref.path][ref.index] = res.mask
        times.append(res.timings["total"])
        if "detected" in res.params:
            detected[ref.name if ref.index is not None else str(ref.path)] = {
                **res.params["detected"],
                **({"fallback_used": res.params["fallback_used"]}
                   if "fallback_used" in res.params else {})}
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
    bar.close()
    for path, split_bag in split_bags.items():
        if not masks[path] or split_bag.exists():
            continue
        from ..io.bags import write_split_bag

        # frames finished by an earlier, interrupted run (--resume): their masks from the
        # outputs they wrote, so that the split bag holds every message
        for ref in ds.frames:
            if ref.path == path and ref.index not in masks[path] and plan.done(ref):
                masks[path][ref.index] = _written_mask(plan, ref)

        src = ds.sources[path]
        write_split_bag(split_bag, src, masks[path])
        print(f"wrote {split_bag} ({src.topic}/ground and /nonground, "
              f"{len(masks[path])} message(s))")
    if detected:  # what was detected per frame, beside config.json (merged on --resume)
        import json

        path = plan.out / "detected.json"
        old = json.loads(path.read_text()) if path.is_file() else {}
        io.atomic_write_text(path, json.dumps({**old, **detected}, indent=1, sort_keys=True))
    med = float(np.median(times)) if times else float("nan")
    print(f"segmented {done} frame(s) with {seg.name} into {plan.out} "
          f"(skipped {skipped} finished; median {med:.1f} ms/frame)")
    return report_failures(failed)


def _written_mask(plan, ref):
    """The ground mask a frame's outputs of an earlier run hold (``.npy`` or ``.label``)."""
    import numpy as np

    from .. import io

    if ".npy" in plan.suffixes:
        return np.load(plan.path(ref, ".npy"), allow_pickle=False).astype(bool)
    return (io.read_label(plan.path(ref, ".label")) & 0xFFFF) == LABEL_GROUND


def cmd_label(args: argparse.Namespace) -> int:
    from ..autolabel import DEFAULT_METHODS, AutoLabelConfig, AutoLabeler, label_dataset
    from ..datasets import Dataset
    from ..reporting import write_config

    with user_errors():
        ds = Dataset(args.data, xyz_only=args.xyz_only, topic=args.topic)
    if args.shard:
        try:
            i, n = (int(v) for v in args.shard.split("/"))
        except ValueError:
            raise CLIError(f"--shard expects I/N, got {args.shard!r}") from None
        if not 0 <= i < n:
            raise CLIError(f"--shard {args.shard}: need 0 <= I < N")
        ds = ds.shard(i, n)
    if not len(ds):
        raise CLIError(f"no point-cloud files to label in {args.data}" + "".join(
            f"; {p}: {why}" for p, why in ds.unopened))
    conf = load_config(args.config).get("autolabel") or {}
    if not isinstance(conf, dict):
        raise CLIError("--config: 'autolabel' must be a mapping (a label_config.json)")
    given = {"ground_min": args.ground_min, "nonground_max": args.nonground_max,
             "max_range": args.max_range, "sensor": args.sensor,
             "sensor_height": args.sensor_height}
    if args.methods:
        given["methods"] = tuple(m.strip() for m in args.methods.split(","))
    import dataclasses

    known = {f.name for f in dataclasses.fields(AutoLabelConfig)}
    unknown = sorted(set(conf) - known)
    if unknown:
        raise CLIError(f"--config: unknown autolabel setting(s) {', '.join(unknown)}; valid: "
                       f"{', '.join(sorted(known))}")
    fields = {**conf, **{k: v for k, v in given.items() if v is not None}}
    fields.setdefault("methods", DEFAULT_METHODS)
    with user_errors():
        cfg = AutoLabelConfig(**fields)
        AutoLabeler(cfg)  # validates methods and parameters before any work
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out, {"command": "label", "input": str(args.data), "frames": len(ds),
                       "shard": args.shard, "xyz_only": args.xyz_only, "topic": args.topic,
                       "autolabel": cfg.to_dict(),
                       "label_values": "int8 .npy: 1 ground, 0 not ground, -1 abstain"},
                 name="label_config.json")
    st = label_dataset(ds, out, cfg, workers=max(1, args.workers), resume=args.resume,
                       progress=not args.quiet, scheduler=args.scheduler)
    pts = max(1, st["points"])
    print(f"labelled {st['done']} frame(s) into {out} (skipped {st['skipped']} finished): "
          f"{st['ground'] / pts:.1%} ground, {st['abstain'] / pts:.1%} abstained")
    return report_failures(st["failed"])
