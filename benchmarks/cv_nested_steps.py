"""The fine-tuning length chosen without the held-out source: a nested leave-one-source-out CV.

``bench_cv.py`` fine-tunes every fold for the recipe's steps (``FINETUNE_STEPS``: 150, the
length this script chose; 300 before); ``--finetune-steps`` runs
other lengths as variants, and comparing their CV means would choose the length on the
held-out sources, which the protocol forbids. This script chooses it inside each fold:

* **inner folds**: for the outer fold holding out source C, each of the two other sources A
  fine-tunes (from the recipe's pre-training, the recipe's schedule otherwise) for every
  candidate length S, its post-network settings (refinement height, threshold, veto, far gain:
  ``bench_cv``'s grid and tie rule) are chosen on A's frames, and it is scored on the third
  source B. The inner score of S is the mean F1 over the two (A, B) pairs; the best S wins,
  ties going to the recipe's length. No frame of C is read for the choice.
* **outer figure**: the fold model of C fine-tuned for the chosen S on both training sources
  (the recipe's runs for its length, ``models-ft<S>`` otherwise: ``bench_cv.py --train
  --finetune-steps S`` trains them; missing ones are trained here), with its settings chosen
  on the training sources, scored on C.

Configurations (:data:`CONFIGS`): L03+deconv-inc, L04-conv-dec and L05+deconv alone, and
L05+deconv's pair with L03+deconv-inc (averaged, each net at the same length). With more than
one, two more results choose the nets by the rule that chose the shipped default
(:func:`pick_config`: the fastest configuration within :data:`MARGIN` of the best mean F1):

* a row with the nets chosen inside each fold (on the inner folds, at the recipe's length)
  and scored on the held-out source: the held-out figure of that choice;
* the same rule on the held-out means of the three folds: the choice for the shipped weights.

fp32 (the fold models' int8 forms are ``bench_cv.py``'s).

Usage::

    python benchmarks/cv_nested_steps.py --steps 150,300 [--threads 2] [--out results/cv]

Runs are cached like ``bench_cv.py``'s (``<out>/models-nested/<model>/on-<A>-s<S>``); the
table is printed and written to ``<out>/nested_steps.md`` / ``.json`` (atomically), and every
inner and outer evaluation is kept in ``<out>/nested_cache.json``: a rerun with more
configurations repeats none.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import bench_cv as cv
import numpy as np
from _common import cpu_caps, machine

from pcground.evaluation import Accumulator
from pcground.io import atomic_write_text

#: name -> nets (averaged when more than one), fastest first: the order of the CPU-speed issue's
#: measurement on a 2-core AVX2 EPYC (L03+deconv-inc 11.8, L04-conv-dec 17.9, L05+deconv 51.6 ms
#: per frame; the pair runs L05+deconv and L03+deconv-inc), which :func:`pick_config` follows.
CONFIGS = {"L03+deconv-inc": ("L03+deconv-inc",), "L04-conv-dec": ("L04-conv-dec",),
           "L05+deconv": ("L05+deconv",), "pair": ("L05+deconv", "L03+deconv-inc")}

#: A slower configuration is chosen only where it beats every faster one by more than this much
#: mean F1: the CPU-speed issue's tolerance for the default's cross-validated F1 (0.002).
MARGIN = 0.002


def _args(out: Path, steps: int, threads: int | None) -> argparse.Namespace:
    """bench_cv's arguments of the recipe fine-tuned for ``steps`` (its variant folders)."""
    return argparse.Namespace(range_weight=0.0, labeller="vote", columns=360, self_train="none",
                              pretrain_steps=cv.PRETRAIN_STEPS, finetune_steps=steps,
                              sim=cv.SIM_SCANS, threads=threads, quiet=True, install=False,
                              out=str(out))


def inner_run(out: Path, model: str, source: str, steps: int, frames, threads) -> Path:
    """Weights of ``model`` fine-tuned on ``source``'s human labels alone for ``steps`` steps
    from the recipe's pre-training (trained here once, then cached)."""
    from pcground.cnn.train import TrainConfig, train

    run = out / "models-nested" / model / f"on-{source}-s{steps}"
    if not (run / "weights.pt").is_file():
        pre = cv._pretrain_dir(out, _args(out, steps, threads), model) / "weights.pt"
        if not pre.is_file():
            raise SystemExit(f"{pre}: no pre-training run; run bench_cv.py --train first")
        t = time.time()
        train(TrainConfig(model=model, pretrain_steps=0, finetune_steps=steps, eval_every=100,
                          seed=0, threads=threads, notes={"recipe": "cv-nested",
                                                          "trained_on": source}),
              run, finetune=cv.human_frames(frames, {source}), init=pre, progress=False)
        print(f"  {model}: fine-tuned on {source} for {steps} steps in {time.time() - t:.0f} s",
              flush=True)
    return run / "weights.pt"


def outer_run(out: Path, model: str, held: str, steps: int, frames, threads) -> Path:
    """The fold model of ``held`` fine-tuned for ``steps`` steps on the two other sources."""
    args = _args(out, steps, threads)
    weights = cv._models_dir(out, args) / model / f"fold-{held}" / "weights.pt"
    if not weights.is_file():
        cv.run_training(model, frames, out, args)
    return weights


def _segmenter(weights: dict[str, Path]):
    import pcground

    main, *rest = weights
    return pcground.make_segmenter(
        "cnn", model=main, precision="fp32", weights=str(weights[main]),
        ensemble=tuple(f"{m}={weights[m]}" for m in rest))


def chosen_and_scored(weights: dict[str, Path], fit_frames, test_frames, grid):
    """(settings chosen on ``fit_frames``, mean F1 on ``test_frames``, [far ground found,
    far ground]) of the segmenter of ``weights``."""
    factory = cv.sweeping(lambda _: _segmenter(weights))
    fits = {g: cv._fit_f1(factory("x", *g), fit_frames) for g in grid}
    best = cv._best(grid, fits)
    seg = factory("x", *best)
    f1s, far = [], np.zeros(2, np.int64)
    for fr in test_frames:
        r = seg.segment(fr["pts"])
        f1s.append(Accumulator().add(r, fr["gt"]).f1)
        far += cv._far_counts(r.mask, fr)
    return best, float(np.mean(f1s)), far


def pick_steps(inner: dict[int, float]) -> int:
    """The fine-tuning length with the best inner mean F1; ties go to the recipe's length,
    then to the shorter one."""
    return max(inner, key=lambda s: (inner[s], s == cv.FINETUNE_STEPS, -s))


def pick_config(inner: dict[str, float]) -> str:
    """The fastest configuration (:data:`CONFIGS` order) whose mean F1 is within
    :data:`MARGIN` of the best one's."""
    best = max(inner.values())
    return next(c for c in CONFIGS if c in inner and inner[c] >= best - MARGIN)


class _Cache:
    """The inner and outer evaluations of earlier runs (``<out>/nested_cache.json``, written
    atomically after each new one): a rerun with more configurations repeats none of them. A
    cache made with another grid or another choice rule (``rule``: the settings of
    ``bench_cv._best``, e.g. its far-gain tie margin) is not used."""

    def __init__(self, path: Path, grid_size: int, rule: dict | None = None) -> None:
        self.path, self.grid_size = path, grid_size
        self.rule = dict(rule if rule is not None else {"far_tie": cv.FAR_TIE})
        self.inner, self.outer = {}, {}
        if path.is_file():
            blob = json.loads(path.read_text())
            # caches written before the far-gain tie margin chose without one
            if blob.get("grid_size") == grid_size and blob.get("rule", {"far_tie": 0.0}) \
                    == self.rule:
                self.inner = blob.get("inner", {})
                self.outer = blob.get("outer", {})

    @staticmethod
    def key(name: str, held: str, steps: int) -> str:
        return f"{name}|{held}|{steps}"

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps({"grid_size": self.grid_size,
                                                 "rule": self.rule,
                                                 "inner": self.inner, "outer": self.outer},
                                                indent=1, default=float) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", default="150,300", help="candidate fine-tuning lengths")
    ap.add_argument("--configs", default=",".join(CONFIGS),
                    help=f"which nets ({', '.join(CONFIGS)}); with more than one, a last row "
                         "chooses the nets inside each fold (pick_config)")
    ap.add_argument("--no-far", action="store_true", help="the grid without the far gain")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results/cv"))
    args = ap.parse_args()
    steps = [int(s) for s in args.steps.split(",")]
    if cv.FINETUNE_STEPS not in steps:
        raise SystemExit(f"--steps must include the recipe's {cv.FINETUNE_STEPS}")
    configs = args.configs.split(",")
    unknown = sorted(set(configs) - set(CONFIGS))
    if unknown:
        raise SystemExit(f"unknown config(s) {unknown}; valid: {', '.join(CONFIGS)}")
    out = Path(args.out)
    frames = cv.labelled_frames()
    grid = cv._grid(cv.REFINE_GRID, cv.THRESHOLD_GRID, cv.STEEP_GRID,
                    None if args.no_far else cv.FAR_GRID)
    print(f"machine: {machine()}; CPU: {cpu_caps()}; candidates {steps} steps; "
          f"{len(grid)} post-network settings", flush=True)
    by_source = {s: [f for f in frames if f["source"] == s] for s in cv.SOURCES}
    cache = _Cache(out / f"nested_cache{'-nofar' if args.no_far else ''}.json", len(grid))

    def inner_f1(name: str, held: str, s_len: int) -> float:
        """Mean over the fold's two (fit A, score B) pairs of the training sources."""
        key = cache.key(name, held, s_len)
        if key not in cache.inner:
            train_sources = [s for s in cv.SOURCES if s != held]
            scores = []
            for a in train_sources:
                b = next(s for s in train_sources if s != a)
                w = {m: inner_run(out, m, a, s_len, frames, args.threads)
                     for m in CONFIGS[name]}
                scores.append(chosen_and_scored(w, by_source[a], by_source[b], grid)[1])
            cache.inner[key] = float(np.mean(scores))
            cache.save()
        return cache.inner[key]

    def outer(name: str, held: str, s_len: int):
        """(settings, held-out F1, far counts) of the fold model of that length."""
        key = cache.key(name, held, s_len)
        if key not in cache.outer:
            w = {m: outer_run(out, m, held, s_len, frames, args.threads) for m in CONFIGS[name]}
            fit = [f for f in frames if f["source"] != held]
            best, f1, far = chosen_and_scored(w, fit, by_source[held], grid)
            cache.outer[key] = [list(best), f1, [int(x) for x in far]]
            cache.save()
        best, f1, far = cache.outer[key]
        return tuple(best), f1, np.asarray(far, np.int64)

    result = {}

    def record(label: str, picks: dict) -> None:
        rows, far = {}, np.zeros(2, np.int64)
        for held, (name, s_len, inner) in picks.items():
            best, f1, far_k = outer(name, held, s_len)
            far += far_k
            rows[held] = {"inner_f1": {str(k): v for k, v in inner.items()},
                          "nets": name, "steps": s_len, "settings": list(best), "f1": f1}
            print(f"{label}, held out {held}: inner F1 "
                  + ", ".join(f"{k} {v:.4f}" for k, v in rows[held]["inner_f1"].items())
                  + f" -> {name}, {s_len} steps; held-out F1 {f1:.4f}", flush=True)
        result[label] = {"folds": rows,
                         "mean": float(np.mean([rows[h]["f1"] for h in cv.SOURCES])),
                         "far_recall": far[0] / max(far[1], 1)}

    for name in configs:
        picks = {}
        for held in cv.SOURCES:
            inner = {s_len: inner_f1(name, held, s_len) for s_len in steps}
            picks[held] = (name, pick_steps(inner), inner)
        record(name, picks)
    recipe = cv.FINETUNE_STEPS
    if len(configs) > 1:
        # the nets chosen inside each fold at the recipe's length, by the rule that chose the
        # default (pick_config), then the same rule on the three folds' held-out means
        picks = {}
        for held in cv.SOURCES:
            inner = {name: inner_f1(name, held, recipe) for name in configs}
            picks[held] = (pick_config(inner), recipe, inner)
        record(f"nets chosen per fold ({recipe} steps)", picks)
        means = {name: float(np.mean([outer(name, h, recipe)[1] for h in cv.SOURCES]))
                 for name in configs}
        final = pick_config(means)
        result["on all three sources"] = {"mean_by_nets": means, "chosen": final}
    lines = ["| nets (fp32, settings per fold" + (")" if args.no_far else ", far gain in the grid)")
             + " | chosen (seq00 / ssc / p3d) | held out seq00 | held out ssc | held out "
             "p3d | mean of folds | recall > 20 m |", "|---|---|---:|---:|---:|---:|---:|"]
    for label, r in result.items():
        if "folds" not in r:
            continue
        f = r["folds"]
        chosen = " / ".join((f"{f[h]['nets']} " if label not in CONFIGS else "")
                            + f"{f[h]['steps']}" for h in cv.SOURCES)
        lines.append(f"| {label} | {chosen} | "
                     + " | ".join(f"{f[h]['f1']:.4f}" for h in cv.SOURCES)
                     + f" | {r['mean']:.4f} | {r['far_recall']:.4f} |")
    if "on all three sources" in result:
        r = result["on all three sources"]
        lines.append(f"\nOn all three sources ({recipe} steps, mean of the folds): "
                     + ", ".join(f"{k} {v:.4f}" for k, v in r["mean_by_nets"].items())
                     + f"; the rule (the fastest within {MARGIN} of the best) chooses "
                     f"{r['chosen']}.")
    table = "\n".join(lines)
    print("\n" + table + f"\n\n(run {time.strftime('%Y-%m-%d %H:%M')}; {machine()}; "
          f"{cpu_caps()})")

    atomic_write_text(out / "nested_steps.md", table + "\n")
    atomic_write_text(out / "nested_steps.json", json.dumps(result, indent=2, default=float)
                      + "\n")


if __name__ == "__main__":
    main()
