"""Helpers shared by the benchmark scripts: data discovery, Patchwork++ reference timing."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PCGROUND_DATA", ROOT.parent / "shared" / "data"))


def kitti_frames() -> list[Path]:
    """The real HDL-64E KITTI frames (.bin, float32 x 4) in the shared data folder."""
    frames = sorted((DATA / "semantickitti").glob("*.bin"))
    frames += sorted((DATA / "kitti_unlabeled").glob("*.bin"))
    frames += sorted((DATA / "kitti_unlabeled" / "raw_bin").glob("*.bin"))
    if not frames:
        sys.exit(f"no KITTI frames under {DATA}; set PCGROUND_DATA to the shared data folder")
    return frames


#: The environment of a child process that times this CPU as an AVX2-only one: oneDNN (torch's
#: convolutions, OpenVINO's CPU plugin), ATen and the numba kernels limited to AVX2.
AVX2_ENV = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2",
            "NUMBA_CPU_NAME": "haswell"}


#: How a child process of :data:`AVX2_ENV` names its half of a run.
CHILD_TAG = "AVX2-only (ISA-limited child)"


def isa_halves(isa: str, child: bool) -> tuple[bool, bool]:
    """(time here, start an AVX2-only child) for ``--isa`` ``native`` / ``avx2`` / ``both``:
    a child times itself only, and a CPU that is of the AVX2 class already needs no child."""
    from pcground.runtime import cpu_info

    here = isa in ("native", "both") or child
    avx2 = isa in ("avx2", "both") and not child
    if avx2 and cpu_info().effective_isa == "AVX2":
        return True, False
    return here, avx2


def median_ms(fn, repeat: int) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``repeat`` calls (after one warm-up)."""
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return float(np.median(ts))


def patchworkpp_ms(points: np.ndarray, repeat: int) -> float:
    """Median ms of Patchwork++ (pypatchworkpp, default parameters, fresh instance per call as
    for unrelated frames) on one (N, 4) float32 frame."""
    import pypatchworkpp

    params = pypatchworkpp.Parameters()
    params.verbose = False
    pts = np.ascontiguousarray(points, dtype=np.float32)

    def run():
        pw = pypatchworkpp.patchworkpp(params)
        pw.estimateGround(pts)
        pw.getGroundIndices()

    return median_ms(run, repeat)


def machine() -> str:
    import platform

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, " \
           f"Python {platform.python_version()}"


def cpu_caps() -> str:
    """The CPU's vector capabilities that decide kernel choice (AVX2, AVX-512, AMX) and any
    ISA limit set in the environment (:func:`pcground.runtime.cpu_info`)."""
    from pcground.runtime import cpu_info

    return cpu_info().describe()


def cached_labels(path: Path, label) -> np.ndarray:
    """Labels cached as ``path`` (.npy): loaded when there, else ``label()`` and saved
    atomically (a job that stops half-way leaves no truncated file and resumes)."""
    from pcground.io import atomic_open

    if path.is_file():
        return np.load(path)
    labels = label()
    with atomic_open(path) as fh:
        np.save(fh, labels)
    return labels
