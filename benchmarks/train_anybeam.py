"""Train the any-beam-count CNN (``pcground/cnn/weights/<model>-anybeam.pt``) and score it on
the labelled Ouster OS1-64 frame and on simulated scans of every profile.

Run: ``python benchmarks/train_anybeam.py [--install] [--out results/anybeam]``.

The CNN's main weights take KITTI's 64-ring HDL-64E image. This recipe trains the same
topology (fully convolutional: any rows x columns) on every beam count, starting from the
shipped main weights (the project's own training):

* **real HDL-64E frames**: the 43 unlabelled KITTI frames with the Patchwork++ AND LineFit
  vote labels of ``bench_cv.py`` (cached there), each also as a 32-ring and a 16-ring copy
  (every 2nd / 4th ring kept);
* **real frames of other sensors** (``other_sensors/`` and ``recordings/``): nuScenes HDL-32E,
  the two 128-beam PCDs, the RELLIS VLP-32C frame, the HDL-32E / VLP-16 pcaps, the VLP-32C
  bag and the three Ouster pcaps, labelled by the same vote on the cloud the network sees;
* **simulated scans** of VLP-16, HDL-32E, VLP-32C, OS1-32, OS1-64, OS0-64, OS2-64 and OS-128
  (exact labels);
* fine-tuning on the human labels of the six SemanticKITTI frames (and their 32 / 16-ring
  copies) with the simulated scans.

Every cloud goes through the segmenter's own preparation (:func:`pcground.cnn.segmenter.
network_cloud`: detected rings, optical centre at the origin, levelled and shifted to 1.73 m
when the mounting lies outside the training envelope). Nothing is chosen on the test frames:
the labelled RELLIS OS1-64 frame (``other_sensors/rellis_os1_000001``) is never trained on,
the threshold (0.5) and refinement height (the main weights') are fixed a priori, and the
simulated test scans use other seeds and scenes than the training ones. The Argoverse frame
(two stacked sensors, no ring structure) is left out: the segmenter sends such clouds to its
classical fallback.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _common import DATA, cached_labels, cpu_caps, machine

import pcground
from pcground import io
from pcground.evaluation import Accumulator

MODEL = "L05+deconv"
SIM_PROFILES = ("VLP-16", "HDL-32E", "VLP-32C", "OS1-32", "OS1-64", "OS0-64", "OS2-64",
                "OS-128")
TRAIN_H = 1.73
RELLIS_GROUND = (1, 3, 10, 23, 31, 33, 34)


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


def kitti_frames(cv_out: Path, human: bool):
    import bench_cv

    from pcground.cnn.train import Frame

    if human:
        base = bench_cv.human_frames(bench_cv.labelled_frames(), set(bench_cv.SOURCES))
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/anybeam")
    ap.add_argument("--cv-out", default="results/cv", help="bench_cv.py's folder (its labels)")
    ap.add_argument("--pretrain-steps", type=int, default=800)
    ap.add_argument("--finetune-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--install", action="store_true",
                    help="ship the weights as pcground/cnn/weights/<model>-anybeam.pt")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    from pcground.cnn.train import TrainConfig, train
    from pcground.cnn.weights_io import WEIGHTS_DIR, load_weights, save_weights, shipped_weights

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(machine(), cpu_caps(), flush=True)
    run = out / MODEL
    t0 = time.time()
    if not (run / "weights.pt").is_file():
        pre = (kitti_frames(Path(args.cv_out), human=False)
               + other_sensor_frames(out / "labels")
               + sim_frames(SIM_PROFILES, range(2000, 2004)))
        fine = kitti_frames(Path(args.cv_out), human=True) + sim_frames(SIM_PROFILES,
                                                                          range(2100, 2102))
        rows = sorted({f.n_rings for f in pre + fine})
        print(f"frames: {len(pre)} pre-training, {len(fine)} fine-tuning; rows {rows} "
              f"({time.time() - t0:.0f} s)", flush=True)
        cfg = TrainConfig(model=MODEL, pretrain_steps=args.pretrain_steps,
                          finetune_steps=args.finetune_steps, threads=args.threads,
                          eval_every=100, seed=0,
                          notes={"recipe": "benchmarks/train_anybeam.py", "any_beams": True,
                                 "ignore_intensity": IGNORE_INTENSITY,
                                 "labeller": "patchworkpp AND linefit"})
        train(cfg, run, pretrain=pre, finetune=fine, init=shipped_weights(MODEL),
              progress=not args.quiet, resume=True)
        print(f"training {time.time() - t0:.0f} s", flush=True)
    weights = run / "weights.pt"
    main_meta = load_weights(shipped_weights(MODEL))["meta"]
    refine = main_meta.get("refine_height")
    # test: the labelled OS1-64 frame and simulated scans the training never saw
    rc, rgt = rellis()
    tests = [("rellis_os1_000001", rc, rgt)]
    from pcground import sim

    for p in SIM_PROFILES:
        cloud, ground = sim.scan(sim.make_scene("urban", seed=9100), sensor=p, seed=9100)
        tests.append((f"sim-{p}", cloud, ground.astype(np.int8)))
    rows = {}
    blob = load_weights(weights)  # the run's weights with the shipped settings, for scoring
    tmp = out / "scoring.pt"
    save_weights(tmp, MODEL, blob["state_dict"], {**blob["meta"], "refine_height": refine,
                                                  "ignore_intensity": IGNORE_INTENSITY,
                                                  "any_beams": True})
    rows["cnn (any-beam weights)"] = score(lambda: pcground.make_segmenter(
        "cnn", anybeam=str(tmp)), tests)
    rows["cnn (main weights, fallback)"] = score(lambda: pcground.make_segmenter(
        "cnn", anybeam=None), tests)
    rows["polar_grid"] = score(lambda: pcground.make_segmenter("polar_grid"), tests)
    rows["Patchwork++ (detected height)"] = {}
    from pcground.autodetect import detect_setup

    for name, cloud, gt in tests:
        h = detect_setup(cloud).height
        r = pcground.make_segmenter("patchworkpp", sensor_height=float(h)).segment(cloud)
        rows["Patchwork++ (detected height)"][name] = {"f1": Accumulator().add(r, gt).f1}
    lines = ["| method | " + " | ".join(n for n, _, _ in tests) + " |",
             "|---|" + "---:|" * len(tests)]
    for m, res in rows.items():
        lines.append(f"| {m} | " + " | ".join(f"{res[n]['f1']:.4f}" for n, _, _ in tests)
                     + " |")
    table = "\n".join(lines)
    print(table)
    (out / "results.md").write_text(machine() + "\n\n" + table + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    if args.install:
        blob = load_weights(weights)
        meta = {**blob["meta"], "refine_height": refine, "threshold": 0.5, "ensemble": [],
                "any_beams": True, "ignore_intensity": IGNORE_INTENSITY}
        meta["metrics"] = {**meta.get("metrics", {}),
                           "test": {m: {n: v["f1"] for n, v in r.items()}
                                    for m, r in rows.items()}}
        meta["training"] = {**meta["training"], "recipe": "benchmarks/train_anybeam.py "
                            "--install (docs/sensors.md)"}
        dest = WEIGHTS_DIR / f"{MODEL}-anybeam.pt"
        save_weights(dest, MODEL, blob["state_dict"], meta)
        print(f"installed {dest}")


if __name__ == "__main__":
    main()
