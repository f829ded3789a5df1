"""Shared fixtures: the real-data folder (skipped when absent) and small synthetic scans."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DATA = Path(os.environ.get("PCGROUND_DATA", _DEFAULT))


def data_path(*parts: str) -> Path:
    """Path inside the real-data folder; skips the test with a reason when it is absent."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} (set PCGROUND_DATA to ../shared/data)")
    return p


def toolchain_missing() -> str | None:
    """Why numba's pycc cannot build an extension module here (no C compiler, no Python
    headers), or None."""
    import shutil
    import sysconfig

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        return "no C compiler"
    if not (Path(sysconfig.get_paths()["include"]) / "Python.h").is_file():
        return "no Python headers (Python.h)"
    return None


@pytest.fixture(scope="session")
def urban_scan():
    from pcground import sim

    return sim.scan(sim.scenes.urban(seed=3), sensor="HDL-64E", seed=3)


@pytest.fixture
def small_cloud():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-20, 20, (300, 2)), rng.normal(-1.73, 0.02, 300)]
    wall = np.c_[np.full(100, 8.0), rng.uniform(-3, 3, 100), rng.uniform(-1.2, 1.5, 100)]
    xyz = np.vstack([ground, wall]).astype(np.float32)
    inten = rng.uniform(0, 1, len(xyz)).astype(np.float32)
    return np.c_[xyz, inten].astype(np.float32)


def patchworkpp_mask(pts):
    """Ground mask of a direct pypatchworkpp call (default parameters, fresh instance)."""
    pypatchworkpp = pytest.importorskip("pypatchworkpp")
    params = pypatchworkpp.Parameters()
    params.verbose = False
    pw = pypatchworkpp.patchworkpp(params)
    pw.estimateGround(np.ascontiguousarray(pts, dtype=np.float32))
    mask = np.zeros(len(pts), bool)
    mask[np.asarray(pw.getGroundIndices(), dtype=np.int64)] = True
    return mask


@pytest.fixture
def two_free_cores(monkeypatch):
    """A machine with two cores, both free (the helper-thread decisions made deterministic)."""
    from pcground import runtime

    monkeypatch.setattr(runtime, "available_cores", lambda: 2)
    monkeypatch.setitem(runtime._pool_state, "policy", runtime.ThreadPolicy(2))
    monkeypatch.delitem(runtime._pool_state, "cores", raising=False)
    monkeypatch.delitem(runtime._pool_state, "cap", raising=False)
    monkeypatch.setitem(runtime._pool_state, "after_idle", False)
    monkeypatch.delenv(runtime.KERNEL_THREADS_ENV, raising=False)
    yield runtime
    runtime.set_kernel_threads(None)
