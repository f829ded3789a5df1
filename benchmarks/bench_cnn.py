"""The shipped CNNs on real frames beside Patchwork++: accuracy on held-out frames, speed on
every CPU class this machine can stand in for, under load, and the first call.

Run: ``python benchmarks/bench_cnn.py [--part accuracy,speed,stream,load,first-call]
[--isa both]``.

* ``accuracy``: the leave-one-source-out CV figures recorded in each shipped weights file
  (``bench_cv.py --train --install`` made them), beside Patchwork++'s per-source F1 measured
  in this run.
* ``speed``: the whole pipeline per 124k-point KITTI frame (sensor detection + encode +
  network + back-projection; ring recovery and detection also alone), every backend x
  precision x threads, batch 1 (and batch 4 with adaptive threads), network-only time, and
  the pipeline around the network (also alternated with Patchwork++ frame by frame), all as
  ratios to Patchwork++ measured in the same process;
  then each model's default (backend, precision and threads auto; and with
  ``backend="torch"`` where the default is onnxruntime) timed alternately with Patchwork++,
  frame by frame, each engine on its own (the median of the per-pair ratios: robust to a
  machine whose speed drifts between the rows).
* ``stream``: frames as a sensor delivers them, 10 Hz: every timed call (Patchwork++ and
  each model's default) comes after 100 ms idle, when the machine's other cores are asleep;
  the median of the per-pair ratios, with pcground's idle-gap policy
  (:func:`pcground.runtime.frame_begins`) and without it (``IDLE_GAP_S`` infinite: the helper
  threads and every onnxruntime thread as within a run of frames).
* ``load``: the same with one busy process started beside it: the default method's slowdown
  against Patchwork++'s slowdown (and the torch backend with adaptive and with a fixed
  all-cores thread count, the old behaviour), the methods taken in turn frame by frame; idle
  and loaded blocks alternate three times (``LOAD_CYCLES``), and each figure is the median
  over the cycles of a loaded block against the idle block before it.
* ``first-call``: a fresh process doing ``import pcground`` + ``segment_ground(frame)``, for
  each backend: numba's JIT with an empty cache (cold; the helper process of
  ``pcground._kernels.prewarm`` compiling the path's far end beside it) and a filled one
  (warm), the cold case again without the helper process (``PCGROUND_PREWARM=0``), and the
  kernels compiled ahead of time (``pcground warmup --aot``, built here into a temporary folder
  for the process's target) with an empty numba cache; then one more cold process with the
  helper thread and the helper process off, whose kernels compile one after another, naming
  the kernels numba compiled and the slowest to compile.

``--isa both`` (default) runs the speed parts natively and, on a CPU with AVX-512 / AMX, once
more as an AVX2-only CPU (``ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2
NUMBA_CPU_NAME=haswell`` in a child process; the child prints the ISA torch reports, so the
limit's effect is visible). onnxruntime has no run-time ISA limit: its AVX2 rows run with the
CPU's full ISA and are marked so.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import (
    AVX2_ENV,
    CHILD_TAG,
    DATA,
    cpu_caps,
    isa_halves,
    kitti_frames,
    machine,
    median_ms,
)

import pcground
from pcground import io
from pcground.cnn import MODEL_NAMES
from pcground.evaluation import semantickitti_gt


def pw_mask(pts):
    import pypatchworkpp

    p = pypatchworkpp.Parameters()
    p.verbose = False
    pw = pypatchworkpp.patchworkpp(p)
    pw.estimateGround(np.ascontiguousarray(pts, np.float32))
    m = np.zeros(len(pts), bool)
    m[np.asarray(pw.getGroundIndices(), np.int64)] = True
    return m


def pw_kept():
    """Patchwork++ as one instance kept across frames (as a sequence runs it: its adaptive
    thresholds and buffers carry over), a callable like :func:`pw_mask`. The benchmark's
    reference makes a new instance per frame (DESIGN.md: one per unrelated frame); this one
    shows how much of Patchwork++'s time that costs."""
    import pypatchworkpp

    p = pypatchworkpp.Parameters()
    p.verbose = False
    pw = pypatchworkpp.patchworkpp(p)

    def run(pts):
        pw.estimateGround(np.ascontiguousarray(pts, np.float32))
        m = np.zeros(len(pts), bool)
        m[np.asarray(pw.getGroundIndices(), np.int64)] = True
        return m
    return run


def pw_ms(clouds, repeat: int) -> float:
    return float(np.median([median_ms(lambda c=c: pw_mask(c.to_numpy()), repeat)
                            for c in clouds]))


def accuracy(models: list[str]) -> None:
    """The cross-validated accuracy recorded in each shipped weights file (by
    ``bench_cv.py --train --install``), beside Patchwork++'s per-source F1 measured now."""
    from pcground.evaluation import evaluate

    sources = ("seq00", "ssc", "p3d")
    pw = {s: [] for s in sources}
    for p in sorted((DATA / "semantickitti").glob("*.bin")):
        pts = io.read_kitti_bin(p)
        gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(pts)))
        pw[p.name.split("_")[0]].append(evaluate(pw_mask(pts), gt).f1)
    pw_f = {s: float(np.mean(v)) for s, v in pw.items() if v}
    print("\n## accuracy: leave-one-source-out CV recorded with the weights (bench_cv.py), "
          "Patchwork++ measured now")
    print("| model | " + " | ".join(f"held out {s}" for s in sources)
          + " | mean | AP | recall > 20 m |")
    print("|---|" + "---:|" * (len(sources) + 3))
    print("| Patchwork++ | " + " | ".join(f"{pw_f.get(s, float('nan')):.4f}" for s in sources)
          + f" | {np.mean(list(pw_f.values())):.4f} | - | - |")
    for m in models:
        seg = pcground.make_segmenter("cnn", model=m, device="cpu")
        cv = seg.meta.get("metrics", {}).get("cv")
        if not cv:
            print(f"| {m} | (no CV record in its weights) |")
            continue
        print(f"| {m} | " + " | ".join(f"{cv['folds'][s]:.4f}" for s in sources)
              + f" | {cv['mean']:.4f} | {cv['ap']:.4f} | {cv['far_recall']:.4f} |")


def _torch_isa() -> str:
    try:
        import torch

        return torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 - report only
        return "?"


def _engines(model: str, ncores: int, info):
    """(label, params) of every backend x precision x threads to time: fp32, bf16 where
    native, int8 where the weights have a calibration (oneDNN with AVX2 or more)."""
    from pcground.cnn.quant import calibration_path
    from pcground.cnn.weights_io import shipped_weights

    out = []
    precisions = ["fp32"] + (["bf16"] if info.fast_bf16 else [])
    if info.fast_int8 and calibration_path(shipped_weights(model)).is_file():
        precisions.append("int8")
    for prec in precisions:
        for th in (1, ncores, None):
            out.append((f"torch {prec} threads={th or 'auto'}",
                        dict(model=model, device="cpu", backend="torch", precision=prec,
                             threads=th)))
    try:
        import onnxruntime  # noqa: F401

        for th in (1, ncores, None):
            out.append((f"onnxruntime fp32 threads={th or 'auto'}",
                        dict(model=model, device="cpu", backend="onnxruntime", threads=th)))
    except ImportError:
        pass
    return out


def speed(models: list[str], clouds, repeat: int, tag: str) -> dict:
    """Pipeline / network ms per model x engine, with Patchwork++ timed in the same process."""
    from pcground.encoding import backproject, encode
    from pcground.rings import rings_of
    from pcground.runtime import available_cores, cpu_info
    from pcground.sensors import get_sensor

    info = cpu_info()
    ncores = available_cores()
    sample = clouds[: min(len(clouds), 4)]
    pw = pw_ms(sample, repeat)
    print(f"\n## speed ({tag}): {info.describe()}; torch kernels: {_torch_isa()}; "
          f"{ncores} usable cores; Patchwork++ {pw:.2f} ms/frame (same process, "
          f"{len(sample)} frames); numba kernels: {_kernel_kind()}")
    # the pipeline around the network
    prof = get_sensor("HDL-64E")
    p = np.zeros((64, 360), np.float32)
    ring_ms = float(np.median([median_ms(lambda c=c: rings_of(c, prof), repeat)
                               for c in sample]))

    def around_net(i: int):   # ring recovery + encoding + back-projection of sample[i]
        return backproject(p, encode(sample[i], 360, prof))

    frames = list(range(len(sample)))
    around = float(np.median([median_ms(lambda i=i: around_net(i), repeat) for i in frames]))
    # the same alternated with Patchwork++ frame by frame: both sides of each ratio in one
    # phase of a noisy machine (the block medians above are minutes apart)
    pts = [c.to_numpy() for c in sample]
    alt, pw_alt = alternate({"around": around_net}, lambda i: pw_mask(pts[i]), frames, repeat)
    print(f"ring recovery {ring_ms:.2f} ms; ring recovery + encode + back-projection "
          f"{around:.2f} ms = {around / pw:.3f}x Patchwork++ (target <= 0.1x); alternated with "
          f"Patchwork++ frame by frame {alt['around']:.3f}x (Patchwork++ {pw_alt:.2f} ms; "
          "median of per-pair ratios)")
    # what the segmenter runs instead of ring recovery: sensor="auto" detection
    from pcground.autodetect import detect_setup

    det = float(np.median([median_ms(lambda c=c: detect_setup(c), repeat) for c in sample]))
    given = float(np.median([median_ms(lambda c=c: detect_setup(
        c, "HDL-64E", sensor_height=1.73, roll_deg=0.0, pitch_deg=0.0), repeat)
        for c in sample]))
    from pcground.autodetect import SetupTracker

    tracker = SetupTracker()   # as a segmenter runs it on a stream: the sensor kept, checked
    tracked = float(np.median([median_ms(lambda c=c: detect_setup(c, tracker=tracker), repeat)
                               for c in sample]))
    print(f"sensor detection (rings, optical centre, profile, mounting) {det:.2f} ms = "
          f"{det / pw:.3f}x; tracked from frame to frame (SetupTracker, as segmenters run it; "
          f"{tracker.hits} of {tracker.hits + tracker.misses} calls took the kept sensor) "
          f"{tracked:.2f} ms = {tracked / pw:.3f}x; with sensor, sensor_height, roll_deg, "
          f"pitch_deg given {given:.2f} ms = {given / pw:.3f}x; detection + encode + "
          f"back-projection {det + around - ring_ms:.2f} ms = "
          f"{(det + around - ring_ms) / pw:.3f}x Patchwork++")
    note = " (onnxruntime uses the CPU's full ISA)" if info.onednn_limit else ""
    eng = pcground.make_segmenter('cnn', device='cpu').engine_info
    torch_auto = pcground.make_segmenter('cnn', device='cpu', backend='torch').precision
    print(f"the default (backend='auto', precision='auto') runs {eng['backend']} "
          f"{eng['precision']} here; backend='torch' with precision='auto' runs {torch_auto}")
    print("| model | engine | pipeline b1 ms | x PW++ | network ms | b4 ms/frame | x PW++ |")
    print("|---|---|---:|---:|---:|---:|---:|")
    res = {"pw": pw, "around": around, "around_alternated": alt["around"], "rows": {}}
    for m in models:
        for label, params in _engines(m, ncores, info):
            seg = pcground.make_segmenter("cnn", **params)
            b1 = float(np.median([median_ms(lambda c=c, s=seg: s.segment(c), repeat)
                                  for c in sample]))
            x = np.zeros((1, 3, seg.n_rings, seg.columns), np.float32)
            net = median_ms(lambda s=seg, x=x: s._infer(x), repeat)
            b4 = "-"
            b4x = "-"
            if params.get("threads") is None:
                v = median_ms(lambda s=seg: s.segment_batch(sample), max(3, repeat // 2)) / len(
                    sample)
                b4, b4x = f"{v:.2f}", f"{v / pw:.2f}"
            lab = label + (note if "onnx" in label else "")
            print(f"| {m} | {lab} | {b1:.2f} | {b1 / pw:.2f} | {net:.2f} | {b4} | {b4x} |",
                  flush=True)
            res["rows"][f"{m} | {label}"] = b1 / pw
    res["interleaved"] = interleaved(models, sample, repeat)
    return res


def alternate(runs: dict, reference, arrays, rounds: int) -> tuple[dict, float]:
    """Each of ``runs`` (name -> callable on a frame) timed alternately with ``reference``:
    per engine, ``rounds`` rounds over ``arrays`` of the reference then the engine on the same
    frame; returns the median of each engine's per-pair ratios and the reference's median ms.

    The engines take their turns one after another, never mixed within a round: no engine's
    time includes another engine's after-effects. torch's OpenMP threads keep spinning for
    milliseconds after a call; in one round-robin over every engine, the onnxruntime rows timed
    right after a torch row came out up to 40 % slower than alone (docs/speed.md, 2026-12-20).
    """
    ratios: dict[str, list[float]] = {}
    ref_t: list[float] = []
    for name, fn in runs.items():
        for a in arrays:  # warm-up, in the timed order
            reference(a)
            fn(a)
        ratios[name] = []
        for _ in range(rounds):
            for a in arrays:
                t = time.perf_counter()
                reference(a)
                tp = time.perf_counter() - t
                ref_t.append(tp)
                t = time.perf_counter()
                fn(a)
                ratios[name].append((time.perf_counter() - t) / tp)
    return {m: float(np.median(v)) for m, v in ratios.items()}, float(np.median(ref_t)) * 1e3


def interleaved(models: list[str], clouds, rounds: int) -> dict:
    """The default of each model (backend, precision and threads auto), and each with
    ``backend="torch"`` (precision auto) where that is another engine, timed alternately with
    Patchwork++ frame by frame (:func:`alternate`): the median of the per-pair ratios. Both
    sides of a ratio see the same phase of a noisy machine, which the per-engine medians above
    (taken one engine after another) do not."""
    segs = {}
    for m in models:
        segs[m] = pcground.make_segmenter("cnn", model=m, device="cpu")
        if segs[m].backend != "torch":
            segs[f"{m}, backend=torch"] = pcground.make_segmenter("cnn", model=m, device="cpu",
                                                                  backend="torch")
    arrays = [c.to_numpy() for c in clouds]
    stages: dict[str, dict[str, list[float]]] = {m: {} for m in segs}

    def timed(seg, acc):
        def run(a):
            for k, v in seg.segment(a).timings.items():
                acc.setdefault(k, []).append(v)
        return run

    out, pw = alternate({m: timed(s, stages[m]) for m, s in segs.items()}, pw_mask, arrays,
                        rounds)
    print(f"interleaved with Patchwork++ ({rounds} rounds x {len(arrays)} frames per engine, "
          f"each engine on its own; Patchwork++ {pw:.2f} ms): " + "; ".join(
              f"{m} ({segs[m].backend} {segs[m].precision}, threads auto) {v:.2f}x"
              for m, v in out.items())
          + " (median of per-pair ratios)", flush=True)
    for m, acc in stages.items():
        print(f"  {m}: {stage_line(acc, pw)}", flush=True)
    # the same engines against one Patchwork++ instance kept across the frames
    defaults = {m: timed(segs[m], {}) for m in models}
    kept, pw_k = alternate(defaults, pw_kept(), arrays, rounds)
    print(f"  against one Patchwork++ instance kept across the frames (as on a sequence; "
          f"{pw_k:.2f} ms against {pw:.2f} ms new per frame): " + "; ".join(
              f"{m} {v:.2f}x" for m, v in kept.items()), flush=True)
    return out


def stage_line(acc: dict[str, list[float]], pw: float) -> str:
    """The median ms of every stage of ``GroundResult.timings`` (``acc``: stage -> ms per call,
    warm-up calls included) and its share of Patchwork++'s ``pw`` ms; ``other`` is what the
    stages leave of the total (the wrapper, result assembly)."""
    med = {k: float(np.median(v)) for k, v in acc.items()}
    total = med.pop("total")
    med["other"] = max(0.0, total - sum(med.values()))
    return "stages, median ms (x Patchwork++): " + ", ".join(
        f"{k} {v:.2f} ({v / pw:.3f}x)" for k, v in med.items()) + f"; total {total:.2f} ms"


def stream(models: list[str], clouds, rounds: int, tag: str, gap_s: float = 0.1) -> dict:
    """Each model's default and Patchwork++ as a 10 Hz stream runs them: every timed call
    comes after ``gap_s`` of sleep (a frame every 100 ms leaves the machine idle in between;
    the sleep is not timed), Patchwork++ and the model alternating frame by frame; the median
    of the per-pair ratios, with the idle-gap policy of :func:`pcground.runtime.frame_begins`
    and with it off (``IDLE_GAP_S`` infinite)."""
    from pcground import runtime

    segs = {m: pcground.make_segmenter("cnn", model=m, device="cpu") for m in models}
    arrays = [c.to_numpy() for c in clouds]

    def after_gap(fn, a) -> float:
        time.sleep(gap_s)
        t = time.perf_counter()
        fn(a)
        return (time.perf_counter() - t) * 1e3

    print(f"\n## stream ({tag}): a frame every {gap_s * 1e3:.0f} ms (each call after "
          f"{gap_s * 1e3:.0f} ms idle), {rounds} rounds x {len(arrays)} frames per engine",
          flush=True)
    print("| model | idle-gap policy | x Patchwork++ | ms | Patchwork++ ms |")
    print("|---|---|---:|---:|---:|")
    out = {}
    gap = runtime.IDLE_GAP_S
    try:
        for policy in ("on", "off"):
            runtime.IDLE_GAP_S = gap if policy == "on" else float("inf")
            for m, seg in segs.items():
                for a in arrays:   # warm-up, in the timed order
                    after_gap(pw_mask, a)
                    after_gap(seg.segment, a)
                pw, ms = [], []
                for _ in range(rounds):
                    for a in arrays:
                        pw.append(after_gap(pw_mask, a))
                        ms.append(after_gap(seg.segment, a))
                ratio = float(np.median(np.divide(ms, pw)))
                out[(m, policy)] = ratio
                print(f"| {m} ({seg.backend} {seg.precision}) | {policy} | {ratio:.2f} | "
                      f"{float(np.median(ms)):.2f} | {float(np.median(pw)):.2f} |", flush=True)
    finally:
        runtime.IDLE_GAP_S = gap
    return out


#: Idle and loaded blocks of :func:`load`, taken in turn.
LOAD_CYCLES = 3


def load_slowdowns(cycles: list[tuple[dict, dict]], ref: str = "Patchwork++") -> dict:
    """The figures of :func:`load` from its ``cycles`` ((idle, loaded) median ms per method,
    one pair per cycle): per method, (idle ms, loaded ms, slowdown, slowdown over ``ref``'s,
    that ratio in each cycle), the first four the medians over the cycles, each cycle's
    slowdown taken against the idle block of its own cycle."""
    out = {}
    for k in cycles[0][0]:
        slows = [lo[k] / id_[k] for id_, lo in cycles]
        rel = [(lo[k] / id_[k]) / (lo[ref] / id_[ref]) for id_, lo in cycles]
        out[k] = (float(np.median([c[0][k] for c in cycles])),
                  float(np.median([c[1][k] for c in cycles])),
                  float(np.median(slows)), float(np.median(rel)), rel)
    return out


def load(clouds, repeat: int, tag: str) -> None:
    """Slowdown of the default method and of Patchwork++ with one busy process beside them."""
    from pcground.runtime import available_cores

    sample = clouds[:2]
    ncores = available_cores()
    default = pcground.make_segmenter("cnn", device="cpu")
    segs = {f"default ({default.backend}, threads=auto)": default,
            "default model, backend=torch (threads=auto)": pcground.make_segmenter(
                "cnn", device="cpu", backend="torch"),
            f"default model, backend=torch, threads={ncores} fixed": pcground.make_segmenter(
                "cnn", device="cpu", backend="torch", threads=ncores),
            "L03+deconv-inc (threads=auto)": pcground.make_segmenter(
                "cnn", model="L03+deconv-inc", device="cpu")}

    arrays = [c.to_numpy() for c in sample]
    runs = {"Patchwork++": pw_mask, **{k: s.segment for k, s in segs.items()}}

    def measure():
        """Median ms per method, the methods taken in turn on each frame (round-robin, the
        order reversed every round): each sees the same phases of the busy neighbour, which
        one method after another would not (the first after the start of the busy process
        came out slower than the same engine measured later)."""
        times = {k: [] for k in runs}
        for a in arrays:      # warm-up
            for fn in runs.values():
                fn(a)
        order = list(runs)
        for r in range(repeat):
            for a in arrays:
                for k in (order if r % 2 == 0 else order[::-1]):
                    t = time.perf_counter()
                    runs[k](a)
                    times[k].append((time.perf_counter() - t) * 1e3)
        return {k: float(np.median(v)) for k, v in times.items()}

    # idle and loaded blocks in turn, LOAD_CYCLES times: each slowdown is a loaded block's
    # median over the idle block just before it, so that a phase of the machine that slows
    # one block (an idle Patchwork++ at 23.6 against 15.3 ms loaded, 2026-12-25 09:00) moves
    # one cycle's figures, not the result: the median over the cycles
    cycles = []
    for _ in range(LOAD_CYCLES):
        idle = measure()
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            time.sleep(0.5)
            loaded = measure()
        finally:
            busy.kill()
            busy.wait()
        cycles.append((idle, loaded))
    print(f"\n## under load ({tag}): one busy process beside, {ncores} usable cores")
    print(f"(idle and loaded blocks in turn, {LOAD_CYCLES} cycles: the median ms over the "
          "cycles, and the median over the cycles of each cycle's slowdown and its ratio to "
          "Patchwork++'s slowdown in that cycle)")
    print("| method | idle ms | loaded ms | slowdown | / Patchwork++'s slowdown | cycles |")
    print("|---|---:|---:|---:|---:|---|")
    for k, (idle_ms, loaded_ms, slow, rel, each) in load_slowdowns(cycles).items():
        print(f"| {k} | {idle_ms:.2f} | {loaded_ms:.2f} | {slow:.2f} | {rel:.2f} | "
              + ", ".join(f"{r:.2f}" for r in each) + " |")
    print("(target: the default's slowdown <= 1.5x Patchwork++'s)")


_FIRST = """
import sys, time, json
t0 = time.perf_counter()
import numpy as np
import pcground
from pcground import io
t1 = time.perf_counter()
pts = io.read_kitti_bin(sys.argv[1])
if sys.argv[4:] == ["serial"]:  # every kernel compiled on the calling thread, one at a time
    from pcground import runtime
    runtime.set_kernel_threads(1)
t2 = time.perf_counter()
res = pcground.segment_ground(pts, **json.loads(sys.argv[2]))
t3 = time.perf_counter()
res = pcground.segment_ground(pts, **json.loads(sys.argv[2]))
t4 = time.perf_counter()
numba = "numba" in sys.modules
sys.path.insert(0, sys.argv[3])  # benchmarks/: after the timed calls
from bench_cnn import kernel_compile_times
print(json.dumps({"import": t1 - t0, "first": t3 - t2, "second": t4 - t3,
                  "torch": "torch" in sys.modules, "numba": numba,
                  "compile": kernel_compile_times()}))
"""


def kernel_compile_times() -> dict[str, float]:
    """Seconds numba spent compiling each pcground kernel in this process, by ``module.name``:
    its compiler-lock timer summed over the signatures compiled here (the kernels it calls
    counted in its time too). Kernels loaded from numba's cache or run compiled ahead have
    none; without numba imported, nothing (numba is not imported for the asking)."""
    if "numba" not in sys.modules:
        return {}
    from numba.core.registry import CPUDispatcher

    out: dict[str, float] = {}
    for modname, mod in list(sys.modules.items()):
        if mod is None or not modname.startswith("pcground._kernels."):
            continue
        for name, disp in list(vars(mod).items()):
            if not (isinstance(disp, CPUDispatcher)
                    and getattr(disp.py_func, "__module__", None) == modname):
                continue
            for sig in disp.signatures:
                md = disp.get_metadata(sig)
                sec = (md or {}).get("timers", {}).get("compiler_lock")
                if sec:
                    key = f"{modname.rsplit('.', 1)[-1]}.{name}"
                    out[key] = out.get(key, 0.0) + float(sec)
    return out


def compile_line(times: dict[str, float], top: int = 6) -> str:
    """One line on a cold call's compilation: how many kernels numba compiled and the ``top``
    slowest (seconds, nested kernels also counted in their callers; a kernel compiled while
    another thread held numba's compiler lock counts the wait too)."""
    if not times:
        return "no kernel compiled in the process"
    slow = sorted(times.items(), key=lambda kv: (-kv[1], kv[0]))[:top]
    return (f"{len(times)} kernels compiled; the slowest (s, a kernel's callees counted in it "
            "too): " + ", ".join(f"{k} {v:.2f}" for k, v in slow))


def _kernel_kind() -> str:
    """Which numba kernels this process runs: compiled ahead or the JIT (and why)."""
    from pcground._kernels import aot

    st = aot.status()
    if st["used"]:
        return f"compiled ahead ({st['signatures']} signatures, target {st['target']})"
    return f"JIT ({st['reason']})"


def _kernels_ready(tag: str) -> None:
    """Where this process runs numba's JIT (no compiled-ahead library for its target), fill
    numba's cache for the CNN's path before anything is timed (:func:`pcground.warmup.warmup`):
    with kernels missing from the cache, the first segmenter would start a kernel helper
    process, whose compiles share the cores with the timed frames and whose numpy forms of the
    deferred kernels those frames would run (``pcground._kernels.prewarm``)."""
    from pcground._kernels import aot
    from pcground.warmup import warmup

    if aot.status()["used"]:
        return
    t = time.perf_counter()
    warmup(["cnn"])
    print(f"({tag}: numba's JIT, its cache filled for the CNN before timing: "
          f"{time.perf_counter() - t:.1f} s)", flush=True)


def _aot_library(folder: str) -> str:
    """Build the ahead-of-time kernel library for this process's target (``NUMBA_CPU_NAME`` or
    the host) into ``folder``, in a child process (the JIT warm-up it needs uses the normal
    numba cache). Returns a one-line description."""
    env = dict(os.environ, PCGROUND_AOT_DIR=folder)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pcground", "warmup", "--aot"], env=env, check=True,
                   capture_output=True, text=True)
    return f"built in {time.perf_counter() - t:.0f} s (JIT warm-up + pycc)"


def first_call(frame: Path, tag: str) -> None:
    """Fresh processes, per backend: numba's JIT with an empty cache (cold) and a filled one
    (warm), and the kernels compiled ahead (``pcground warmup --aot``) with an empty cache."""
    print(f"\n## first call ({tag}): fresh process, `import pcground` then "
          "`segment_ground(frame)` (file read excluded)")
    import importlib.util

    default = pcground.make_segmenter("cnn").backend
    other = "onnxruntime" if default == "torch" else "torch"
    variants = [(f"default (auto: {default})", {})]
    if other == "torch" or importlib.util.find_spec("onnxruntime") is not None:
        variants.append((other, {"backend": other}))
    with tempfile.TemporaryDirectory() as lib:
        how = _aot_library(lib)
        print(f"(compiled-ahead library for target {os.environ.get('NUMBA_CPU_NAME') or 'host'}: "
              f"{how})")
        print("| backend | kernels | numba cache | import pcground s | first segment_ground s | "
              "import + first s | second call ms | numba imported | torch imported |")
        print("|---|---|---|---:|---:|---:|---:|---|---|")
        for label, params in variants:
            # "cold": numba's JIT with an empty cache, the helper process that compiles the
            # path's far end beside it (pcground._kernels.prewarm) on; then without it
            runs = [("JIT", "cold", {"PCGROUND_AOT": "0"}), ("JIT", "warm", {"PCGROUND_AOT": "0"}),
                    ("JIT, no helper process", "cold", {"PCGROUND_AOT": "0",
                                                        "PCGROUND_PREWARM": "0"}),
                    ("compiled ahead", "empty", {"PCGROUND_AOT_DIR": lib})]
            with tempfile.TemporaryDirectory() as cache, \
                    tempfile.TemporaryDirectory() as empty, \
                    tempfile.TemporaryDirectory() as alone:
                for kern, state, extra in runs:
                    folder = (empty if state == "empty" else
                              alone if "PCGROUND_PREWARM" in extra else cache)
                    env = dict(os.environ, NUMBA_CACHE_DIR=folder, **extra)
                    r = _first_child(frame, params, env)
                    print(f"| {label} | {kern} | {state} | {r['import']:.2f} | {r['first']:.2f} | "
                          f"{r['import'] + r['first']:.2f} | {1e3 * r['second']:.1f} | "
                          f"{'yes' if r['numba'] else 'no'} | {'yes' if r['torch'] else 'no'} |",
                          flush=True)
    # where a cold call's time goes: numba's compile timers include waiting for its compiler
    # lock, so the kernels are compiled one after another here (the helper thread off), and
    # all of them here (no helper process)
    with tempfile.TemporaryDirectory() as cache:
        r = _first_child(frame, {}, dict(os.environ, NUMBA_CACHE_DIR=cache, PCGROUND_AOT="0",
                                         PCGROUND_PREWARM="0"), serial=True)
    print(f"cold JIT, the default, helper thread and helper process off (import + first "
          f"{r['import'] + r['first']:.2f} s): {compile_line(r['compile'])}")
    print("(targets: <= 1.5 s warm, <= 5 s cold)")


def _first_child(frame: Path, params: dict, env: dict, serial: bool = False) -> dict:
    """One fresh process timing ``import pcground`` and two ``segment_ground`` calls
    (``_FIRST``); ``serial``: with the helper thread off."""
    out = subprocess.run([sys.executable, "-c", _FIRST, str(frame), json.dumps(params),
                          str(Path(__file__).parent)] + (["serial"] if serial else []),
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--models", default=",".join(MODEL_NAMES[:3]))
    ap.add_argument("--part", default="accuracy,speed,stream,load,first-call",
                    help="comma-separated: accuracy, speed, stream, load, first-call")
    ap.add_argument("--isa", choices=("native", "avx2", "both"), default="both",
                    help="CPU class(es) to time: this CPU, AVX2-only (ISA limits), or both")
    ap.add_argument("--no-malloc-tuning", action="store_true",
                    help="time everything (Patchwork++ too) with glibc's allocator as it is "
                         "(PCGROUND_MALLOC_TUNING=0)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.no_malloc_tuning:
        os.environ["PCGROUND_MALLOC_TUNING"] = "0"
    from pcground.runtime import tune_malloc

    # before anything is timed: Patchwork++ runs in this process under the same allocator
    # settings as pcground's pipeline (every segmenter would apply them on construction)
    tuned = tune_malloc()
    models = args.models.split(",")
    parts = set(args.part.split(","))
    if not args.child:
        print(f"machine: {machine()}; CPU: {cpu_caps()}; malloc tuning (pcground.runtime."
              f"tune_malloc, for every row incl. Patchwork++): {'on' if tuned else 'off'}")
        if "accuracy" in parts:
            accuracy(models)
    timed = parts & {"speed", "stream", "load", "first-call"}
    if not timed:
        return
    run_native, want_avx2 = isa_halves(args.isa, args.child)
    if run_native:
        tag = "this CPU" if not args.child else CHILD_TAG
        frames = kitti_frames()
        clouds = [pcground.as_cloud(io.read_kitti_bin(p)) for p in frames[:4]]
        if parts & {"speed", "stream", "load"}:
            _kernels_ready(tag)
        if "speed" in parts:
            speed(models, clouds, args.repeat, tag)
        if "stream" in parts:
            stream(models, clouds, max(2, args.repeat // 2), tag)
        if "load" in parts:
            load(clouds, args.repeat, tag)
        if "first-call" in parts:
            first_call(frames[0], tag)
    if want_avx2:
        cmd = [sys.executable, __file__, "--child", "--part", ",".join(sorted(timed)),
               "--models", args.models, "--repeat", str(args.repeat)]
        sys.stdout.flush()
        subprocess.run(cmd, env=dict(os.environ, **AVX2_ENV), check=True)
    if not args.child:
        print(f"\n(run {time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
