"""The ``pcground`` command line.

Subcommands (``pcground <command> --help`` for each):

``methods``   list registered methods with their parameters
``segment``   segment a file or a folder of frames, one label file per frame
``label``     heuristic labels (baselines combined, with abstention) for whole datasets
``demo``      simulate a scene, run every method, print a table, write plots
``simulate``  write simulated scans with SemanticKITTI ground truth
``compare``   run methods over a labelled dataset: tables, PR plot, per-frame CSV
``eval``      score label files produced elsewhere
``show``      bird's-eye / range-image / 3-D pictures coloured by prediction and error
``annotate``  the paper's flood annotation tool, served to the browser on 127.0.0.1
``train``     train one of the paper's CNNs (pre-training, fine-tuning, validation)
``export-onnx`` export a CNN to ONNX

Heavy imports happen inside the handlers, so ``pcground --help`` is instant. Every handler
returns an exit code; :func:`main` never calls ``sys.exit`` (``console_main`` does).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from ._version import __version__

log = logging.getLogger("pcground")

#: SemanticKITTI classes written by ``segment --format label``.
LABEL_GROUND, LABEL_NONGROUND, LABEL_INVALID = 49, 99, 0


class CLIError(Exception):
    """A user error reported as ``pcground: error: ...`` with exit code 2."""


def _parse_params(items: list[str] | None) -> dict[str, Any]:
    params: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise CLIError(f"--param expects NAME=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


def frame_stem(path: Path) -> str:
    """File name without its cloud ending (``000001.pcd.bin`` -> ``000001``)."""
    name = path.name
    for suffix in (".pcd.bin", ".bin", ".pcd", ".ply", ".npy"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def write_config(out: Path, payload: dict[str, Any], name: str = "config.json") -> Path:
    """Write the effective configuration of a run next to its outputs (atomically)."""
    from .io import atomic_write_text

    payload = {"pcground_version": __version__,
               "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **payload}
    return atomic_write_text(out / name, json.dumps(payload, indent=2, default=str) + "\n")


def _cmd_methods(args: argparse.Namespace) -> int:
    from . import methods as m

    default = m.default_method()
    for name in m.list_methods():
        cls = m.get_method(name)
        fields = dataclasses.fields(cls.Config)
        desc = ", ".join(f"{f.name}={getattr(cls.Config(), f.name)!r}" for f in fields)
        mark = " (default)" if name == default else ""
        print(f"{name}{mark}: {desc}")
    return 0


def _cmd_segment(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from . import io
    from .methods import make_segmenter

    try:
        frames = io.find_frames(args.input)
    except FileNotFoundError as err:
        raise CLIError(str(err)) from None
    if not frames:
        raise CLIError(f"no point-cloud files in {args.input}")
    try:
        seg = make_segmenter(args.method, **_parse_params(args.param))
    except ValueError as err:
        raise CLIError(str(err)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ins = {f.resolve() for f in frames}
    suffix = {"npy": [".npy"], "label": [".label"], "both": [".npy", ".label"]}[args.format]
    write_config(out, {"command": "segment", "method": seg.name, "params": seg.params,
                       "input": str(args.input), "frames": len(frames), "format": args.format,
                       "xyz_only": args.xyz_only, "scores": args.scores,
                       "label_values": {"npy": "uint8 1 ground, 0 not ground or invalid",
                                        "label": {"ground": LABEL_GROUND,
                                                  "not_ground": LABEL_NONGROUND,
                                                  "invalid": LABEL_INVALID}}})
    done = skipped = 0
    times = []
    for f in tqdm(frames, desc=f"segment[{seg.name}]", unit="frame", disable=args.quiet):
        stem = frame_stem(f)
        targets = [out / (stem + s) for s in suffix]
        if args.scores:
            targets.append(out / (stem + ".score.npy"))
        if any(t.resolve() in ins for t in targets):
            raise CLIError(f"output {targets[0]} would overwrite an input; choose another --out")
        if args.resume and all(t.exists() for t in targets):
            skipped += 1
            continue
        cloud = io.read_cloud(f, xyz_only=args.xyz_only)
        res = seg.segment(cloud)
        times.append(res.timings["total"])
        if ".npy" in suffix:
            with io.atomic_open(out / (stem + ".npy"), protect=(f,)) as fh:
                np.save(fh, res.mask.astype(np.uint8), allow_pickle=False)
        if ".label" in suffix:
            lab = np.where(res.mask, LABEL_GROUND, LABEL_NONGROUND).astype(np.uint32)
            lab[~res.valid] = LABEL_INVALID
            io.write_label(out / (stem + ".label"), lab, protect=(f,))
        if args.scores:
            with io.atomic_open(out / (stem + ".score.npy"), protect=(f,)) as fh:
                np.save(fh, res.score, allow_pickle=False)
        done += 1
    med = float(np.median(times)) if times else float("nan")
    print(f"segmented {done} frame(s) with {seg.name} into {out} "
          f"(skipped {skipped} finished; median {med:.1f} ms/frame)")
    return 0


def _cmd_label(args: argparse.Namespace) -> int:
    from . import io
    from .autolabel import DEFAULT_METHODS, AutoLabelConfig, label_dataset

    try:
        frames = io.find_frames(args.data)
    except FileNotFoundError as err:
        raise CLIError(str(err)) from None
    if args.shard:
        try:
            i, n = (int(v) for v in args.shard.split("/"))
        except ValueError:
            raise CLIError(f"--shard expects I/N, got {args.shard!r}") from None
        if not 0 <= i < n:
            raise CLIError(f"--shard {args.shard}: need 0 <= I < N")
        frames = frames[i::n]
    if not frames:
        raise CLIError(f"no point-cloud files to label in {args.data}")
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods else \
        DEFAULT_METHODS
    try:
        cfg = AutoLabelConfig(methods=methods, ground_min=args.ground_min,
                              nonground_max=args.nonground_max, max_range=args.max_range,
                              sensor=args.sensor, sensor_height=args.sensor_height)
        from .autolabel import AutoLabeler

        AutoLabeler(cfg)  # validates methods and parameters before any work
    except ValueError as err:
        raise CLIError(str(err)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out, {"command": "label", "input": str(args.data), "frames": len(frames),
                       "shard": args.shard, "xyz_only": args.xyz_only,
                       "autolabel": cfg.to_dict(),
                       "label_values": "int8 .npy: 1 ground, 0 not ground, -1 abstain"},
                 name="label_config.json")
    st = label_dataset(frames, out, cfg, workers=max(1, args.workers), resume=args.resume,
                       xyz_only=args.xyz_only, progress=not args.quiet)
    pts = max(1, st["points"])
    print(f"labelled {st['done']} frame(s) into {out} (skipped {st['skipped']} finished): "
          f"{st['ground'] / pts:.1%} ground, {st['abstain'] / pts:.1%} abstained")
    return 0


def _cmd_annotate(args: argparse.Namespace) -> int:
    from .annotate_server import AnnotationSession, make_server

    try:
        session = AnnotationSession(args.file, args.out, labels=args.labels, sensor=args.sensor,
                                    xyz_only=args.xyz_only, t1=args.t1, t2=args.t2,
                                    max_gap=args.max_gap)
    except (ValueError, FileNotFoundError) as err:
        raise CLIError(str(err)) from None
    server = make_server(session, args.port)
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    print(f"annotating {args.file} ({len(session.cloud)} points): open {url} "
          f"(labels are saved to {args.out}); Ctrl-C to stop", flush=True)
    if args.open:
        import webbrowser

        webbrowser.open(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``pcground`` command."""
    p = argparse.ArgumentParser(prog="pcground", description=__doc__.split("\n")[0])
    p.add_argument("--version", action="version", version=f"pcground {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("methods", help="list registered methods and their parameters")
    s.set_defaults(func=_cmd_methods)

    s = sub.add_parser("segment", help="segment a file or a folder of frames")
    s.add_argument("input", help="a point-cloud file or a folder of them")
    s.add_argument("--method", "-m", default=None, help="method name (default: best available)")
    s.add_argument("--param", "-p", action="append", metavar="NAME=VALUE",
                   help="method parameter (JSON value), repeatable")
    s.add_argument("--out", "-o", required=True, help="output folder")
    s.add_argument("--format", choices=("npy", "label", "both"), default="npy",
                   help="npy: uint8 0/1 per point; label: SemanticKITTI uint32 "
                        f"({LABEL_GROUND} ground, {LABEL_NONGROUND} not ground, "
                        f"{LABEL_INVALID} invalid)")
    s.add_argument("--scores", action="store_true", help="also write float32 <stem>.score.npy")
    s.add_argument("--xyz-only", action="store_true", help=".bin files hold float32 x 3")
    s.add_argument("--resume", action="store_true", help="skip frames whose outputs exist")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_segment)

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
    s.set_defaults(func=_cmd_label)

    s = sub.add_parser("annotate", help="semi-automatic ground annotation in the browser")
    s.add_argument("file", help="the point-cloud file to annotate")
    s.add_argument("--labels", default=None, help="start from these labels (int8 .npy, e.g. "
                                                  "from 'pcground label')")
    s.add_argument("--out", "-o", required=True, help="labels file to save (int8 .npy)")
    s.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (0: any free)")
    s.add_argument("--sensor", default="HDL-64E", help="profile for ring recovery")
    s.add_argument("--t1", type=float, default=0.03, help="height step to the previous point, m")
    s.add_argument("--t2", type=float, default=0.07, help="height difference to the seed, m")
    s.add_argument("--max-gap", type=float, default=1.0, help="3-D gap along the ring, m")
    s.add_argument("--xyz-only", action="store_true")
    s.add_argument("--open", action="store_true", help="open the page in the default browser")
    s.set_defaults(func=_cmd_annotate)

    from .cli_cnn import add_cnn_parsers
    from .cli_demo import add_demo_parser
    from .cli_eval import add_eval_parsers

    add_demo_parser(sub)
    add_eval_parsers(sub)
    add_cnn_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line with ``argv``; return the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return int(exc.code or 0)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except CLIError as err:
        print(f"pcground: error: {err}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError) as err:
        print(f"pcground: error: {err}", file=sys.stderr)
        return 1


def console_main() -> None:  # pragma: no cover - thin shell wrapper
    """Entry point of the ``pcground`` console script."""
    sys.exit(main())
