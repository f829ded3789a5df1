"""``pcground train``, ``pcground export-onnx`` and ``pcground calibrate-int8``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import CLIError, user_errors


def add_parsers(sub) -> None:
    from ..cnn import MODEL_NAMES
    from ..cnn.inference import FILLS

    s = sub.add_parser("train", help="train one of the paper's CNNs (pre-train, fine-tune)")
    s.add_argument("--model", required=True, choices=MODEL_NAMES)
    s.add_argument("--pretrain", nargs="*", default=[],
                   help="'pcground label' output folders (heuristic labels) and/or labelled "
                        "frames or folders")
    s.add_argument("--sim", type=int, default=0, help="add N simulated scans to pre-training")
    s.add_argument("--finetune", nargs="*", default=[],
                   help="frames or folders with human ground truth beside them")
    s.add_argument("--val", nargs="*", default=[], help="held-out labelled frames or folders")
    s.add_argument("--out", "-o", required=True, help="output folder")
    s.add_argument("--schedule", choices=("paper", "fast"), default="fast")
    s.add_argument("--pretrain-steps", type=int, default=600)
    s.add_argument("--finetune-steps", type=int, default=300)
    s.add_argument("--batch", type=int, default=4)
    s.add_argument("--lr", type=float, default=None)
    s.add_argument("--eval-every", type=int, default=100)
    s.add_argument("--columns", type=int, default=360)
    s.add_argument("--sensor", default="HDL-64E")
    s.add_argument("--protocol", default="patchworkpp", help="SemanticKITTI ground truth protocol")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-augment", action="store_true")
    s.add_argument("--beam-subsample", type=int, default=1)
    s.add_argument("--fill", choices=FILLS, default="ring",
                   help="empty bins of the range images: filled along the ring (default) or "
                        "per column across rings (the authors' convention); recorded in the "
                        "weights")
    s.add_argument("--extra-channels", default="", metavar="NAMES",
                   help="input channels after the paper's three, comma-separated: valid "
                        "(measured bins), z_range (height span of a bin's points), log_count "
                        "(points per bin); recorded in the weights")
    s.add_argument("--threads", type=int, default=None)
    s.add_argument("--device", default="auto", help="auto, cpu or cuda")
    s.add_argument("--resume", action="store_true", help="continue from out/checkpoint.pt")
    s.add_argument("--quiet", "-q", action="store_true")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("export-onnx", help="export a CNN to ONNX (and check it with onnxruntime)")
    s.add_argument("--model", default="L05+deconv", choices=MODEL_NAMES)
    s.add_argument("--weights", default=None, help="weights file (default: shipped)")
    s.add_argument("--out", "-o", required=True, help="ONNX file to write")
    s.add_argument("--batch", type=int, default=1, help="batch size of the example input "
                                                         "(the exported batch axis is dynamic)")
    s.add_argument("--form", choices=("inference", "module"), default="inference",
                   help="inference: the nets' inference form, output log_odds (B, R, C) "
                        "(default, faster); module: the module as it is, output logits "
                        "(B, 2, R, C)")
    s.set_defaults(func=cmd_export_onnx)

    s = sub.add_parser("calibrate-int8",
                       help="calibrate a CNN's int8 form on scans (writes <stem>.int8.json)")
    s.add_argument("--weights", required=True, help="a pcground .pt weights file")
    s.add_argument("--frames", nargs="+", required=True,
                   help="scans or folders of scans of the sensor the weights take (not the "
                        "labelled frames that will test the weights)")
    s.add_argument("--quiet", "-q", action="store_true")
    s.set_defaults(func=cmd_calibrate_int8)


def cmd_train(args: argparse.Namespace) -> int:
    from ..cnn.train import TrainConfig, load_frames, simulated_frames, train

    with user_errors():
        cfg = TrainConfig(model=args.model, columns=args.columns, sensor=args.sensor,
                          schedule=args.schedule, pretrain_steps=args.pretrain_steps,
                          finetune_steps=args.finetune_steps, batch=args.batch, lr=args.lr,
                          eval_every=args.eval_every, seed=args.seed,
                          augment=not args.no_augment, beam_subsample=args.beam_subsample,
                          fill=args.fill,
                          extra_channels=tuple(e for e in args.extra_channels.split(",") if e),
                          threads=args.threads,
                          notes={"pretrain": args.pretrain, "sim": args.sim,
                                 "finetune": args.finetune, "val": args.val,
                                 "protocol": args.protocol})
        kw = {"sensor": args.sensor, "protocol": args.protocol}
        pre = load_frames(args.pretrain, **kw) + simulated_frames(args.sim, sensor=args.sensor)
        fine = load_frames(args.finetune, **kw)
        val = load_frames(args.val, **kw)
        names = {f.name for f in fine} | {f.name for f in pre}
        leak = sorted(names & {f.name for f in val})
        if leak:
            raise CLIError(f"validation frames also used for training: {', '.join(leak)}")
        print(f"{args.model}: {len(pre)} pre-training, {len(fine)} fine-tuning, {len(val)} "
              f"validation frames")
        final = train(cfg, Path(args.out), pretrain=pre, finetune=fine, val=val,
                      resume=args.resume, progress=not args.quiet, device=args.device)
    if final:
        m, p = final["mean"], final["pooled"]
        print(f"validation: F1 {m['f1']:.4f} (per-frame mean), AP {p['ap']:.4f}, "
              f"precision {m['precision']:.4f}, recall {m['recall']:.4f}")
    print(f"wrote {args.out}/weights.pt, history.csv, curve.png, metrics.json, "
          "train_config.json")
    return 0


def cmd_export_onnx(args: argparse.Namespace) -> int:
    import io as _io

    import numpy as np
    import torch

    from ..cnn.inference import ONNX_INPUT, export_onnx
    from ..cnn.segmenter import CNNSegmenter
    from ..io import atomic_open

    with user_errors():
        seg = CNNSegmenter(model=args.model, weights=args.weights, device="cpu", backend="torch",
                           precision="fp32")
    out = Path(args.out)
    protect = (seg.weights_path,)
    with user_errors(), atomic_open(out, protect=protect) as fh:
        buf = _io.BytesIO()
        export_onnx(seg.net, buf, in_channels=int(seg.meta["in_channels"]),
                    n_rings=seg.n_rings, columns=seg.columns, batch=args.batch,
                    model=args.model, meta=seg.meta, form=args.form)
        fh.write(buf.getvalue())
    msg = f"wrote {out}"
    try:
        import onnxruntime as ort
    except ImportError:
        print(msg + " (onnxruntime not installed: not checked)")
        return 0
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    shape = (args.batch, int(seg.meta["in_channels"]), seg.n_rings, seg.columns)
    xin = rng.normal(size=shape).astype(np.float32)
    with torch.inference_mode():
        ref = seg.net(torch.from_numpy(xin)).numpy()
    if args.form == "inference":
        ref = ref[:, 0] - ref[:, 1]   # the log-odds
    got = sess.run(None, {ONNX_INPUT: xin})[0]
    err = float(np.abs(ref - got).max())
    print(msg + f" (onnxruntime max abs difference to torch: {err:.2e})")
    return 0


def cmd_calibrate_int8(args: argparse.Namespace) -> int:
    import json

    from ..cnn.segmenter import calibrate_weights
    from ..io import find_frames, read_cloud

    with user_errors():
        paths = [p for item in args.frames for p in find_frames(item)]
        if not paths:
            raise CLIError("no scans under " + ", ".join(args.frames))
        frames = ((str(p), read_cloud(p)) for p in paths)   # read one at a time
        out = calibrate_weights(args.weights, frames, progress=not args.quiet,
                                total=len(paths))
    cal = json.loads(out.read_text())
    print(f"wrote {out}: {cal['images']} scans, mean |p(int8) - p(fp32)| "
          f"{cal['agreement']:.2e} on them")
    return 0
