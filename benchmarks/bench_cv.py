"""Leave-one-source-out cross-validation over the labelled HDL-64E frames in ../shared/data.

Run: ``python benchmarks/bench_cv.py [--train] [--models L05+deconv,...] [--out results/cv]``.

The labelled frames come from three sources (seq00: SemanticKITTI sequence 00 frames 0-2; ssc
and p3d: two other sources, DESIGN.md §9). Each fold holds one source out; the figure of a
fold is the mean per-frame F1 over the held-out source's frames (Patchwork++-paper protocol:
vegetation ignored), and the table reports every fold and their mean, the pooled AP and the
pooled recall of ground points beyond 20 m.

* **Methods that learn nothing from these frames** are scored on every fold as they are, and
  the table says which frames chose their settings: Patchwork++ and LineFit (their published
  defaults: no frame here), the classical baselines (defaults chosen on all six frames in round
  one: their folds are not held out), the authors' Caffe networks (trained by them on KITTI;
  they may have seen these sequences), and the shipped CNN weights (fine-tuned on seq00 frames
  0-2, validated on ssc / p3d, with labeller settings chosen on all six).
* ``--train`` runs the project's training recipe per fold, every choice made without the
  held-out source (most are made a priori and are the same in every fold):

  1. heuristic labels for the unlabelled real KITTI frames from an abstaining vote of the two
     peers at their published defaults (ground where Patchwork++ and LineFit both say ground,
     not ground where both say not ground, else no label): no labelled frame chose it. The
     three unlabelled seq00 frames (3-5, next to the labelled 0-2) are left out;
  2. one pre-training per topology on those labels plus simulated scans (shared by the folds:
     it uses no labelled frame);
  3. per fold, fine-tuning on the human labels of the two training sources, a fixed number of
     steps (:data:`FINETUNE_STEPS`, 150: chosen by ``cv_nested_steps.py``), threshold 0.5,
     the last step's weights (the held-out frames are only recorded);
  4. per fold, the refinement height and the decision threshold with the best mean F1 on the
     training sources; the "averaged with" rows average L05+deconv's ground probability with
     L03+deconv-inc's (``ensemble``; scored, not shipped: the default is one net,
     :data:`DEFAULT_MODEL`);
     the "+ steep veto" rows choose the vertical-surface veto (``CNNConfig.steep_deg``, off
     or one of :data:`STEEP_GRID`) with them (``--no-steep`` skips those rows), and the
     "+ far gain" rows the far-range calibration as well (``CNNConfig.far_gain``, off or one
     of :data:`FAR_GRID`, a larger gain winning among the settings within :data:`FAR_TIE`
     of the best fit; ``--no-far`` skips them). The grid's segmenters share the fold's
     loaded networks and their outputs (:func:`sweeping`);
  5. the final weights: the same fine-tuning on all three sources, the settings chosen the
     same way on all six frames. Their expected accuracy on unseen sources is the CV mean.
     ``--install`` gives a model the far-range calibration only where its "+ far gain" CV row
     comes within :data:`FAR_TIE` of the mean of the row without it (:func:`install_row`);
  6. the default (:data:`DEFAULT_MODEL`) once more in int8 (``pcground.cnn.quant``): every
     fold model calibrated on the unlabelled frames with intensity, the settings chosen per
     fold again (``--no-int8`` skips it); ``--install`` writes the shipped weights'
     calibrations too.

  Variants (rows tagged in brackets, models in ``models-<variant>``): ``--range-weight W``
  (range-aware loss), ``--labeller patchworkpp`` (pre-training labels from Patchwork++ alone;
  ``vote-steep``: the vote with its ground in steep bins relabelled not ground; ``vote3``:
  Patchwork (v1) voting too),
  ``--columns C`` (range images of C columns instead of 360), ``--fill column`` (empty bins
  filled per column across rings, the authors' convention), ``--self-train teacher`` /
  ``teacher+peers`` (more steps per fold on the unlabelled frames labelled by the fold's
  default pair, plus the peers' vote where the pair does not object), ``--balance-sources``
  (fine-tuning with every labelled source equally likely: :func:`balanced`),
  ``--boundary-weight B`` (fine-tuning with the boundary-aware loss,
  ``TrainConfig.boundary_weight``), ``--no-intensity`` (every phase and the segmenter without
  the intensity channel, ``TrainConfig.ignore_intensity``).
  Other ``--pretrain-steps`` / ``--finetune-steps`` / ``--sim`` values than the recipe's
  (800 / 150 / 24) are variants too (e.g. ``models-pt1600``): the cache never hands out runs
  trained with other settings. A variant that differs only in ``--finetune-steps``,
  ``--average-last``, ``--balance-sources`` or ``--boundary-weight`` (e.g. ``models-ft300``)
  fine-tunes from the pre-training of the variant without it.
  ``--compare-weights MODEL=PATH`` scores other weights files as fixed methods.

  Runs are cached under ``--out`` (a finished run is not repeated: the job resumes). The
  table goes to ``--out``'s ``cv.md`` / ``cv.json`` (a variant's to ``cv-<variant>.*``, a run
  with rows left out to ``cv-partial.*``: :func:`table_paths`).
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
from pcground.cnn.inference import FILLS
from pcground.cnn.segmenter import CNNConfig
from pcground.evaluation import Accumulator, semantickitti_gt
from pcground.geometry import horizontal_range
from pcground.io._atomic import atomic_write_text
from pcground.peers import PUBLISHED

SOURCES = ("seq00", "ssc", "p3d")
BASELINES = ("height", "polar_grid", "ring_breakpoint", "range_diff", "mrf")
AUTHORS = (("L05+deconv", "L05-deconv_run03-fake-pretrained"),
           ("L05+deconv", "L05-deconv_run01-true-ann-only"),
           ("L04-conv-dec", "L04-conv-inc_run03-fake-pretrained"),
           ("L03+deconv-inc", "L03-deconv-inc_run03-fake-pretrained"))
CHOSE = {"peer": "published defaults (no frame here)",
         "peer-auto": "published defaults; mounting detected per frame (pcground.autodetect, "
                      "developed on all shared frames)",
         "baseline": "defaults chosen on all six frames (round one): not held out",
         "authors": "the authors' training (KITTI; may include these sequences)",
         "shipped": "fine-tuned on seq00 0-2; labeller / settings chosen on all six",
         "earlier": "round one's recipe: fine-tuned on seq00 0-2; labeller / settings chosen "
                    "on all six",
         "cv": "CV recipe: nothing chosen on the held-out source"}


def source_of(name: str) -> str:
    """The source of a labelled frame from its file name (``seq00_000000.bin`` -> ``seq00``)."""
    return Path(name).name.split("_")[0]


def labelled_frames():
    out = []
    for p in sorted((DATA / "semantickitti").glob("*.bin")):
        pts = io.read_kitti_bin(p)
        gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(pts)))
        out.append({"name": p.name, "source": source_of(p.name), "pts": pts, "gt": gt,
                    "path": p})
    if not out:
        raise SystemExit(f"no labelled frames under {DATA}/semantickitti")
    return out


def _far_counts(mask, fr) -> tuple[int, int]:
    """(ground points beyond 20 m labelled ground, ground points beyond 20 m) of one frame."""
    far = (fr["gt"] == 1) & (horizontal_range(fr["pts"][:, :3]) > 20.0)
    return int(np.count_nonzero(mask[far])), int(np.count_nonzero(far))


def score_method(seg_factory, frames) -> dict:
    """Per-fold metrics of a fixed method: F1 per held-out source, pooled AP, recall > 20 m."""
    seg = seg_factory()
    per_frame, acc = {}, Accumulator()
    far = np.zeros(2, np.int64)
    for fr in frames:
        r = seg.segment(fr["pts"])
        per_frame[fr["name"]] = acc.add(r, fr["gt"]).f1
        far += _far_counts(r.mask, fr)
    return {"per_frame": per_frame, "ap": acc.pooled().get("ap", float("nan")),
            "far_recall": far[0] / max(far[1], 1)}


def fold_scores(per_frame: dict, frames) -> dict:
    return {s: float(np.mean([per_frame[f["name"]] for f in frames if f["source"] == s]))
            for s in SOURCES}


# --- the training recipe ----------------------------------------------------------------------

#: name -> (methods, whether they run at their published settings). ``vote`` and
#: ``patchworkpp``: the peers as published (the labels the recorded runs used);
#: ``vote-auto``: the same vote with the peers' default, the mounting detected per frame;
#: ``vote3``: Patchwork++, LineFit and Patchwork (v1) as published, all three agreeing.
LABELLERS = {"vote": (("patchworkpp", "linefit"), True),
             "patchworkpp": (("patchworkpp",), True),
             "vote-auto": (("patchworkpp", "linefit"), False),
             "vote-steep": (("patchworkpp", "linefit"), True),
             "vote3": (("patchworkpp", "linefit", "patchwork"), True)}
#: ``--labeller vote-steep``: the vote's labels, with its ground points in the range-image bins
#: of the vertical-surface veto (this angle and step; the shipped default's, chosen on all six
#: labelled frames) relabelled not ground.
LABEL_STEEP = (30.0, 0.04)


#: The recipe's pre-training and fine-tuning steps and its simulated scans (other values are a
#: variant, with its own runs). 150 fine-tuning steps: the length that the nested selection of
#: ``cv_nested_steps.py`` (inner folds over each fold's two training sources, candidates 150 and
#: 300) chose in every fold, for L05+deconv alone and for its pair with L03+deconv-inc
#: (docs/cnn.md); the recipe's length before that was 300.
PRETRAIN_STEPS, FINETUNE_STEPS, SIM_SCANS = 800, 150, 24

#: The shipped default, ``CNNConfig.model`` (L04-conv-dec, alone), chosen by
#: ``cv_nested_steps.py``'s rule (the fastest configuration within 0.002 of the best held-out
#: mean F1) over L03+deconv-inc, L04-conv-dec, L05+deconv and L05+deconv's pair with
#: L03+deconv-inc at the recipe's length. The pair is scored as a row ("averaged with"), not
#: shipped (docs/cnn.md).
DEFAULT_MODEL = CNNConfig.model

#: The nets a run scores by default (``--models``); a run with fewer writes a partial table.
RECIPE_MODELS = ("L05+deconv", "L04-conv-dec", "L03+deconv-inc")


def _variant(args) -> str:
    """Folder suffix and row tag of a recipe variant ('' for the default recipe)."""
    parts = []
    if args.range_weight:
        parts.append(f"rw{args.range_weight:g}")
    if args.labeller != "vote":
        parts.append(f"lab-{args.labeller}")
    if args.columns != 360:
        parts.append(f"c{args.columns}")
    if getattr(args, "fill", "ring") != "ring":
        parts.append(f"fill-{args.fill}")
    if getattr(args, "extra_channels", ""):
        parts.append("x-" + "+".join(_extra(args)))
    if getattr(args, "no_intensity", False):
        parts.append("noint")
    if args.self_train != "none":
        parts.append(f"st-{args.self_train}")
    if getattr(args, "seed", 0):
        parts.append(f"seed{args.seed}")
    if getattr(args, "average_last", 0.0):
        parts.append(f"avg{args.average_last:g}")
    if getattr(args, "balance_sources", False):
        parts.append("bal")
    if getattr(args, "boundary_weight", 0.0):
        parts.append(f"bw{args.boundary_weight:g}")
    # the cache holds finished runs: other step counts or simulated scans are other runs
    for flag, default, tag in (("pretrain_steps", PRETRAIN_STEPS, "pt"),
                               ("finetune_steps", FINETUNE_STEPS, "ft"), ("sim", SIM_SCANS, "sim")):
        if getattr(args, flag) != default:
            parts.append(f"{tag}{getattr(args, flag)}")
    return "-".join(parts)


def _models_dir(out: Path, args) -> Path:
    """Where the recipe (or its variant) keeps its runs."""
    v = _variant(args)
    return out / ("models" + (f"-{v}" if v else ""))


#: The settings that act on the fine-tuning only, at the recipe's values: a variant that differs
#: from another only in these starts from that one's pre-training (:func:`_pretrain_dir`).
FINETUNE_ONLY = {"finetune_steps": FINETUNE_STEPS, "average_last": 0.0, "balance_sources": False,
                 "boundary_weight": 0.0}


def _pretrain_dir(out: Path, args, model: str) -> Path:
    """The pre-training run of ``model`` for this variant: the fine-tuning settings
    (:data:`FINETUNE_ONLY`) do not enter pre-training, so a variant that differs from another
    only in them starts from that one's pre-training (e.g. ``ft600`` from the recipe's)."""
    return _models_dir(out, argparse.Namespace(**{**vars(args), **FINETUNE_ONLY})) \
        / model / "pretrain"


def peer_labels(out: Path, labeller: str = "vote"):
    """Heuristic-label frames of the unlabelled KITTI frames (Patchwork++ AND LineFit), cached
    as int8 .npy next to a JSON of the labeller config."""
    from pcground.autolabel import AutoLabeler
    from pcground.cnn.train import Frame
    from pcground.rings import with_rings

    if labeller == "vote-steep":
        return _steep_relabelled(peer_labels(out, "vote"))
    methods, published = LABELLERS[labeller]
    lab = AutoLabeler(methods=methods,
                      params={m: PUBLISHED[m] for m in methods} if published else {})
    folder = out / ("labels" if labeller == "vote" else f"labels-{labeller}")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "labeller.json").write_text(json.dumps(
        {"methods": list(lab.config.methods), "params": lab.config.params,
         "ground_min": lab.config.ground_min,
         "nonground_max": lab.config.nonground_max}, indent=2) + "\n")
    ku = DATA / "kitti_unlabeled"
    paths = [p for p in sorted(ku.glob("*.bin")) if not p.name.startswith("seq00")]
    paths += sorted((ku / "raw_bin").glob("*.bin")) + sorted((ku / "raw_pcd").glob("*.pcd"))
    xyz_only = sorted((ku / "xyz_only").glob("*.bin"))
    frames = []
    for p in paths + xyz_only:
        cloud = io.read_cloud(p, xyz_only=True) if p in xyz_only else io.read_cloud(p)
        cloud = with_rings(pcground.as_cloud(cloud), "HDL-64E")
        labels = cached_labels(folder / f"{p.parent.name}_{p.stem}.npy",
                               lambda c=cloud: lab.label(c))
        frames.append(Frame(f"{p.parent.name}/{p.name}", cloud, labels, "heuristic"))
    return frames


def _steep_relabelled(frames):
    """The frames with their ground labels in steep bins (:data:`LABEL_STEEP`) set to not
    ground."""
    from pcground.cnn.inference import steep_bins
    from pcground.cnn.train import Frame
    from pcground.encoding import backproject, encode

    out, flipped, ground = [], 0, 0
    for fr in frames:
        img = encode(fr.cloud, 360, "HDL-64E")
        steep = backproject(steep_bins(img, *LABEL_STEEP).astype(np.float32), img, fill=0.0) > 0
        labels = np.array(fr.labels, dtype=np.int8)
        hit = steep & (labels == 1)
        flipped += int(hit.sum())
        ground += int((labels == 1).sum())
        labels[hit] = 0
        out.append(Frame(fr.name, fr.cloud, labels, fr.source, fr.n_rings))
    print(f"vote-steep labels: {flipped} of {ground} ground labels "
          f"({100.0 * flipped / max(ground, 1):.2f} %) in steep bins set to not ground",
          flush=True)
    return out


def calibration_frames():
    """(name, cloud) of the unlabelled KITTI frames the pre-training uses (those with
    intensity: object, raw_bin, raw_pcd), read one at a time: what the int8 calibrations of
    the fold models and of the shipped weights see (no labelled frame)."""
    ku = DATA / "kitti_unlabeled"
    paths = [p for p in sorted(ku.glob("*.bin")) if not p.name.startswith("seq00")]
    paths += sorted((ku / "raw_bin").glob("*.bin")) + sorted((ku / "raw_pcd").glob("*.pcd"))
    for p in paths:
        yield f"{p.parent.name}/{p.name}", io.read_cloud(p)


def ensure_int8(weights: Path) -> None:
    """Calibrate the int8 form of ``weights`` unless a current calibration is beside it."""
    from pcground.cnn.quant import load_calibration
    from pcground.cnn.segmenter import calibrate_weights

    try:
        load_calibration(weights)
        return
    except (FileNotFoundError, ValueError):
        pass
    calibrate_weights(weights, calibration_frames())


def human_frames(frames, sources):
    from pcground.cnn.train import load_frames

    return load_frames([f["path"] for f in frames if f["source"] in sources])


def balanced(fine):
    """The fine-tuning frames with every source equally likely (``--balance-sources``): each
    source's frames repeated so that every source has the same number of entries (the least
    common multiple of the sources' frame counts). Training draws frames uniformly, so
    without it a source's weight is its frame count (seq00: 3 near-identical frames)."""
    import math

    by: dict[str, list] = {}
    for fr in fine:
        by.setdefault(source_of(fr.name), []).append(fr)
    lcm = math.lcm(*(len(v) for v in by.values())) if by else 1
    return [fr for v in by.values() for fr in v * (lcm // len(v))]


def pair_segmenter(root: Path, held: str, precision: str = "fp32"):
    """The default pair of one fold: ``root``'s L05+deconv fold weights averaged with its
    L03+deconv-inc fold weights (the post-network settings: ``with_params`` /
    :func:`sweeping`)."""
    fold = {m: root / m / f"fold-{held}" / "weights.pt" for m in ("L05+deconv",
                                                                  "L03+deconv-inc")}
    return pcground.make_segmenter(
        "cnn", model="L05+deconv", precision=precision, weights=str(fold["L05+deconv"]),
        ensemble=(f"L03+deconv-inc={fold['L03+deconv-inc']}",))


#: Self-training labels from the fold's default pair (fp32, its refinement and threshold chosen
#: on the fold's training sources): ground at score >= ST_GROUND, not ground at <= ST_NOT,
#: no label between (fixed a priori).
ST_GROUND, ST_NOT = 0.7, 0.15


def teacher_frames(held: str, frames, out: Path, args):
    """The unlabelled pre-training frames labelled by the fold's teacher (the default pair of
    the base recipe's fold models, with the (height, threshold) chosen on the fold's training
    sources); cached per fold. ``teacher+peers`` also labels ground where the peers' vote says
    ground and the teacher's score is at least half its threshold."""
    import dataclasses

    seg = sweeping(lambda held: pair_segmenter(out / "models", held))
    grid = _grid(REFINE_GRID, THRESHOLD_GRID)
    train_frames = [f for f in frames if f["source"] != held]
    folder = out / f"labels-st-{args.self_train}" / f"fold-{held}"
    folder.mkdir(parents=True, exist_ok=True)
    choice = folder / "teacher.json"
    if choice.is_file():
        h, t = json.loads(choice.read_text())["refine_height_threshold"]
    else:
        fits = {g: _fit_f1(seg(held, *g), train_frames) for g in grid}
        h, t = _best(grid, fits)
        choice.write_text(json.dumps({"refine_height_threshold": [h, t],
                                      "ground_at": ST_GROUND, "not_ground_at": ST_NOT}) + "\n")
    teacher = seg(held, h, t)
    out_frames = []
    for fr in peer_labels(out, "vote"):
        def label(fr=fr):
            score = teacher.segment(fr.cloud).score
            lab = np.full(len(score), -1, np.int8)
            lab[score >= ST_GROUND] = 1
            lab[score <= ST_NOT] = 0
            if args.self_train == "teacher+peers":
                lab[(fr.labels == 1) & (score >= t / 2)] = 1
            return lab

        stem = fr.name.replace("/", "_")
        labels = cached_labels(folder / f"{stem}.npy", label)
        out_frames.append(dataclasses.replace(fr, labels=labels, source="teacher"))
    return out_frames


def _extra(args) -> tuple[str, ...]:
    """The extra input channels of ``--extra-channels`` (checked)."""
    from pcground.encoding import check_extra

    return check_extra([e for e in getattr(args, "extra_channels", "").split(",") if e])


def _common_train(model: str, args) -> dict:
    """The TrainConfig fields every run of the recipe (or its variant) shares."""
    return dict(model=model, eval_every=100, seed=getattr(args, "seed", 0),
                threads=args.threads, range_weight=args.range_weight, columns=args.columns,
                fill=getattr(args, "fill", "ring"), extra_channels=_extra(args),
                ignore_intensity=bool(getattr(args, "no_intensity", False)))


def pretrained(model: str, out: Path, args) -> Path:
    """The folder of ``model``'s pre-training run (heuristic labels and simulated scans only:
    no labelled frame), trained first where it is not there yet; the folds start from it
    (and through them ``train_anybeam.py``)."""
    from pcground.cnn.train import TrainConfig, simulated_frames, train

    pre_dir = _pretrain_dir(out, args, model)
    if not (pre_dir / "weights.pt").is_file():
        pre = peer_labels(out, args.labeller) + simulated_frames(args.sim)
        t = time.time()
        train(TrainConfig(pretrain_steps=args.pretrain_steps, finetune_steps=0,
                          **_common_train(model, args),
                          notes={"recipe": "cv",
                                 "labeller": " AND ".join(LABELLERS[args.labeller][0])
                                 + ("" if LABELLERS[args.labeller][1] else
                                    " (mounting detected)")}),
              pre_dir, pretrain=pre, progress=not args.quiet)
        print(f"  {model}: pre-training {time.time() - t:.0f} s", flush=True)
    return pre_dir


def run_training(model: str, frames, out: Path, args) -> Path:
    """Pre-train once, fine-tune per fold and on all sources (runs already done are kept);
    returns the folder of the model's runs."""
    from pcground.cnn.train import TrainConfig, train

    root = _models_dir(out, args) / model
    common = _common_train(model, args)
    if args.self_train != "none":
        # from the base recipe's fold weights: the fold's human labels (four copies) and its
        # teacher's labels of the unlabelled frames, the same steps
        for held in SOURCES:
            fold_dir = root / f"fold-{held}"
            if not (fold_dir / "weights.pt").is_file():
                t = time.time()
                fine = human_frames(frames, set(SOURCES) - {held})
                train(TrainConfig(pretrain_steps=0, finetune_steps=args.finetune_steps,
                                  **common, notes={"recipe": "cv", "held_out": held,
                                                   "self_train": args.self_train}),
                      fold_dir, finetune=fine * 4 + teacher_frames(held, frames, out, args),
                      val=human_frames(frames, {held}),
                      init=out / "models" / model / f"fold-{held}" / "weights.pt",
                      progress=not args.quiet)
                print(f"  {model}: fold {held} self-training {time.time() - t:.0f} s",
                      flush=True)
        return root
    pre_dir = pretrained(model, out, args)
    average_last = getattr(args, "average_last", 0.0)   # fine-tuning only
    boundary_weight = getattr(args, "boundary_weight", 0.0)   # fine-tuning only
    fine_of = balanced if getattr(args, "balance_sources", False) else (lambda f: f)
    for held in SOURCES:
        fold_dir = root / f"fold-{held}"
        if not (fold_dir / "weights.pt").is_file():
            t = time.time()
            train(TrainConfig(pretrain_steps=0, finetune_steps=args.finetune_steps, **common,
                              average_last=average_last, boundary_weight=boundary_weight,
                              notes={"recipe": "cv", "held_out": held}),
                  fold_dir, finetune=fine_of(human_frames(frames, set(SOURCES) - {held})),
                  val=human_frames(frames, {held}), init=pre_dir / "weights.pt",
                  progress=not args.quiet)
            print(f"  {model}: fold {held} fine-tuning {time.time() - t:.0f} s", flush=True)
    final_dir = root / "final"
    if not (final_dir / "weights.pt").is_file() and (args.install or not _variant(args)):
        train(TrainConfig(pretrain_steps=0, finetune_steps=args.finetune_steps, **common,
                          average_last=average_last, boundary_weight=boundary_weight,
                          notes={"recipe": "cv", "final": True}),
              final_dir, finetune=fine_of(human_frames(frames, set(SOURCES))),
              init=pre_dir / "weights.pt", progress=not args.quiet)
    return root


REFINE_GRID = (0, 0.15, 0.2, 0.3, 0.5)
THRESHOLD_GRID = (0.5, 0.4, 0.3, 0.2)


#: The vertical-surface veto's (angle in degrees, step in metres) options (CNNConfig.steep_deg /
#: steep_step), off first.
STEEP_GRID = ((0, 0.04), (20, 0.04), (30, 0.04), (45, 0.04))

#: The far-range calibration's options (CNNConfig.far_gain: log-odds per 10 m beyond 20 m),
#: off first.
FAR_GRID = (0.0, 0.25, 0.5, 1.0, 2.0)


def _grid(heights, thresholds, steeps=None, fars=None):
    if steeps is None:
        return [(h, t) for t in thresholds for h in heights]
    if fars is None:
        return [(h, t, a, s) for a, s in steeps for t in thresholds for h in heights]
    return [(h, t, a, s, f) for f in fars for a, s in steeps for t in thresholds
            for h in heights]


#: The far gain's tie margin (mean F1 on the fitting frames): among the grid points within it
#: of the best one, the largest far gain wins. 0.001 is how far retraining the same recipe on
#: another CPU moved the figures (docs/cnn.md), so smaller differences do not separate two
#: settings, and the accuracy issue asks for Patchwork++'s recall beyond 20 m.
FAR_TIE = 0.001


def _best(grid, fits, far_tie: float = FAR_TIE):
    """The grid point with the best fit; ties go to the larger threshold, the smaller height,
    the veto off (then the smaller angle) and, with ``far_tie=0``, the smaller far gain. With
    a far gain in the grid, the points within ``far_tie`` of the best fit count as tied in the
    far gain: the largest gain among them wins, then the rule above among that gain's points."""
    def key(g):
        k = (fits[g], g[1], -g[0])
        k += (-(g[2] > 0), -g[2]) if len(g) > 2 else ()
        return k + ((-g[4],) if len(g) > 4 else ())

    best = max(grid, key=key)
    if far_tie > 0 and len(best) > 4:
        near = [g for g in grid if fits[g] >= fits[best] - far_tie]
        gain = max(g[4] for g in near)
        best = max((g for g in near if g[4] == gain), key=key)
    return best


class _MemoEngine:
    """An engine that runs each distinct batch once: the grid of post-network settings reuses
    the network's output (the settings act after it)."""

    def __init__(self, engine) -> None:
        self.engine, self._seen = engine, {}

    def __call__(self, batch):
        import hashlib

        key = hashlib.blake2b(np.ascontiguousarray(batch).tobytes(), digest_size=16).digest()
        if key not in self._seen:
            self._seen[key] = self.engine(batch)
        return self._seen[key]


def sweeping(make):
    """``factory(held, h, t[, a, s[, f]])`` for :func:`refined_per_fold` from ``make(held)``, a
    fold's segmenter: the grid's segmenters share its loaded networks and their outputs
    (``CNNSegmenter.with_params``)."""
    bases = {}

    def factory(held, h, t, a=0, s=0.04, f=0.0):
        if held not in bases:
            base = make(held)
            base.engine = _MemoEngine(base.engine)
            bases[held] = base
        return bases[held].with_params(refine_height=h, threshold=t, steep_deg=a,
                                       steep_step=s, far_gain=f)

    return factory


def _fit_f1(seg, frames) -> float:
    return float(np.mean([Accumulator().add(seg.segment(f["pts"]), f["gt"]).f1
                          for f in frames]))


def refined_per_fold(factory, frames, grid=None) -> tuple[dict, dict, dict]:
    """Settings chosen per fold on the training sources: the refinement height (and, with a
    threshold grid, the decision threshold).

    ``factory(held, h, t)`` makes the fold's segmenter with ``refine_height=h`` and
    ``threshold=t`` (``factory(held, h, t, a, s)`` also with the vertical-surface veto
    ``steep_deg=a``, ``steep_step=s``); ``grid`` lists the (h, t) pairs or (h, t, a, s)
    tuples (default: every height at 0.5). Ties: :func:`_best`; a one-pair grid is used as it
    is. Returns the held-out per-frame F1, the chosen settings, and pooled AP / far recall."""
    grid = grid or _grid(REFINE_GRID, (0.5,))
    per_frame, chosen = {}, {}
    acc = Accumulator()
    far = np.zeros(2, np.int64)
    for held in SOURCES:
        if len(grid) == 1:
            best = grid[0]
        else:
            train_frames = [f for f in frames if f["source"] != held]
            fits = {g: _fit_f1(factory(held, *g), train_frames) for g in grid}
            best = _best(grid, fits)
        chosen[held] = best
        seg = factory(held, *best)
        for fr in [f for f in frames if f["source"] == held]:
            r = seg.segment(fr["pts"])
            per_frame[fr["name"]] = acc.add(r, fr["gt"]).f1
            far += _far_counts(r.mask, fr)
    return per_frame, chosen, {"ap": acc.pooled()["ap"], "far_recall": far[0] / max(far[1], 1)}


def install(model: str, frames, out: Path, cv: dict, steeps=STEEP_GRID, fars=FAR_GRID) -> str:
    """Ship the final weights of ``model``: the refinement height and threshold chosen on all
    three sources (the same grid and rule as in each fold) go into the weights' metadata with
    the CV figures ``cv`` of the recipe; the .pt is written into the package and exported to ONNX.
    The shipped net runs alone (``meta["ensemble"]`` empty). Returns a one-line summary."""
    from pcground.cnn.weights_io import WEIGHTS_DIR, load_weights, save_weights

    final = out / "models" / model / "final" / "weights.pt"
    grid = _grid(REFINE_GRID, THRESHOLD_GRID, steeps, fars)
    factory = sweeping(lambda _: pcground.make_segmenter(
        "cnn", model=model, weights=str(final), precision="fp32", ensemble=()))
    fits = {g: _fit_f1(factory("all", *g), frames) for g in grid}
    best = _best(grid, fits)
    blob = load_weights(final)
    meta = {**blob["meta"], "refine_height": float(best[0]) if best[0] else None,
            "threshold": float(best[1]), "ensemble": [],
            "steep_deg": float(best[2]) if best[2] else None,
            "steep_step": float(best[3]) if best[2] else None,
            "far_gain": float(best[4]) if best[4] else None}
    meta["training"] = {**meta["training"], "recipe": "benchmarks/bench_cv.py --train "
                        "--install (leave-one-source-out CV; docs/cnn.md)"}
    meta["metrics"] = {**meta.get("metrics", {}), "cv": cv,
                       "train_f1_by_refine_height_threshold_steep_far": {
                           " ".join(map(str, g)): v for g, v in fits.items()}}
    dest = WEIGHTS_DIR / f"{model}.pt"
    save_weights(dest, model, blob["state_dict"], meta)
    ensure_int8(dest)   # <model>.int8.json beside it (precision="auto" runs int8 with it)
    if model != "L03+deconv-inc-multich":
        from pcground.cli import main as cli

        if cli(["export-onnx", "--model", model, "-o", str(WEIGHTS_DIR / f"{model}.onnx")]):
            raise SystemExit(f"export-onnx failed for {model}")
    return (f"{model}: installed {dest.name}: refine_height "
            f"{best[0] or 'off'}, threshold "
            f"{best[1]}, steep veto {f'{best[2]} deg / {best[3]} m' if best[2] else 'off'}, "
            f"far gain {best[4] or 'off'} "
            f"(F1 {fits[best]:.4f} on the six frames it was fine-tuned on)")


def install_row(table: dict, model: str, args) -> tuple[str, bool]:
    """(the CV row the installed weights of ``model`` follow, whether they get the far-range
    calibration). Every model installs alone (the default is one net, :data:`DEFAULT_MODEL`;
    the pair with L03+deconv-inc is scored as a row, not shipped). The far gain is installed
    only where its CV row's mean is within :data:`FAR_TIE` of the mean of the row without it,
    the margin by which each fold chose it (``--no-far``: never)."""
    steep = "" if args.no_steep else " + steep veto"

    def row(suffix):
        return next((k for k in table if k.startswith(
            f"CV recipe {model} + refinement + threshold{suffix} (")), None)

    label = row(steep)
    if label is None:
        raise SystemExit(f"no CV row of {model} to install from")
    if not args.no_far:
        far_label = row(steep + " + far gain")
        if far_label is not None and (table[far_label]["mean"]
                                      >= table[label]["mean"] - FAR_TIE):
            return far_label, True
    return label, False


def _fmt(chosen: dict) -> str:
    def one(g):
        h, t = g[:2]
        txt = f"h {h or 'off'}" + ("" if t == 0.5 else f" t {t}")
        if len(g) > 2:
            txt += f" s {g[2]}/{g[3]}" if g[2] else " s off"
        if len(g) > 4:
            txt += f" f {g[4]}" if g[4] else " f off"
        return txt

    return ", ".join(f"{k}: {one(v)}" for k, v in chosen.items())


def build_parser() -> argparse.ArgumentParser:
    """The command line (``build_parser().parse_args([])``: the recipe's settings)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train", action="store_true", help="run the training recipe per fold")
    ap.add_argument("--models", default=",".join(RECIPE_MODELS))
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results/cv"))
    ap.add_argument("--pretrain-steps", type=int, default=PRETRAIN_STEPS)
    ap.add_argument("--finetune-steps", type=int, default=FINETUNE_STEPS)
    ap.add_argument("--sim", type=int, default=SIM_SCANS)
    ap.add_argument("--range-weight", type=float, default=0.0,
                    help="train a variant with the range-aware loss (TrainConfig.range_weight)")
    ap.add_argument("--labeller", choices=sorted(LABELLERS), default="vote",
                    help="pre-training labels: the Patchwork++ AND LineFit vote (default), the "
                         "same vote with the mounting detected (vote-auto), the vote with its "
                         "ground in the vertical-surface veto's bins set to not ground "
                         "(vote-steep), the vote of three with Patchwork (vote3) or Patchwork++ "
                         "alone")
    ap.add_argument("--columns", type=int, default=360,
                    help="train a variant with range images of this many columns (360: the "
                         "paper's)")
    ap.add_argument("--fill", choices=FILLS, default="ring",
                    help="train a variant whose range images fill empty bins per column "
                         "across rings (column: the authors' convention, TrainConfig.fill) "
                         "instead of along the ring")
    ap.add_argument("--extra-channels", default="", metavar="NAMES",
                    help="train a variant whose networks take input channels after the paper's "
                         "three (comma-separated pcground.encoding.EXTRA_CHANNELS: valid, "
                         "z_range, log_count; TrainConfig.extra_channels)")
    ap.add_argument("--no-intensity", action="store_true",
                    help="train a variant without the intensity channel (zeroed in every phase "
                         "and at inference: TrainConfig.ignore_intensity)")
    ap.add_argument("--self-train", choices=("none", "teacher", "teacher+peers"),
                    default="none",
                    help="a variant fine-tuned further on the unlabelled frames labelled by the "
                         "fold's default pair (teacher+peers: plus the peers' vote where the "
                         "teacher does not object)")
    ap.add_argument("--balance-sources", action="store_true",
                    help="fine-tune with every labelled source equally likely (balanced(); a "
                         "variant with its own fine-tuning runs, from the recipe's "
                         "pre-training)")
    ap.add_argument("--average-last", type=float, default=0.0, metavar="F",
                    help="average the weights over the last fraction F of the fine-tuning "
                    "steps (TrainConfig.average_last; a variant with its own fine-tuning runs, "
                    "from the recipe's pre-training)")
    ap.add_argument("--boundary-weight", type=float, default=0.0, metavar="B",
                    help="fine-tune with the boundary-aware loss: bins next to a bin of the "
                         "other class weigh 1 + B (TrainConfig.boundary_weight; a variant with "
                         "its own fine-tuning runs, from the recipe's pre-training)")
    ap.add_argument("--seed", type=int, default=0,
                    help="training seed (the recipe's is 0; another makes a variant with its "
                         "own runs, models-seedN: the spread of retraining)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--skip-fixed", action="store_true", help="only the trained rows")
    ap.add_argument("--no-steep", action="store_true",
                    help="skip the rows with the vertical-surface veto (CNNConfig.steep_deg) "
                         "and install without it")
    ap.add_argument("--no-far", action="store_true",
                    help="skip the rows with the far-range calibration (CNNConfig.far_gain) and "
                         "install without it")
    ap.add_argument("--compare-weights", nargs="*", default=[], metavar="MODEL=PATH",
                    help="other weights files to score as fixed methods, e.g. round one's "
                         "(git show <commit>:pcground/cnn/weights/L05+deconv.pt > f.pt)")
    ap.add_argument("--no-int8", action="store_true",
                    help="skip the int8 rows (the default's fold models quantised)")
    ap.add_argument("--install", action="store_true",
                    help="with --train: ship the final weights into pcground/cnn/weights")
    ap.add_argument("--quiet", "-q", action="store_true")
    return ap


def main() -> None:
    ap = build_parser()
    args = ap.parse_args()
    if args.self_train != "none" and (args.balance_sources or args.average_last
                                      or args.fill != "ring"):
        # self-training continues from the recipe's fold weights with its own frame mix
        ap.error("--self-train takes neither --balance-sources, --average-last nor --fill "
                 "column")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = labelled_frames()
    print(f"machine: {machine()}; CPU: {cpu_caps()}")
    print("folds: " + "; ".join(f"{s}: " + ", ".join(f["name"] for f in frames
                                                       if f["source"] == s) for s in SOURCES))
    rows = []   # (label, kind, per_frame, ap, far)

    def add(label, kind, factory):
        try:
            r = score_method(factory, frames)
        except (ValueError, ImportError) as err:
            print(f"  {label}: skipped ({err})")
            return
        rows.append((label, kind, r["per_frame"], r["ap"], r["far_recall"]))
        print(f"  {label}: done", flush=True)

    if not args.skip_fixed:
        # the peers' published configurations (the reference), then with the mounting detected
        add("Patchwork++", "peer", lambda: pcground.make_segmenter(
            "patchworkpp", **PUBLISHED["patchworkpp"]))
        add("LineFit", "peer", lambda: pcground.make_segmenter("linefit", **PUBLISHED["linefit"]))
        add("Patchwork++ (sensor_height auto)", "peer-auto",
            lambda: pcground.make_segmenter("patchworkpp"))
        add("LineFit (sensor_height auto)", "peer-auto", lambda: pcground.make_segmenter("linefit"))
        for b in BASELINES:
            add(b, "baseline", lambda b=b: pcground.make_segmenter(b))
        pw = DATA / "paper_weights"
        for model, stem in AUTHORS:
            if (pw / f"{stem}.caffemodel").is_file():
                add(f"authors' {stem}", "authors", lambda m=model, s=stem: pcground.make_segmenter(
                    "cnn", model=m, weights=str(pw / f"{s}.caffemodel"), precision="fp32"))
        for model in args.models.split(","):
            shipped = pcground.make_segmenter("cnn", model=model, precision="fp32")
            if shipped.meta.get("metrics", {}).get("cv"):
                print(f"  shipped {model}: the CV recipe's final weights (fine-tuned on all six "
                      "frames): its figures are the CV recipe rows")
            else:
                add(f"shipped {model}", "shipped", lambda s=shipped: s)
        for spec in args.compare_weights:
            model, _, path = spec.partition("=")
            add(f"round one {model}", "earlier", lambda m=model, p=path: pcground.make_segmenter(
                "cnn", model=m, weights=p, precision="fp32"))
        l05 = pw / "L05-deconv_run03-fake-pretrained.caffemodel"
        if l05.is_file():
            pf, chosen, pooled = refined_per_fold(sweeping(lambda held: pcground.make_segmenter(
                "cnn", model="L05+deconv", weights=str(l05), precision="fp32")), frames)
            rows.append((f"authors' L05 run03 + refinement (per fold: {_fmt(chosen)})",
                         "authors", pf, pooled["ap"], pooled["far_recall"]))
    def cv_row(label, factory, grid=None, settings=True):
        pf, chosen, pooled = refined_per_fold(factory, frames, grid)
        rows.append((label + (f" (per fold: {_fmt(chosen)})" if settings else ""), "cv", pf,
                     pooled["ap"], pooled["far_recall"]))

    steeps = STEEP_GRID[:1] if args.no_steep else STEEP_GRID
    steep_tag = "" if args.no_steep else " + steep veto"

    def tuned_rows(label, factory):
        """The rows with the refinement and the threshold chosen per fold, and (unless
        --no-steep) with the vertical-surface veto chosen too, and (unless --no-far) the
        far-range calibration as well."""
        cv_row(f"{label} + refinement + threshold", factory, _grid(REFINE_GRID, THRESHOLD_GRID))
        if not args.no_steep:
            cv_row(f"{label} + refinement + threshold + steep veto", factory,
                   _grid(REFINE_GRID, THRESHOLD_GRID, STEEP_GRID))
        if not args.no_far:
            cv_row(f"{label} + refinement + threshold{steep_tag} + far gain", factory,
                   _grid(REFINE_GRID, THRESHOLD_GRID, steeps, FAR_GRID))

    tag = f" [{_variant(args)}]" if _variant(args) else ""
    if args.train:
        for model in args.models.split(","):
            root = run_training(model, frames, out, args)

            fold_seg = sweeping(lambda held, m=model, root=root: pcground.make_segmenter(
                "cnn", model=m, precision="fp32", weights=str(root / f"fold-{held}" /
                                                               "weights.pt")))

            cv_row(f"CV recipe {model}{tag}", fold_seg, [(0, 0.5)], settings=False)
            cv_row(f"CV recipe {model}{tag} + refinement", fold_seg)
            tuned_rows(f"CV recipe {model}{tag}", fold_seg)
    models = args.models.split(",")
    if args.train and {"L05+deconv", "L03+deconv-inc"} <= set(models):
        root = _models_dir(out, args)
        tuned_rows(f"CV recipe L05+deconv averaged with L03+deconv-inc{tag}",
                   sweeping(lambda held: pair_segmenter(root, held)))
    if args.train and DEFAULT_MODEL in models and not args.no_int8:
        # the default's fold models in int8 (pcground.cnn.quant), each calibrated on the
        # unlabelled pre-training frames; the settings chosen per fold again
        root = _models_dir(out, args) / DEFAULT_MODEL
        for held in SOURCES:
            ensure_int8(root / f"fold-{held}" / "weights.pt")
        tuned_rows(f"CV recipe {DEFAULT_MODEL}{tag}, int8",
                   sweeping(lambda held: pcground.make_segmenter(
                       "cnn", model=DEFAULT_MODEL, precision="int8", ensemble=(),
                       weights=str(root / f"fold-{held}" / "weights.pt"))))
    ref = next((fold_scores(r[2], frames) for r in rows if r[0] == "Patchwork++"), None)
    lines = ["| method | " + " | ".join(f"held out {s}" for s in SOURCES)
             + " | mean of folds | AP | recall > 20 m | >= PW++ in every fold | "
             "settings chosen by |",
             "|---|" + "---:|" * (len(SOURCES) + 3) + "---|---|"]
    table = {}
    for label, kind, per_frame, apv, far in rows:
        fs = fold_scores(per_frame, frames)
        mean = float(np.mean(list(fs.values())))
        every = "-" if ref is None or label == "Patchwork++" else (
            "yes" if all(fs[s] >= ref[s] for s in SOURCES) else "no")
        # the peers' scores are their masks: no ranking, so no AP
        ap_txt = f"{apv:.4f}" if np.isfinite(apv) and not kind.startswith("peer") else "-"
        lines.append(f"| {label} | " + " | ".join(f"{fs[s]:.4f}" for s in SOURCES)
                     + f" | {mean:.4f} | {ap_txt} | {far:.4f} | {every} | {CHOSE[kind]} |")
        table[label] = {"folds": fs, "mean": mean, "ap": apv, "far_recall": far,
                        "per_frame": per_frame, "chosen_by": CHOSE[kind]}
    if args.train and args.install:
        if _variant(args):
            raise SystemExit(f"--install ships the default recipe, not the variant "
                             f"{_variant(args)!r}")
        for model in models:
            label, far = install_row(table, model, args)
            cv = {k: v for k, v in table[label].items() if k != "chosen_by"}
            cv["protocol"] = ("leave-one-source-out over seq00 / ssc / p3d, Patchwork++-paper "
                              "protocol; fold models fine-tuned without the held-out source")
            cv["row"] = label
            print(install(model, frames, out, cv, steeps, FAR_GRID if far else FAR_GRID[:1]))
    text = "\n".join(lines)
    print()
    print(text)
    stamp = time.strftime("%Y-%m-%d %H:%M")
    print(f"\n(run {stamp})")
    md, js = table_paths(out, args)
    atomic_write_text(md, text + f"\n\n(run {stamp}; {machine()}; {cpu_caps()})\n")
    atomic_write_text(js, json.dumps(table, indent=2, default=float) + "\n")
    print(f"written: {md}, {js}")


def table_paths(out: Path, args) -> tuple[Path, Path]:
    """Where a run writes its table (markdown, JSON): ``cv.md`` / ``cv.json`` for the recipe,
    ``cv-<variant>.*`` for a variant (it never replaces the recipe's table), ``cv-partial.*``
    for the recipe run with rows left out (``--skip-fixed``, ``--no-steep``, ``--no-far``,
    ``--no-int8``, or ``--models`` without one of :data:`RECIPE_MODELS`)."""
    v = _variant(args)
    if not v and (args.skip_fixed or args.no_steep or args.no_far or args.no_int8
                  or not set(RECIPE_MODELS) <= set(args.models.split(","))):
        v = "partial"
    stem = "cv" + (f"-{v}" if v else "")
    return out / f"{stem}.md", out / f"{stem}.json"


if __name__ == "__main__":
    main()
