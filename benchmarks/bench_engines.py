"""The inference engines the CPU-speed issue names as levers, on the shipped nets, in one run.

Run: ``python benchmarks/bench_engines.py [--models L04-conv-dec,...] [--repeat 60]
[--isa both]`` (``pip install -r benchmarks/requirements.txt``; the OpenVINO rows where
``openvino`` is installed, ``pip install openvino``: it is no dependency of pcground).

For every net, the network alone at batch 1 on the range image of a real KITTI frame (the one
the pipeline encodes; ``../shared/data``), as median ms and as a ratio to Patchwork++ timed in
the same process, and the largest difference of each engine's log-odds from onnxruntime's:

* onnxruntime as the pipeline runs it (pcground's default engine, ``backend="auto"``; its
  default graph optimisation level, printed), and with the basic graph optimisations only;
* OpenVINO's CPU plugin, compiled from the same ONNX file, with the f32 and the bf16
  precision hint (latency hint, one stream);
* torch: the nets' inference form (:mod:`pcground.cnn.fastnet`, channels-last: the torch
  backend's fp32 engine), ``torch.jit.freeze`` of its trace, and ``torch.compile``
  (inductor; its compile time printed).

Every engine gets the usable cores (:func:`pcground.runtime.available_cores`) as threads.
``--isa`` as in ``bench_cnn.py``: ``both`` runs again in a child process as an AVX2-only CPU
(``ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2``, which OpenVINO's CPU plugin, built on
oneDNN, reads too). A row whose outputs differ from onnxruntime's by more than 1e-3 in fp32 is
marked WRONG. The whole pipeline's figures come from ``bench_cnn.py``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _common import (
    AVX2_ENV,
    CHILD_TAG,
    cpu_caps,
    isa_halves,
    kitti_frames,
    machine,
    median_ms,
    patchworkpp_ms,
)

WEIGHTS = Path(__file__).resolve().parents[1] / "pcground" / "cnn" / "weights"
#: Largest difference of an fp32 engine's log-odds from onnxruntime's that is not marked WRONG.
FP32_TOLERANCE = 1e-3


def _range_image(model: str, frame: np.ndarray) -> np.ndarray:
    """The float32 (1, C, R, W) batch the pipeline hands ``model``'s engine for ``frame``."""
    import pcground

    seg = pcground.make_segmenter("cnn", model=model, backend="onnxruntime")
    got = {}
    cls = type(seg.engine)
    call = cls.__call__

    def grab(self, batch):
        got["x"] = np.array(batch, dtype=np.float32)
        return call(self, batch)

    cls.__call__ = grab
    try:
        seg.segment(frame)
    finally:
        cls.__call__ = call
    return got["x"]


def _onnxruntime(onnx: bytes, threads: int, level=None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "1")
    so.add_session_config_entry("session.force_spinning_stop", "1")
    if level is not None:
        so.graph_optimization_level = level
    sess = ort.InferenceSession(onnx, so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return lambda x: sess.run(None, {name: x})[0]


def _rows(model: str, x: np.ndarray, threads: int, repeat: int) -> list[tuple[str, float, str]]:
    """(engine, ms, difference from onnxruntime) of every engine for ``model``."""
    import onnxruntime as ort

    onnx = (WEIGHTS / f"{model}.onnx").read_bytes()
    default = ort.SessionOptions().graph_optimization_level
    pipeline = _onnxruntime(onnx, threads)
    ref = pipeline(x)
    rows = []

    def add(label: str, fn, out, fp32: bool = True) -> None:
        for _ in range(5):   # the first calls of a session are slower
            fn()
        ms = median_ms(fn, repeat)
        if out is None:
            rows.append((label, ms, "-"))
            return
        diff = float(np.max(np.abs(np.asarray(out, dtype=np.float64) - ref)))
        mark = " WRONG" if fp32 and not diff <= FP32_TOLERANCE else ""
        rows.append((label, ms, f"{diff:.1e}{mark}"))

    add(f"onnxruntime ({default.name}: the pipeline's engine)", lambda: pipeline(x), ref)
    basic = _onnxruntime(onnx, threads, ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)
    add("onnxruntime, basic graph optimisations only", lambda: basic(x), basic(x))
    try:
        import openvino as ov
    except ImportError:
        rows.append(("OpenVINO: not installed (pip install openvino)", float("nan"), "-"))
    else:
        core = ov.Core()
        version = ov.__version__.split("-")[0]
        for prec in ("f32", "bf16"):
            label = f"OpenVINO {version}, {prec} precision hint"
            try:
                req = core.compile_model(str(WEIGHTS / f"{model}.onnx"), "CPU", {
                    "INFERENCE_PRECISION_HINT": prec, "PERFORMANCE_HINT": "LATENCY",
                    "NUM_STREAMS": 1, "INFERENCE_NUM_THREADS": threads}).create_infer_request()
                req.infer({0: x})
            except Exception as exc:  # noqa: BLE001 - a plugin that cannot run it: say so
                rows.append((f"{label}: fails ({type(exc).__name__}: "
                             f"{str(exc).strip().splitlines()[-1][:80]})", float("nan"), "-"))
                continue
            add(label, lambda req=req: req.infer({0: x}),
                req.get_output_tensor(0).data.copy(), fp32=prec == "f32")
    import warnings

    import torch

    import pcground

    # the inference form's sizes are constants of a trace, by design (as in its ONNX export)
    warnings.simplefilter("ignore", torch.jit.TracerWarning)
    torch.set_num_threads(threads)
    fast = pcground.make_segmenter("cnn", model=model, backend="torch",
                                   precision="fp32").engine._fast
    xt = torch.from_numpy(x).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        add("torch, the inference form (the torch backend's fp32)", lambda: fast(xt),
            fast(xt).numpy())
    with torch.no_grad():
        frozen = torch.jit.freeze(torch.jit.trace(fast.eval(), xt, check_trace=False))
        frozen(xt)
        add("torch.jit.freeze of its trace", lambda: frozen(xt), frozen(xt).numpy())
        try:
            t0 = time.perf_counter()
            compiled = torch.compile(fast)
            compiled(xt)
            took = time.perf_counter() - t0
        except Exception as exc:  # noqa: BLE001 - no compiler, an unsupported op: say so
            rows.append((f"torch.compile: fails ({type(exc).__name__})", float("nan"), "-"))
        else:
            add(f"torch.compile (inductor; compiled in {took:.0f} s)", lambda: compiled(xt),
                compiled(xt).numpy())
    return rows


def run(models: list[str], repeat: int, tag: str) -> None:
    from pcground import io
    from pcground.runtime import available_cores

    frame = io.read_kitti_bin(kitti_frames()[0])
    threads = available_cores()
    pw = patchworkpp_ms(frame, max(4, repeat // 8))
    print(f"\n## engines ({tag}): {cpu_caps()}; {threads} threads each; Patchwork++ "
          f"{pw:.2f} ms/frame (same process)")
    for model in models:
        x = _range_image(model, frame)
        print(f"\n{model}, network alone at batch 1 ({tuple(x.shape)} float32), median of "
              f"{repeat}:\n\n| engine | ms | x Patchwork++ | largest difference from "
              "onnxruntime's log-odds |\n|---|---:|---:|---|")
        for label, ms, diff in _rows(model, x, threads, repeat):
            if np.isnan(ms):   # not run: the label says why
                print(f"| {label} | - | - | - |")
            else:
                print(f"| {label} | {ms:.2f} | {ms / pw:.3f}x | {diff} |")
        sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="L04-conv-dec,L03+deconv-inc,L05+deconv")
    ap.add_argument("--repeat", type=int, default=60)
    ap.add_argument("--isa", choices=("native", "avx2", "both"), default="both")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    from pcground.runtime import tune_malloc

    tune_malloc()   # as bench_cnn.py: Patchwork++ under the same allocator settings
    models = args.models.split(",")
    if not args.child:
        print(f"machine: {machine()}")
    run_native, want_avx2 = isa_halves(args.isa, args.child)
    if run_native:
        run(models, args.repeat, CHILD_TAG if args.child else "this CPU")
    if want_avx2:
        sys.stdout.flush()
        subprocess.run([sys.executable, __file__, "--child", "--models", args.models,
                        "--repeat", str(args.repeat)], env=dict(os.environ, **AVX2_ENV),
                       check=True)
    if not args.child:
        print(f"\n(run {time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
