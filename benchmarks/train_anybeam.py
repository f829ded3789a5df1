"""Train the any-beam-count CNN (``pcground/cnn/weights/<model>-anybeam.pt``) and measure it by
leave-one-source-out cross-validation over every labelled source: the three SemanticKITTI
sources and the labelled Ouster OS1-64 frame.

Run: ``python benchmarks/train_anybeam.py [--install] [--out results/anybeam]``.

The CNN's main weights take KITTI's 64-ring HDL-64E image. This recipe trains the same
topology (fully convolutional: any rows x columns) on every beam count:

1. **the main recipe's L05+deconv runs** (``bench_cv.run_training``, reused from
   ``results/cv`` where they are there): per KITTI fold the fold model (pre-trained on the
   vote labels of the unlabelled KITTI frames, fine-tuned on the human labels of the fold's
   two training sources); for the os1 fold and the final weights the final model (all three
   KITTI sources; no RELLIS frame);
2. **any-beam pre-training** from each of those (no human label in this stage; the os1 fold
   and the final weights share theirs):
   * the 43 unlabelled KITTI frames with the vote's labels, each also as a 32-ring and a
     16-ring copy (every 2nd / 4th ring kept);
   * real frames of other sensors (``other_sensors/`` and ``recordings/``): nuScenes HDL-32E,
     the two 128-beam PCDs, the RELLIS VLP-32C frame, the HDL-32E / VLP-16 pcaps, the VLP-32C
     bag and the three Ouster pcaps, labelled by the same vote on the cloud the network sees;
   * simulated scans of VLP-16, HDL-32E, VLP-32C, OS1-32, OS1-64, OS0-64, OS2-64 and OS-128
     (exact labels);
3. **per fold** (held out: seq00, ssc, p3d or os1), fine-tuning on the human labels of the
   other sources (the KITTI frames with their 32 / 16-ring copies, the OS1-64 frame) with more
   simulated scans; the refinement height and the decision threshold chosen on those sources'
   items (:data:`CV_HEIGHTS` x :data:`CV_THRESHOLDS`); the held-out source's items scored: its
   frames at their own beam count and, for KITTI, as 32- and 16-ring sensors;
4. **the final weights**: the same fine-tuning on all four sources, the settings chosen on all
   of them; scored on simulated scans of every profile that no training saw (another scene
   and seed); ``--install`` ships them with the CV figures in ``meta["metrics"]["cv"]``.

Every cloud goes through the segmenter's own preparation (:func:`pcground.cnn.segmenter.
network_cloud`: detected rings, optical centre at the origin, levelled and shifted to 1.73 m
when the mounting lies outside the training envelope), with the intensity zeroed. Items are
scored as a user runs the weights: a KITTI frame at its 64 rings through them as the main
weights, every other item through ``anybeam=`` beside the shipped main weights (the route is
checked on every item). The Argoverse frame (two stacked sensors, no ring structure) is left
out: the segmenter sends such clouds to its classical fallback.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _common import DATA, ROOT, cached_labels, cpu_caps, machine

import pcground
from pcground import io
from pcground.evaluation import Accumulator

MODEL = "L05+deconv"
SIM_PROFILES = ("VLP-16", "HDL-32E", "VLP-32C", "OS1-32", "OS1-64", "OS0-64", "OS2-64",
                "OS-128")
TRAIN_H = 1.73
RELLIS_GROUND = (1, 3, 10, 23, 31, 33, 34)
RELLIS = "rellis_os1_000001"

#: The labelled sources of the cross-validation: the three SemanticKITTI sources
#: and the labelled Ouster OS1-64 frame.
CV_SOURCES = ("seq00", "ssc", "p3d", "os1")
#: The settings chosen per fold on its training sources: refinement height (0: off, metres)
#: x decision threshold.
CV_HEIGHTS = (0.0, 0.15, 0.2, 0.3)
CV_THRESHOLDS = (0.5, 0.4, 0.3)
#: Every labelled KITTI frame is also scored as a 32- and a 16-ring sensor (every 2nd / 4th
#: ring), beside its native 64 rings.
RING_COPIES = (1, 2, 4)


#: Train (and run) without intensity: the sensors' intensities are not comparable (KITTI's
#: remission, Velodyne's calibrated reflectivity, Ouster's reflectivity or signal).
IGNORE_INTENSITY = True


def prepared(cloud):
    """(network cloud, full-cloud setup): detection on the whole cloud, as the segmenter."""
    from pcground.autodetect import detect_setup
    from pcground.cnn.segmenter import network_cloud

    c = pcground.as_cloud(cloud)
    setup = detect_setup(c)
    return network_cloud(c, setup, TRAIN_H, ignore_intensity=IGNORE_INTENSITY), setup


def subsampled(frame, k: int, offset: int):
    """A copy keeping every k-th ring (rings renumbered), as a sensor with 64 / k beams."""
    from pcground.cnn.train import Frame

    c = frame.cloud
    keep = (c.ring % k) == offset
    sub = c.subset(keep)
    sub = pcground.as_cloud(sub, ring=(sub.ring // k).astype(np.int32))
    n = (frame.n_rings or 64) // k
    return Frame(f"{frame.name}/every{k}", sub, frame.labels[keep], frame.source, n)


def other_sensor_frames(cache: Path):
    """Real frames of other sensors with the peers' vote labels (cached)."""
    from pcground.autolabel import AutoLabeler
    from pcground.cnn.train import Frame
    from pcground.io.sources import open_source
    from pcground.peers import PUBLISHED

    # the peers as published (no mounting detection): the labels the shipped weights used
    labeller = AutoLabeler(methods=("patchworkpp", "linefit"),
                           params={m: PUBLISHED[m] for m in ("patchworkpp", "linefit")})
    cache.mkdir(parents=True, exist_ok=True)
    items = []
    for f in ("nuscenes_hdl32e.pcd.bin", "os128_000000.pcd", "os128_000002.pcd",
              "rellis_vlp32_000104.bin"):
        items.append((f, io.read_cloud(DATA / "other_sensors" / f)))
    for rel in ("velodyne_hdl32e_rlu_a.pcap", "velodyne_vlp16_rlu.pcap", "nebula_vlp32c",
                "ouster/OS-1-128_v2.3.0_1024x10_lb_n3.pcap",
                "ouster/OS-0-32-U1_v2.2.0_1024x10.pcap", "ouster/OS-1-32-G_v2.1.1_1024x10.pcap"):
        src = open_source(DATA / "recordings" / rel)
        for i, c in src.iter_clouds():
            if c.meta.get("partial"):
                continue
            items.append((f"{Path(rel).name}#{i}", c))
    out = []
    for name, cloud in items:
        net, setup = prepared(cloud)
        stem = name.replace("/", "_").replace("#", "_")
        labels = cached_labels(cache / f"{stem}.npy", lambda c=net: labeller.label(c))
        out.append(Frame(name, net, labels, "heuristic", setup.sensor.n_beams))
    return out


def sim_frames(profiles, seeds, scenes=("urban", "suburban", "hilly", "offroad")):
    from pcground import sim
    from pcground.cnn.train import Frame
    from pcground.sensors import get_sensor

    out = []
    for p in profiles:
        prof = get_sensor(p)
        for k, seed in enumerate(seeds):
            rng = np.random.default_rng(seed)
            mount = sim.Mount(height=float(prof.mount_height * rng.uniform(0.7, 1.3)),
                              roll_deg=float(rng.uniform(-3, 3)),
                              pitch_deg=float(rng.uniform(-3, 3)))
            cloud, ground = sim.scan(sim.make_scene(scenes[k % len(scenes)], seed=seed),
                                     sensor=p, seed=seed, mount=mount)
            net, setup = prepared(cloud)
            out.append(Frame(f"sim-{p}-{scenes[k % len(scenes)]}-{seed}", net,
                             ground.astype(np.int8), "sim", setup.sensor.n_beams))
    return out


def kitti_frames(cv_out: Path, human: bool, sources=None):
    """The KITTI frames (human labels of ``sources``, default all three, or the unlabelled ones
    with the vote's labels), each also as a 32-ring and a 16-ring copy."""
    import bench_cv

    from pcground.cnn.train import Frame

    if human:
        base = bench_cv.human_frames(bench_cv.labelled_frames(),
                                     set(bench_cv.SOURCES if sources is None else sources))
    else:
        base = bench_cv.peer_labels(cv_out)
    out = []
    rng = np.random.default_rng(7)
    for fr in base:
        net, setup = prepared(fr.cloud)
        f64 = Frame(fr.name, net, fr.labels, fr.source, 64)
        out += [f64, subsampled(f64, 2, int(rng.integers(0, 2))),
                subsampled(f64, 4, int(rng.integers(0, 4)))]
    return out


def rellis():
    c = io.read_cloud(DATA / "other_sensors" / "rellis_os1_000001.bin")
    lab = io.read_label(DATA / "other_sensors" / "rellis_os1_000001.label", len(c)) & 0xFFFF
    gt = np.where(lab == 0, -1, np.isin(lab, RELLIS_GROUND).astype(np.int8)).astype(np.int8)
    return c, gt


def rellis_frame():
    """The labelled OS1-64 frame as a training frame (its human labels, void ignored)."""
    from pcground.cnn.train import Frame

    c, gt = rellis()
    net, setup = prepared(c)
    return Frame(RELLIS, net, gt, "human", setup.sensor.n_beams)


def score(factory, frames) -> dict:
    seg = factory()
    acc = Accumulator()
    out = {}
    for name, cloud, gt in frames:
        r = seg.segment(cloud)
        out[name] = {"f1": acc.add(r, gt).f1,
                     "weights": (r.params.get("weights_used") or {}).get("anybeam"),
                     "fallback": (r.params.get("fallback_used") or {}).get("method")}
    return out


def cv_items() -> list[dict]:
    """Every labelled item the cross-validation scores: each SemanticKITTI frame at its 64
    rings and as a 32- and a 16-ring sensor (every 2nd / 4th ring, :data:`RING_COPIES`), and
    the OS1-64 frame; dicts of name, source, rings, cloud, gt (1 / 0 / -1 ignored)."""
    import bench_cv

    from pcground.rings import with_rings

    items = []
    for fr in bench_cv.labelled_frames():
        items.append(dict(name=fr["name"], source=fr["source"], rings=64, cloud=fr["pts"],
                          gt=fr["gt"]))
        c = with_rings(pcground.as_cloud(fr["pts"]), "HDL-64E")
        for k in RING_COPIES[1:]:
            keep = (c.ring % k) == 0
            sub = c.subset(keep)
            sub = pcground.as_cloud(sub, ring=(sub.ring // k).astype(np.int32))
            items.append(dict(name=f"{fr['name']}/every{k}", source=fr["source"], rings=64 // k,
                              cloud=sub, gt=fr["gt"][keep]))
    c, gt = rellis()
    items.append(dict(name=RELLIS, source="os1", rings=64, cloud=c, gt=gt))
    return items


class FoldNet:
    """One fold's any-beam weights as the segmenter runs them: a KITTI frame at its 64 rings
    through them as the main weights, every other item (another beam count, the OS1-64 fan)
    through ``anybeam=`` beside the shipped main weights, as a user runs them; one segmenter
    per route and setting, fp32, the veto and the far gain off."""

    def __init__(self, weights: Path, refine: float = 0.0) -> None:
        from pcground.cnn.weights_io import load_weights, save_weights

        blob = load_weights(weights)
        self.path = weights.with_name("scoring.pt")
        save_weights(self.path, MODEL, blob["state_dict"],
                     {**blob["meta"], "refine_height": refine, "threshold": 0.5,
                      "ignore_intensity": IGNORE_INTENSITY, "any_beams": True})
        self._segs: dict = {}

    @staticmethod
    def main_route(item: dict) -> bool:
        """Whether ``item`` runs through the weights as main weights (a KITTI frame at its 64
        rings) rather than through ``anybeam=``."""
        return item["rings"] == 64 and item["source"] != "os1"

    def segmenter(self, item: dict, height: float, threshold: float):
        main = self.main_route(item)
        key = (main, height, threshold)
        if key not in self._segs:
            kw = dict(precision="fp32", refine_height=height, threshold=threshold, steep_deg=0,
                      far_gain=0)
            self._segs[key] = (pcground.make_segmenter(
                "cnn", model=MODEL, weights=str(self.path), anybeam=None, fallback=None, **kw)
                if main else pcground.make_segmenter("cnn", anybeam=str(self.path), **kw))
        return self._segs[key]

    def f1(self, item: dict, height: float, threshold: float) -> float:
        r = self.segmenter(item, height, threshold).segment(item["cloud"])
        used = (r.params.get("weights_used") or {}).get("anybeam")
        if self.main_route(item) == bool(used):
            raise RuntimeError(f"{item['name']}: the wrong weights ran ({used or 'main'})")
        return Accumulator().add(r, item["gt"]).f1


def _source_mean(f1: dict, items, sources) -> float:
    """The mean over ``sources`` of each source's mean item F1."""
    return float(np.mean([np.mean([f1[it["name"]] for it in items if it["source"] == s])
                          for s in sources]))


def choose_settings(net: FoldNet, items, sources) -> tuple[tuple[float, float], float]:
    """The (refinement height, threshold) with the best :func:`_source_mean` on ``sources``'
    items (ties: the earlier in :data:`CV_HEIGHTS` x :data:`CV_THRESHOLDS`), and its F1."""
    best, best_f = None, -1.0
    fit = [it for it in items if it["source"] in sources]
    for h in CV_HEIGHTS:
        for t in CV_THRESHOLDS:
            f = _source_mean({it["name"]: net.f1(it, h, t) for it in fit}, fit, sources)
            if f > best_f:
                best, best_f = (h, t), f
    return best, best_f


def fixed_scores(items) -> dict:
    """F1 per item of the methods that learn nothing from these frames: polar_grid (what the
    default CNN falls back to on sensors its main weights do not cover) and Patchwork++ (its
    mounting detected per frame, the peers' default)."""
    out = {}
    for label, method in (("polar_grid (the default's fallback)", "polar_grid"),
                          ("Patchwork++ (sensor_height auto)", "patchworkpp")):
        seg = pcground.make_segmenter(method)
        out[label] = {it["name"]: Accumulator().add(seg.segment(it["cloud"]), it["gt"]).f1
                      for it in items}
    return out


def cv_table(per_item: dict, items) -> tuple[str, dict]:
    """Markdown and JSON of the held-out F1: per fold (native rings) and their mean, and the
    KITTI folds' 32- and 16-ring copies."""
    kitti = CV_SOURCES[:3]
    cols = [f"held out {s}" for s in CV_SOURCES] + ["mean of folds"] + [
        f"{64 // k}-ring copies (mean of KITTI folds)" for k in RING_COPIES[1:]]
    lines = ["| method | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    table = {}
    for label, f1 in per_item.items():
        native = {s: float(np.mean([f1[it["name"]] for it in items
                                    if it["source"] == s and (it["rings"] == 64)]))
                  for s in CV_SOURCES}
        copies = {64 // k: _source_mean(f1, [it for it in items if it["rings"] == 64 // k
                                             and it["source"] in kitti], kitti)
                  for k in RING_COPIES[1:]}
        mean = float(np.mean(list(native.values())))
        lines.append(f"| {label} | " + " | ".join(f"{native[s]:.4f}" for s in CV_SOURCES)
                     + f" | {mean:.4f} | " + " | ".join(f"{v:.4f}" for v in copies.values())
                     + " |")
        table[label] = {"folds": native, "mean": mean, "copies": copies, "per_item": f1}
    return "\n".join(lines), table


def sim_tests():
    """Simulated scans of every profile that no training saw (another scene and seed)."""
    from pcground import sim

    tests = []
    for p in SIM_PROFILES:
        cloud, ground = sim.scan(sim.make_scene("urban", seed=9100), sensor=p, seed=9100)
        tests.append((f"sim-{p}", cloud, ground.astype(np.int8)))
    return tests


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "results/anybeam"))
    ap.add_argument("--cv-out", default=str(ROOT / "results/cv"),
                    help="bench_cv.py's folder (its labels and its L05+deconv pre-training)")
    ap.add_argument("--pretrain-steps", type=int, default=800)
    ap.add_argument("--finetune-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--install", action="store_true",
                    help="ship the final weights as pcground/cnn/weights/<model>-anybeam.pt")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    import bench_cv

    from pcground.cnn.train import TrainConfig, train
    from pcground.cnn.weights_io import WEIGHTS_DIR, load_weights, save_weights

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cv_out = Path(args.cv_out)
    print(machine(), cpu_caps(), flush=True)
    t0 = time.time()
    # 1. the main recipe's L05+deconv runs (bench_cv.py): its fold models (fine-tuned without
    # the held-out KITTI source) and its final weights (all three KITTI sources)
    bargs = bench_cv.build_parser().parse_args(["--threads", str(args.threads)]
                                               + (["--quiet"] if args.quiet else []))
    main_root = bench_cv.run_training(MODEL, bench_cv.labelled_frames(), cv_out, bargs)
    start = {held: main_root / f"fold-{held}" / "weights.pt" for held in CV_SOURCES[:3]}
    start["os1"] = start["final"] = main_root / "final" / "weights.pt"  # no RELLIS frame seen
    common = dict(model=MODEL, threads=args.threads, eval_every=100, seed=0)
    notes = {"recipe": "benchmarks/train_anybeam.py", "any_beams": True,
             "ignore_intensity": IGNORE_INTENSITY, "labeller": "patchworkpp AND linefit"}
    pre = []

    def pretrain(init: Path) -> Path:
        """2. The any-beam pre-training from ``init`` (no human label in it): one run per
        starting point, shared by the os1 fold and the final weights."""
        run = out / MODEL / f"pretrain-{init.parent.name}"
        if not (run / "weights.pt").is_file():
            if not pre:
                pre.extend(kitti_frames(cv_out, human=False)
                           + other_sensor_frames(out / "labels")
                           + sim_frames(SIM_PROFILES, range(2000, 2004)))
                print(f"pre-training frames: {len(pre)}, rows "
                      f"{sorted({f.n_rings for f in pre})} ({time.time() - t0:.0f} s)",
                      flush=True)
            t = time.time()
            train(TrainConfig(pretrain_steps=args.pretrain_steps, finetune_steps=0, **common,
                              notes={**notes, "init": str(init)}), run, pretrain=pre,
                  init=init, progress=not args.quiet, resume=True)
            print(f"  {run.name}: any-beam pre-training {time.time() - t:.0f} s", flush=True)
        return run / "weights.pt"

    sim_fine = sim_frames(SIM_PROFILES, range(2100, 2102))
    os1 = rellis_frame()

    def fine_tune(run: Path, sources, init: Path) -> Path:
        if not (run / "weights.pt").is_file():
            init = pretrain(init)
            t = time.time()
            fine = (kitti_frames(cv_out, True, set(sources) & set(CV_SOURCES[:3]))
                    + ([os1] if "os1" in sources else []) + sim_fine)
            train(TrainConfig(pretrain_steps=0, finetune_steps=args.finetune_steps, **common,
                              notes={**notes, "sources": sorted(sources)}),
                  run, finetune=fine, init=init, progress=not args.quiet, resume=True)
            print(f"  {run.name}: fine-tuning on {', '.join(sorted(sources))} "
                  f"{time.time() - t:.0f} s", flush=True)
        return run / "weights.pt"

    # 3. leave one source out: fine-tune on the others, choose the settings on them, score
    # the held-out source
    items = cv_items()
    per_item = {"cnn, any-beam weights (CV)": {}}
    chosen = {}
    for held in CV_SOURCES:
        rest = [s for s in CV_SOURCES if s != held]
        net = FoldNet(fine_tune(out / MODEL / f"fold-{held}", rest, start[held]))
        (h, t), fit = choose_settings(net, items, rest)
        chosen[held] = {"refine_height": h, "threshold": t, "training_f1": fit}
        for it in items:
            if it["source"] == held:
                per_item["cnn, any-beam weights (CV)"][it["name"]] = net.f1(it, h, t)
        print(f"  fold {held}: refine {h} threshold {t} (training F1 {fit:.4f})", flush=True)
    per_item.update(fixed_scores(items))
    text, table = cv_table(per_item, items)
    settings = "; ".join(f"{s}: h {c['refine_height']:g} t {c['threshold']:g}"
                         for s, c in chosen.items())
    print(text + f"\n\nsettings per fold: {settings}")
    # 4. the final weights: every source; the settings chosen on all of them
    final = FoldNet(fine_tune(out / MODEL / "final", CV_SOURCES, start["final"]))
    (h, t), fit = choose_settings(final, items, CV_SOURCES)
    print(f"final: refine {h} threshold {t} (F1 on its own training items {fit:.4f})")
    tests = sim_tests()
    blob = load_weights(final.path)
    scoring = final.path.with_name("scoring-final.pt")
    save_weights(scoring, MODEL, blob["state_dict"], {**blob["meta"], "refine_height": h,
                                                      "threshold": t})
    sim_rows = {"cnn, any-beam weights (final)": score(lambda: pcground.make_segmenter(
        "cnn", anybeam=str(scoring)), tests),
        "cnn default (falls back to polar_grid)": score(lambda: pcground.make_segmenter(
            "cnn", anybeam=None), tests),
        "Patchwork++ (sensor_height auto)": score(lambda: pcground.make_segmenter(
            "patchworkpp"), tests)}
    sim_text = "\n".join(
        ["| method | " + " | ".join(n for n, _, _ in tests) + " |",
         "|---|" + "---:|" * len(tests)]
        + [f"| {m} | " + " | ".join(f"{r[n]['f1']:.4f}" for n, _, _ in tests) + " |"
           for m, r in sim_rows.items()])
    print(sim_text)
    stamp = time.strftime("%Y-%m-%d %H:%M")
    from pcground.io import atomic_write_text

    atomic_write_text(out / "results.md", f"{machine()}; {cpu_caps()}; run {stamp}, "
                      f"{time.time() - t0:.0f} s\n\n## cross-validation\n\n{text}\n\n"
                      f"settings per fold: {settings}\n\n## simulated test scans (final "
                      f"weights)\n\n{sim_text}\n")
    atomic_write_text(out / "results.json", json.dumps(
        {"cv": table, "chosen": chosen, "final": {"refine_height": h, "threshold": t},
         "sim": sim_rows}, indent=1, default=float) + "\n")
    if args.install:
        meta = {**blob["meta"], "refine_height": h, "threshold": t, "ensemble": [],
                "any_beams": True, "ignore_intensity": IGNORE_INTENSITY}
        meta["metrics"] = {**meta.get("metrics", {}),
                           "cv": {"protocol": "leave-one-source-out over seq00 / ssc / p3d / "
                                  "os1 (the labelled RELLIS OS1-64 frame); KITTI frames also "
                                  "as 32- and 16-ring copies",
                                  **{k: {kk: vv for kk, vv in v.items() if kk != "per_item"}
                                     for k, v in table.items()}, "chosen": chosen},
                           "test": {m: {n: v["f1"] for n, v in r.items()}
                                    for m, r in sim_rows.items()}}
        meta["training"] = {**meta["training"], "recipe": "benchmarks/train_anybeam.py "
                            "--install (docs/sensors.md)"}
        dest = WEIGHTS_DIR / f"{MODEL}-anybeam.pt"
        save_weights(dest, MODEL, blob["state_dict"], meta)
        print(f"installed {dest}")
    print(f"({stamp}, {time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
