"""``pcground compare``, ``pcground eval`` and ``pcground show``."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_eval_parsers(sub) -> None:
    s = sub.add_parser("compare", help="run methods over a labelled dataset; tables and PR plot")
    s.add_argument("data", help="a folder of frames with ground truth beside them")
    s.add_argument("--methods", default="all", help="comma-separated methods, or 'all'")
    s.add_argument("--protocol", default="patchworkpp",
                   help="SemanticKITTI protocol: patchworkpp, patchwork or strict")
    s.add_argument("--max-range", type=float, default=None,
                   help="score only points within this range, metres (paper: 60)")
    s.add_argument("--sensor", default=None, help="sensor profile passed to the methods")
    s.add_argument("--ref-recall", type=float, default=0.992)
    s.add_argument("--ref-precision", type=float, default=0.924)
    s.add_argument("--xyz-only", action="store_true", help=".bin files hold float32 x 3")
    s.add_argument("--out", "-o", required=True, help="output folder")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_compare)

    s = sub.add_parser("eval", help="score label files produced elsewhere")
    s.add_argument("pred", help="folder of <stem>.npy predictions (1/0; -1 = no prediction), "
                                "optional <stem>.score.npy")
    s.add_argument("gt", help="folder of ground truth (.label, .ann or .gt.npy)")
    s.add_argument("--clouds", default=None,
                   help="folder of the frames (needed for --max-range and --protocol patchwork)")
    s.add_argument("--protocol", default="patchworkpp")
    s.add_argument("--max-range", type=float, default=None)
    s.add_argument("--xyz-only", action="store_true")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("show", help="picture of a frame coloured by prediction / error")
    s.add_argument("file", help="a point-cloud file")
    s.add_argument("--method", "-m", default=None, help="method (default: best available)")
    s.add_argument("--labels", default=None, help="show these predictions instead (.npy 1/0)")
    s.add_argument("--sensor", default="HDL-64E")
    s.add_argument("--protocol", default="patchworkpp")
    s.add_argument("--xyz-only", action="store_true")
    s.add_argument("--no-3d", action="store_true", help="skip the Open3D render")
    s.add_argument("-o", "--out", required=True, help="PNG to write (the 3-D render goes to "
                                                      "<out>_3d.png)")
    s.set_defaults(func=cmd_show)


def _methods(spec: str) -> list[str]:
    from .methods import list_methods

    if spec == "all":
        return list_methods()
    return [m.strip() for m in spec.split(",") if m.strip()]


def cmd_compare(args: argparse.Namespace) -> int:
    from . import io
    from .cli import CLIError
    from .compare import compare

    try:
        frames = io.find_frames(args.data)
        summaries = compare(frames, _methods(args.methods), Path(args.out),
                            protocol=args.protocol, max_range=args.max_range,
                            xyz_only=args.xyz_only, sensor=args.sensor,
                            ref_recall=args.ref_recall, ref_precision=args.ref_precision,
                            progress=not args.quiet)
    except (ValueError, FileNotFoundError) as err:
        raise CLIError(str(err)) from None
    print((Path(args.out) / "results.md").read_text())
    print(f"wrote {args.out}/results.md, results.csv, per_frame.csv, pr.png, config.json "
          f"({len(summaries)} methods)")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    import numpy as np

    from . import io
    from .cli import CLIError, frame_stem
    from .evaluation import Accumulator, load_gt

    pred_dir, gt_dir = Path(args.pred), Path(args.gt)
    if not pred_dir.is_dir() or not gt_dir.is_dir():
        raise CLIError("pred and gt must be folders")
    gts = {}
    for p in sorted(gt_dir.iterdir()):
        n = p.name
        for suf in (".bin.ann", ".gt.npy", ".label", ".ann"):
            if n.endswith(suf):
                gts[n[: -len(suf)]] = p
                break
    clouds = {}
    if args.clouds:
        clouds = {frame_stem(f): f for f in io.find_frames(args.clouds)}
    acc = Accumulator()
    used = 0
    coverage = []
    for stem, g in gts.items():
        pf = pred_dir / (stem + ".npy")
        if not pf.is_file():
            continue
        pred = np.load(pf, allow_pickle=False)
        xyz = None
        if stem in clouds:
            xyz = io.read_cloud(clouds[stem], xyz_only=args.xyz_only).xyz
        elif args.max_range is not None or args.protocol == "patchwork":
            raise CLIError(f"--max-range / patchwork protocol need the frame of {stem}: --clouds")
        gt = load_gt(g, len(pred), xyz=xyz, protocol=args.protocol)
        valid = pred >= 0
        coverage.append(float(valid[gt >= 0].mean()) if (gt >= 0).any() else 1.0)
        sf = pred_dir / (stem + ".score.npy")
        score = np.load(sf) if sf.is_file() else None
        acc.add(pred > 0, gt, valid=valid, score=score, xyz=xyz, max_range=args.max_range)
        used += 1
    if not used:
        raise CLIError(f"no prediction in {pred_dir} matches a ground-truth file in {gt_dir}")
    mean, pooled = acc.mean(), acc.pooled()
    print(f"{used} frames; predictions cover {np.mean(coverage):.1%} of the scored points")
    print("| average | precision | recall | F1 | IoU | accuracy | AP |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, m in (("per-frame mean", mean), ("pooled", pooled)):
        print(f"| {name} | {m['precision']:.4f} | {m['recall']:.4f} | {m['f1']:.4f} | "
              f"{m['iou']:.4f} | {m['accuracy']:.4f} | {m['ap']:.4f} |")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    import numpy as np

    from . import io
    from .cli import CLIError
    from .evaluation import find_gt, load_gt
    from .methods import make_segmenter
    from .rings import estimate_rings
    from .viz import plot_show, prediction_colours, render_open3d

    try:
        cloud = io.read_cloud(args.file, xyz_only=args.xyz_only)
    except (ValueError, FileNotFoundError) as err:
        raise CLIError(str(err)) from None
    if args.labels:
        pred = np.load(args.labels, allow_pickle=False)
        if pred.shape != (len(cloud),):
            raise CLIError(f"{args.labels}: {pred.shape} labels for {len(cloud)} points")
        pred = pred > 0
        what = Path(args.labels).name
    else:
        try:
            res = make_segmenter(args.method).segment(cloud)
        except ValueError as err:
            raise CLIError(str(err)) from None
        pred, what = res.mask, res.method
    g = find_gt(args.file)
    gt = load_gt(g, len(cloud), xyz=cloud.xyz, protocol=args.protocol) if g else None
    rings = cloud.ring if cloud.ring is not None else estimate_rings(cloud, args.sensor)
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
