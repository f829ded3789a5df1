"""The shipped CNNs on real frames beside Patchwork++: accuracy on held-out frames and speed.

Run: ``python benchmarks/bench_cnn.py [--repeat 10]``.

Accuracy: on the validation frames recorded in each weights file (labelled SemanticKITTI
frames *not used in training*; the script checks that), Patchwork++-paper protocol: per-frame
mean F1 and pooled AP beside Patchwork++'s F1 on the same frames, and the paper's metrics
(AP, precision at recall 0.992, recall at precision 0.924, best F) for all points and within
60 m. Speed: the whole pipeline (ring recovery + encode + network + back-projection), CPU,
batch 1 and batch 4, per 124k-point frame, median over the real KITTI ``.bin`` frames, with
Patchwork++ measured in the same run; plus network-only time in torch and, when installed,
onnxruntime.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import DATA, kitti_frames, machine, median_ms

import pcground
from pcground import io
from pcground.cnn import MODEL_NAMES
from pcground.evaluation import Accumulator, semantickitti_gt


def pw_mask(pts):
    import pypatchworkpp

    p = pypatchworkpp.Parameters()
    p.verbose = False
    pw = pypatchworkpp.patchworkpp(p)
    pw.estimateGround(np.ascontiguousarray(pts, np.float32))
    m = np.zeros(len(pts), bool)
    m[np.asarray(pw.getGroundIndices(), np.int64)] = True
    return m


def speed_row(model: str, clouds, pw: float, repeat: int) -> str:
    """Pipeline ms (batch 1, batch 4) in torch and onnxruntime, and network-only ms."""
    sample = clouds[:: max(1, len(clouds) // 6)]
    row = [model]
    engines = [("torch-fp32", pcground.make_segmenter("cnn", model=model, device="cpu",
                                                        precision="fp32")),
               ("torch-auto", pcground.make_segmenter("cnn", model=model, device="cpu"))]
    try:
        engines.append(("onnxruntime", pcground.make_segmenter(
            "cnn", model=model, device="cpu", backend="onnxruntime", threads=2)))
    except ValueError:
        pass
    for _, seg in engines:
        b1 = float(np.median([median_ms(lambda c=c, seg=seg: seg.segment(c), repeat)
                              for c in sample]))
        quad = clouds[:4]
        b4 = median_ms(lambda seg=seg, quad=quad: seg.segment_batch(quad),
                       max(3, repeat // 2)) / 4
        x = np.zeros((1, 3, seg.n_rings, seg.columns), np.float32)
        net = median_ms(lambda seg=seg, x=x: seg._infer(x), repeat)
        row += [f"{b1:.2f}", f"{b1 / pw:.2f}", f"{b4:.2f}", f"{b4 / pw:.2f}", f"{net:.2f}"]
    if len(engines) == 2:
        row += ["-"] * 5
    return "| " + " | ".join(row) + " |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--models", default=",".join(MODEL_NAMES))
    args = ap.parse_args()
    models = args.models.split(",")
    print(f"machine: {machine()}")
    segs = {m: pcground.make_segmenter("cnn", model=m, device="cpu") for m in models}
    val_names = segs[models[0]].meta["training"]["val_frames"]
    for m, s in segs.items():
        tr = s.meta["training"]
        used = set(tr["pretrain_frames"]) | set(tr["finetune_frames"])
        assert not used & set(tr["val_frames"]), f"{m}: validation frames used in training"
        assert tr["val_frames"] == val_names, "models validated on different frames"
    frames = []
    for name in val_names:
        p = DATA / "semantickitti" / name
        pts = io.read_kitti_bin(p)
        frames.append((name, pts, semantickitti_gt(io.read_label(p.with_suffix(".label"),
                                                                  len(pts)))))
    print(f"\nvalidation frames (not used in training): {', '.join(val_names)}; "
          f"fine-tuned on {', '.join(segs[models[0]].meta['training']['finetune_frames'])}")
    pw_acc = Accumulator()
    for _, pts, gt in frames:
        pw_acc.add(pw_mask(pts), gt)
    pw_f1 = pw_acc.mean()["f1"]
    print("| model | F1 (mean) | per-frame F1 | AP | P@R.992 | R@P.924 | best F | "
          "AP <=60 m | best F <=60 m | F1 >= PW++ |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---|")
    per = [f"{m.f1:.4f}" for m in pw_acc.frames]
    print(f"| Patchwork++ | {pw_f1:.4f} | {' / '.join(per)} | - | - | - | - | - | - | |")
    rows = [(f"{m} ({s.precision})", s) for m, s in segs.items()]
    if any(s.precision != "fp32" for s in segs.values()):
        rows += [(f"{m} (fp32)", pcground.make_segmenter("cnn", model=m, device="cpu",
                                                        precision="fp32")) for m in models]
    for m, s in rows:
        acc, near = Accumulator(), Accumulator()
        for _, pts, gt in frames:
            r = s.segment(pts)
            acc.add(r, gt)
            near.add(r, gt, xyz=pts[:, :3], max_range=60.0)
        mean, pool, pn = acc.mean(), acc.pooled(), near.pooled()
        per = " / ".join(f"{x.f1:.4f}" for x in acc.frames)
        print(f"| {m} | {mean['f1']:.4f} | {per} | {pool['ap']:.4f} | "
              f"{pool['precision_at_recall']:.4f} | {pool['recall_at_precision']:.4f} | "
              f"{pool['best_f']:.4f} | {pn['ap']:.4f} | {pn['best_f']:.4f} | "
              f"{'yes' if mean['f1'] >= pw_f1 else 'no'} |")
    # speed
    paths = kitti_frames()
    clouds = [pcground.as_cloud(io.read_kitti_bin(p)) for p in paths]
    pw = float(np.median([median_ms(lambda c=c: pw_mask(c.to_numpy()), args.repeat)
                          for c in clouds[:: max(1, len(clouds) // 6)]]))
    print(f"\nspeed: {len(clouds)} KITTI frames, CPU (2 threads), Patchwork++ {pw:.2f} ms/frame "
          "in the same run")
    auto = segs[models[0]].precision
    print(f"(torch-auto = precision 'auto', here {auto}; onnxruntime runs fp32)")
    print("| model | torch-fp32: pipeline b1 ms | x PW++ | b4 ms/frame | x PW++ | network ms | "
          f"torch-auto ({auto}): pipeline b1 ms | x PW++ | b4 ms/frame | x PW++ | network ms | "
          "onnxruntime: pipeline b1 ms | x PW++ | b4 ms/frame | x PW++ | network ms |")
    print("|---|" + "---:|" * 15)
    for m in models:
        print(speed_row(m, clouds, pw, args.repeat))
    t = time.strftime("%Y-%m-%d %H:%M")
    print(f"\n(run {t})")


if __name__ == "__main__":
    main()
