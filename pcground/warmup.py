"""Compile the numba kernels ahead of the first real call.

A fresh install has an empty kernel cache (``~/.cache/pcground/numba``, or
``NUMBA_CACHE_DIR``): the first segmentation of each method then compiles its kernels (several
seconds). :func:`warmup` runs every built-in method whose packages are installed once on a
small simulated scan (and the readers' kernels on small inputs), so the cache is filled and
later processes start warm. ``pcground warmup`` runs it from the command line.

:func:`compile_ahead` (``pcground warmup --aot``, run by ``make setup``) then compiles the
kernels ahead of time into an extension module (:mod:`pcground._kernels.aot`): later
processes neither compile nor import numba.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

log = logging.getLogger(__name__)

__all__ = ["warmup", "compile_ahead", "WARMUP_METHODS", "record_first_call", "first_call_scan"]

#: The methods whose kernels :func:`warmup` compiles by default (the classical baselines and
#: the CNN's whole pipeline: ring recovery, encoding, back-projection, refinement).
WARMUP_METHODS = ("cnn", "height", "polar_grid", "ring_breakpoint", "range_diff", "mrf")


def warmup(methods: Sequence[str] | None = None, *, backend: str | None = None) -> dict:
    """Run each method once on a small simulated scan with numba's JIT (also where a library
    compiled ahead exists); return seconds per method.

    Parameters
    ----------
    methods : sequence of str, optional
        Registered method names (default :data:`WARMUP_METHODS`).
    backend : str, optional
        ``backend`` for the ``cnn`` method (default: its own default).

    Returns
    -------
    dict
        ``{name: seconds}``; the readers' kernels (PCD LZF) under ``"io"``; with the default
        methods also ``"other"`` (the annotation tool's flood, ring recovery with the sensor
        given, the per-column fill, multi-channel back-projection, polar_grid's square grid).

    Raises
    ------
    ValueError
        An unknown method (the message lists the valid ones).
    """
    from ._kernels.aot import jit_only, kernels_compiled

    # numba's own kernels, also where a compiled-ahead library exists, and never a numpy form
    # beside a kernel helper: every kernel of the path compiled here and recorded
    with jit_only(), kernels_compiled():
        return _warmup(methods, backend)


def _warmup(methods: Sequence[str] | None, backend: str | None) -> dict:
    import numpy as np

    from .methods import make_segmenter

    names = tuple(methods) if methods is not None else WARMUP_METHODS
    from .cloud import as_cloud

    cloud, points = _scan()
    # the same scan without its ring field (points): the ring-recovery kernels run too
    bare = as_cloud(points)
    # ... and in no scan order (no ring structure: the detection's elevation-histogram path)
    order = np.random.default_rng(0).permutation(len(bare.xyz))
    shuffled = as_cloud(points[order])
    # the input boundary's other kernel path: x, y, z as a strided view (copied, then checked)
    as_cloud(points[:, :3])
    # the detection's plane fit from the raw rows (autodetect.start_plane_fit, a segmenter's
    # later frames): run here, since a helper thread starts it only where a core is free
    from .autodetect import _fit_rows

    _fit_rows(points)
    out: dict[str, float] = {}
    for name in names:
        params = {"backend": backend} if name == "cnn" and backend else {}
        t = time.perf_counter()
        seg = make_segmenter(name, **params)
        # bare twice: its second frame takes the tracked sensor's path (SetupTracker)
        for c in (cloud, bare, bare, shuffled):
            seg.segment(c)
        out[name] = time.perf_counter() - t
        log.info("warmup %s: %.2f s", name, out[name])
    t = time.perf_counter()
    from ._kernels import kernels
    lzf_compress, lzf_decompress = kernels("lzf", "lzf_compress", "lzf_decompress")

    raw = (np.arange(4096) % 251).astype(np.uint8)
    packed = np.empty(len(raw) + len(raw) // 32 + 16, np.uint8)
    n = lzf_compress(raw, packed)
    back = np.empty(len(raw), np.uint8)
    if lzf_decompress(packed[:n], back) != len(raw) or not np.array_equal(back, raw):
        raise RuntimeError("LZF round trip failed during warmup")
    out["io"] = time.perf_counter() - t
    if methods is None:  # kernels that the methods' defaults do not call
        t = time.perf_counter()
        _other_paths(cloud, bare)
        out["other"] = time.perf_counter() - t
    return out


def _other_paths(cloud, bare) -> None:
    """The annotation tool's flood, ring recovery with the sensor given, the CNN's per-column
    fill, multi-channel back-projection and polar_grid's square grid (Asvadi et al.)."""
    import numpy as np

    from .annotate import FloodIndex, flood
    from .cnn.inference import encode_frame
    from .encoding import backproject
    from .methods import make_segmenter
    from .rings import rings_of

    idx = FloodIndex(cloud)
    flood(cloud, [int(np.argmin(cloud.xyz[:, 2]))], index=idx)
    rings_of(bare, "HDL-64E")
    img = encode_frame(cloud, columns=360, n_rings=64, sensor="HDL-64E", fill="column")
    backproject(np.zeros((2,) + tuple(img.shape), np.float32), img)
    make_segmenter("polar_grid", variant="asvadi").segment(cloud)


def compile_ahead(methods: Sequence[str] | None = None, *, backend: str | None = None,
                  folder: str | None = None) -> dict:
    """Warm the JIT up (:func:`warmup`), then compile every kernel signature it used ahead of
    time into one extension module (:func:`pcground._kernels.aot.build`).

    Later processes on this CPU then call the compiled kernels without compiling or importing
    numba (a fresh process's first ``segment_ground`` in well under a second with
    ``backend="onnxruntime"``, measured in docs/speed.md).

    Parameters
    ----------
    methods, backend
        As for :func:`warmup`.
    folder : str, optional
        Where the library goes (default ``PCGROUND_AOT_DIR``, else the per-user cache
        ``~/.cache/pcground/aot``).

    Returns
    -------
    dict
        :func:`pcground._kernels.aot.build`'s result (``library``, ``signatures``, ``skipped``,
        ``warmup``: seconds per method, ``seconds``).

    Raises
    ------
    RuntimeError
        No C compiler, or numba without its ahead-of-time compiler.
    """
    from ._kernels import aot

    return aot.build(folder, warm=lambda: warmup(methods, backend=backend))


# --------------------------------------------------------- the helper process's kernel list
_FIRST_CALL_SCAN = ("sim.scenes.urban(seed=0), HDL-64E, seed 0: x, y, z, intensity as float32 "
                    "(N, 4)")


def _scan():
    """The warm-up's simulated scan: the :class:`~pcground.Cloud` (ring field included) and
    its x, y, z, intensity as float32 (N, 4), as a KITTI ``.bin`` holds them."""
    import numpy as np

    from . import sim

    cloud, _ = sim.scan(sim.scenes.urban(seed=0), sensor="HDL-64E", seed=0)
    return cloud, np.c_[cloud.xyz, cloud.intensity].astype(np.float32)


def first_call_scan():
    """The simulated scan :func:`record_first_call` runs the methods on (the warm-up's, as
    :func:`warmup` runs it without its ring field): (N, 4) float32 (x, y, z in metres,
    intensity), as a KITTI ``.bin`` holds it."""
    return _scan()[1]


def _record_one(method: str, scan: str) -> list:
    """Run ``method`` once on the scan saved in ``scan`` (``.npy``) and list the kernels
    Python called that numba compiled, in order (run with an empty cache and the thread cap
    at 1; the scan is made in another process, so that no kernel of the simulator's is
    compiled here first)."""
    import numpy as np
    from numba.core import event

    from ._kernels.aot import _type_key
    from .methods import make_segmenter

    points = np.load(scan)
    seen: list = []
    depth = [0]

    class _Listener(event.Listener):
        def on_start(self, ev):
            if depth[0] == 0:
                func = ev.data["dispatcher"].py_func
                mod = func.__module__ or ""
                if mod.startswith("pcground._kernels."):
                    entry = [mod.rsplit(".", 1)[1], func.__name__,
                             [_type_key(t) for t in ev.data["args"]]]
                    if entry not in seen and None not in entry[2]:
                        seen.append(entry)
            depth[0] += 1

        def on_end(self, ev):
            depth[0] -= 1

    listener = _Listener()
    event.register("numba:compile", listener)
    try:
        make_segmenter(method).segment(points)
    finally:
        event.unregister("numba:compile", listener)
    return seen


def record_first_call(methods: Sequence[str] | None = None, path: str | None = None) -> dict:
    """Write the kernel list of :mod:`pcground._kernels.prewarm` again: each method (default
    :data:`WARMUP_METHODS`) run once on :func:`first_call_scan` in a fresh process with an
    empty numba cache (``PCGROUND_AOT=0``, one kernel thread), its kernels in the order it
    compiled them. Written atomically to ``path`` (default the package's
    ``_kernels/first_call.json``); returns the data written."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import numpy as np

    from ._kernels import prewarm
    from .io._atomic import atomic_write_text

    target = Path(path) if path is not None else prewarm.MANIFEST
    out: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        scan = os.path.join(tmp, "scan.npy")
        np.save(scan, first_call_scan())
        for method in methods or WARMUP_METHODS:
            env = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(tmp, f"cache-{method}"),
                       PCGROUND_AOT="0", PCGROUND_KERNEL_THREADS="1", **{prewarm.ENV: "0"})
            res = subprocess.run([sys.executable, "-m", "pcground.warmup", "--record-one",
                                  method, scan], env=env, check=True, capture_output=True,
                                 text=True)
            out[method] = json.loads(res.stdout.strip().splitlines()[-1])
    data = {"format": prewarm.FORMAT, "scan": _FIRST_CALL_SCAN,
            "made_by": "python -m pcground.warmup --record-first-call", "methods": out}
    atomic_write_text(target, json.dumps(data, indent=1) + "\n")
    prewarm._forget_manifest()
    return data


def _main(argv: Sequence[str] | None = None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m pcground.warmup",
                                 description="maintainers' tools of the kernel warm-up "
                                             "(users: pcground warmup)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--record-first-call", action="store_true",
                   help="write pcground/_kernels/first_call.json again")
    g.add_argument("--record-one", nargs=2, metavar=("METHOD", "SCAN"),
                   help=argparse.SUPPRESS)
    ap.add_argument("--methods", help="comma-separated methods (default: the warm-up's)")
    args = ap.parse_args(argv)
    if args.record_one:
        print(json.dumps(_record_one(*args.record_one)))
    else:
        data = record_first_call(args.methods.split(",") if args.methods else None)
        for method, entries in data["methods"].items():
            print(f"{method}: {len(entries)} kernels")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(_main())
