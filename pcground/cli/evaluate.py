"""``pcground compare``, ``pcground eval`` and ``pcground show``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import (
    CLIError,
    add_config_option,
    add_param_option,
    load_config,
    merged_params,
    parse_params,
    user_errors,
)


def add_parsers(sub) -> None:
    s = sub.add_parser("compare", help="run methods over a labelled dataset; tables and PR plot")
    s.add_argument("data", help="a folder of frames with ground truth beside them")
    s.add_argument("--methods", "-m", default=None,
                   help="comma-separated methods, or 'all' (default: all, or the config's)")
    add_config_option(s)
    s.add_argument("--protocol", default=None,
                   help="SemanticKITTI protocol: patchworkpp (default), patchwork or strict")
    s.add_argument("--max-range", type=float, default=None,
                   help="score only points within this range, metres (paper: 60)")
    s.add_argument("--sensor", default=None, help="sensor profile passed to the methods")
    s.add_argument("--param", "-p", action="append", metavar="METHOD.NAME=VALUE",
                   help="parameter of one method (JSON value), repeatable, e.g. "
                        "-p mrf.iterations=8")
    s.add_argument("--ref-recall", type=float, default=0.992,
                   help="recall at which the table gives each method's precision (P@R; "
                        "default 0.992, the paper's reference point)")
    s.add_argument("--ref-precision", type=float, default=0.924,
                   help="precision at which the table gives each method's recall (R@P; "
                        "default 0.924, the paper's reference point)")
    s.add_argument("--xyz-only", action="store_const", const=True, default=None,
                   help=".bin files hold float32 x 3 (default: detected per file)")
    s.add_argument("--topic", default=None, help="the point-cloud topic of a bag")
    s.add_argument("--out", "-o", required=True, help="output folder")
    s.add_argument("--resume", action="store_true",
                   help="go on from the checkpoint an interrupted run of the same "
                        "configuration left in --out")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_compare)

    s = sub.add_parser("eval", help="score label files produced elsewhere")
    s.add_argument("pred", help="folder of <stem>.npy predictions (1/0; -1 = no prediction) or "
                                "<stem>.label (SemanticKITTI), optional <stem>.score.npy")
    s.add_argument("gt", help="folder of ground truth (.label, .ann or .gt.npy)")
    s.add_argument("--clouds", default=None,
                   help="folder of the frames (needed for --max-range and --protocol patchwork)")
    s.add_argument("--protocol", default="patchworkpp")
    s.add_argument("--max-range", type=float, default=None)
    s.add_argument("--xyz-only", action="store_const", const=True, default=None)
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("show", help="picture of a frame coloured by prediction / error")
    s.add_argument("file", help="a point-cloud file")
    s.add_argument("--method", "-m", default=None, help="method (default: best available)")
    add_param_option(s)
    add_config_option(s)
    s.add_argument("--labels", default=None, help="show these predictions instead (.npy 1/0)")
    s.add_argument("--frame", type=int, default=0,
                   help="which frame of a recording (bag, pcap) to show (default 0)")
    s.add_argument("--topic", default=None, help="the point-cloud topic of a bag")
    s.add_argument("--sensor", default=None,
                   help="sensor profile, passed to the method when it takes one (and used for "
                        "the range image; default: detected)")
    s.add_argument("--protocol", default="patchworkpp")
    s.add_argument("--xyz-only", action="store_const", const=True, default=None)
    s.add_argument("--no-3d", action="store_true", help="skip the Open3D render")
    s.add_argument("-o", "--out", required=True, help="PNG to write (the 3-D render goes to "
                                                      "<out>_3d.png)")
    s.set_defaults(func=cmd_show)


def _methods(spec: str) -> list[str]:
    from ..registry import list_methods

    if spec == "all":
        return list_methods()
    return [m.strip() for m in spec.split(",") if m.strip()]


def _per_method_params(items: list[str] | None, methods: list[str],
                       base: dict | None = None) -> dict[str, dict]:
    out: dict[str, dict] = {m: dict(p) for m, p in (base or {}).items() if m in methods}
    for key, value in parse_params(items).items():
        method, dot, name = key.partition(".")
        if not dot or not name:
            raise CLIError(f"compare -p expects METHOD.NAME=VALUE, got {key!r}")
        if method not in methods:
            raise CLIError(f"-p {key}: method {method!r} is not compared")
        out.setdefault(method, {})[name] = value
    return out


def cmd_compare(args: argparse.Namespace) -> int:
    from ..compare import compare
    from ..datasets import Dataset

    conf = load_config(args.config)
    conf_methods = conf.get("methods") if isinstance(conf.get("methods"), dict) else {}
    protocol = args.protocol or conf.get("protocol") or "patchworkpp"
    max_range = args.max_range if args.max_range is not None else conf.get("max_range")
    with user_errors():
        methods = _methods(args.methods) if args.methods else (list(conf_methods) or
                                                               _methods("all"))
        ds = Dataset(args.data, xyz_only=args.xyz_only, protocol=protocol, topic=args.topic)
        summaries = compare(ds, methods, Path(args.out), protocol=protocol,
                            max_range=max_range, sensor=args.sensor,
                            params=_per_method_params(args.param, methods, conf_methods),
                            ref_recall=args.ref_recall, ref_precision=args.ref_precision,
                            progress=not args.quiet, resume=args.resume)
    print((Path(args.out) / "results.md").read_text())
    print(f"wrote {args.out}/results.md, results.csv, per_frame.csv, pr.png, config.json "
          f"({len(summaries)} methods)")
    return 0


def _eval_columns():
    """Columns of the table ``eval`` prints."""
    from ..reporting import METRIC_COLUMNS, Column

    return (Column("average", "average", "", ""), *METRIC_COLUMNS,
            Column("accuracy", "accuracy"), Column("ap", "AP"))


def cmd_eval(args: argparse.Namespace) -> int:
    import numpy as np

    from .. import io
    from ..datasets import Dataset, gt_files
    from ..evaluation import Accumulator
    from ..reporting import format_table

    pred_dir, gt_dir = Path(args.pred), Path(args.gt)
    if not pred_dir.is_dir() or not gt_dir.is_dir():
        raise CLIError("pred and gt must be folders")
    gts = gt_files(gt_dir)
    clouds = {}
    if args.clouds:
        with user_errors():
            clouds = Dataset(args.clouds, xyz_only=args.xyz_only).by_stem()
    acc = Accumulator()
    used = 0
    coverage = []
    for stem, g in gts.items():
        pred = _read_prediction(pred_dir, stem)
        if pred is None:
            continue
        xyz = None
        if stem in clouds:
            xyz = io.read_cloud(clouds[stem].path, xyz_only=clouds[stem].xyz_only).xyz
        elif args.max_range is not None or args.protocol == "patchwork":
            raise CLIError(f"--max-range / patchwork protocol need the frame of {stem}: --clouds")
        gt = io.read_ground_truth(g, len(pred), xyz=xyz, protocol=args.protocol)
        valid = pred >= 0
        coverage.append(float(valid[gt >= 0].mean()) if (gt >= 0).any() else 1.0)
        sf = pred_dir / (stem + ".score.npy")
        score = _read_scores(sf, len(pred)) if sf.is_file() else None
        acc.add(pred > 0, gt, valid=valid, score=score, xyz=xyz, max_range=args.max_range)
        used += 1
    if not used:
        raise CLIError(f"no prediction in {pred_dir} matches a ground-truth file in {gt_dir}")
    rows = [{"average": "per-frame mean", **acc.mean()}, {"average": "pooled", **acc.pooled()}]
    md, _ = format_table(rows, _eval_columns())
    print(f"{used} frames; predictions cover {np.mean(coverage):.1%} of the scored points")
    print(md, end="")
    return 0


def _read_prediction(folder: Path, stem: str):
    """``<stem>.npy`` (1 / 0 / -1) or ``<stem>.label`` (SemanticKITTI classes: ground classes
    1, unlabelled -1, others 0 -- what ``segment --format label`` writes), or None."""
    from .. import io
    from ..labels import semantickitti_gt

    npy, lab = folder / (stem + ".npy"), folder / (stem + ".label")
    try:
        if npy.is_file():
            return io.read_labels(npy)
        if lab.is_file():
            return semantickitti_gt(io.read_label(lab), protocol="strict")
    except io.FormatError as err:
        raise CLIError(f"{err} (predictions are (N,) integers: 1 ground, 0 not ground, -1 no "
                       "prediction, or SemanticKITTI .label; 'pcground segment' writes both)"
                       ) from None
    return None


def _read_scores(path: Path, n: int):
    import numpy as np

    try:
        s = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise CLIError(f"{path}: not a score .npy: {err}") from None
    if s.shape != (n,) or s.dtype.kind not in "fiub" or not np.isfinite(s).all():
        raise CLIError(f"{path}: scores must be ({n},) finite numbers, got {s.shape} {s.dtype}")
    return s.astype(np.float32)


def cmd_show(args: argparse.Namespace) -> int:
    import numpy as np

    from .. import io
    from ..autodetect import detected_rings
    from ..datasets import Dataset, find_gt
    from ..methods import make_segmenter
    from ..registry import applicable_params, default_method
    from ..viz import plot_show, prediction_colours, render_open3d

    sensor = args.sensor or "auto"
    with user_errors():
        ds = Dataset(args.file, xyz_only=args.xyz_only, topic=args.topic)
        if ds.source is not None:  # a recording: one of its frames
            if not 0 <= args.frame < len(ds):
                raise CLIError(f"--frame {args.frame}: {args.file} has {len(ds)} frame(s)")
            cloud = ds.read_cloud(args.frame)
        else:
            cloud = io.read_cloud(args.file, xyz_only=args.xyz_only)
    if args.labels:
        pred = np.load(args.labels, allow_pickle=False)
        if pred.shape != (len(cloud),):
            raise CLIError(f"{args.labels}: {pred.shape} labels for {len(cloud)} points")
        pred = pred > 0
        what = Path(args.labels).name
    else:
        conf = load_config(args.config)
        with user_errors():
            method = args.method or conf.get("method") or default_method()
            params = {**applicable_params(method, {"sensor": args.sensor}),
                      **merged_params(conf, args.param)}
            res = make_segmenter(method, **params).segment(cloud)
        pred, what = res.mask, res.method
    g = find_gt(args.file)
    gt = io.read_ground_truth(g, len(cloud), xyz=cloud.xyz, protocol=args.protocol) \
        if g else None
    with user_errors():
        rings = detected_rings(cloud, sensor)
    out = Path(args.out)
    title = f"{Path(args.file).name}: {what}" + (" vs ground truth" if gt is not None else "")
    plot_show(cloud.xyz, pred, gt, rings, out, title=title)
    print(f"wrote {out}")
    if not args.no_3d:
        v = cloud.valid
        three = render_open3d(cloud.xyz[v], prediction_colours(pred, gt)[v],
                              out.with_name(out.stem + "_3d.png"))
        print(f"wrote {three}" if three else "Open3D render unavailable here; "
                                             "the matplotlib views were written")
    return 0
