"""The kernels compiled ahead of time (pcground._kernels.aot): the same results as the JIT, no
numba in a fresh process, a guard that sends every other argument type to the JIT, and a
library that is refused whenever it may not be the current code for this CPU."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pcground._kernels import aot

from conftest import toolchain_missing

pytestmark = pytest.mark.skipif(toolchain_missing() is not None,
                                reason=f"numba's pycc cannot build a library: "
                                       f"{toolchain_missing()}")


@pytest.fixture
def isolated(monkeypatch):
    """Forget the process's loaded library before and after a test that changes the setting."""
    aot.reset()
    yield monkeypatch
    monkeypatch.undo()
    aot.reset()


@pytest.fixture(scope="session")
def full_library(tmp_path_factory):
    """A folder with a current library of every kernel the built-in methods use: the user's
    own where it is current (``make setup`` builds it), else one built here (~40 s)."""
    aot.reset()
    st = aot.status()
    if st["used"] and st["target"] == "host":
        return Path(st["folder"])
    from pcground.warmup import compile_ahead

    folder = tmp_path_factory.mktemp("aot")
    compile_ahead(folder=str(folder))
    aot.reset()
    return folder


def _use(monkeypatch, folder: Path) -> None:
    monkeypatch.setenv("PCGROUND_AOT_DIR", str(folder))
    monkeypatch.delenv("PCGROUND_AOT", raising=False)
    monkeypatch.delenv("NUMBA_CPU_NAME", raising=False)
    aot.reset()


def test_fresh_process_segments_without_numba_and_matches_the_jit(full_library, tmp_path,
                                                                  urban_scan, isolated):
    cloud, _ = urban_scan
    bare = np.c_[cloud.xyz, cloud.intensity].astype(np.float32)  # no ring field: detection too
    np.save(tmp_path / "scan.npy", bare)
    code = textwrap.dedent("""
        import sys, numpy as np, pcground
        pts = np.load(sys.argv[1])
        out = {}
        for method in ("cnn", "polar_grid", "mrf"):
            r = pcground.segment_ground(pts, method=method)
            out[method + "_mask"], out[method + "_score"] = r.mask, r.score
        np.savez(sys.argv[2], **out)
        from pcground._kernels import aot
        print(aot.status()["used"], "numba" in sys.modules)
    """)
    env = dict(os.environ, PCGROUND_AOT_DIR=str(full_library),
               NUMBA_CACHE_DIR=str(tmp_path / "empty-cache"))
    env.pop("PCGROUND_AOT", None)
    env.pop("NUMBA_CPU_NAME", None)
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "scan.npy"),
                          str(tmp_path / "out.npz")], env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split()[-2:] == ["True", "False"], res.stdout  # compiled used, no numba
    got = np.load(tmp_path / "out.npz")
    isolated.setenv("PCGROUND_AOT", "0")
    aot.reset()
    import pcground

    for method in ("cnn", "polar_grid", "mrf"):
        r = pcground.segment_ground(bare, method=method)
        np.testing.assert_array_equal(got[method + "_mask"], r.mask, err_msg=method)
        np.testing.assert_array_equal(got[method + "_score"], r.score, err_msg=method)


def test_compiled_handles_are_used_and_equal_the_jit(full_library, isolated, urban_scan):
    _use(isolated, full_library)
    assert aot.status()["used"]
    bin_points = aot.kernels("encoding", "bin_points")
    assert isinstance(bin_points, aot._Kernel) and bin_points._compiled
    cloud, _ = urban_scan
    xyz = np.ascontiguousarray(cloud.xyz, np.float32)
    inten = np.ascontiguousarray(cloud.intensity, np.float32)
    rings = np.ascontiguousarray(cloud.ring, np.int32)
    valid = np.ones(len(xyz), bool)
    azimuth = aot.kernels("encoding", "azimuth_positions")
    assert isinstance(azimuth, aot._Kernel) and azimuth._compiled
    pos, rng = azimuth(xyz, 360)
    for a, b in zip((pos, rng), azimuth.jit(xyz, 360)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(bin_points(xyz, inten, rings, valid, 64, 360, pos, rng),
                    bin_points.jit(xyz, inten, rings, valid, 64, 360, pos, rng)):
        np.testing.assert_array_equal(a, b)


def test_guard_sends_every_other_argument_type_to_the_jit(isolated):
    calls = []

    def compiled(*args):
        calls.append(args)
        return "compiled"

    params = (("f4", 1, "C", True), ("i4", 1, "C", False), "f4")
    k = aot._Kernel("encoding", "backproject_1", [(params, compiled)])
    pred = np.arange(6, dtype=np.float32)
    pred_ro = pred.copy()
    pred_ro.flags.writeable = False
    index = np.array([0, 5, -1, 9], np.int32)
    # misaligned float32 values (a view at an odd byte offset of a buffer)
    buf = np.zeros(pred.nbytes + 1, np.uint8)
    pred_odd = buf[1:].view(np.float32)
    pred_odd[:] = pred
    assert not pred_odd.flags.aligned
    ro_index = index.copy()
    ro_index.flags.writeable = False                         # read-only into a writable param
    expect = np.array([0, 5, -1, -1], np.float32)
    cases = [
        (pred.astype(np.float64), index, np.float32(-1)),   # dtype
        (pred[::2], np.array([0, 2, -1], np.int32), np.float32(-1)),  # strided: layout A
        (pred, index.astype(np.int64), np.float32(-1)),     # index dtype
        (pred, index, -1.0),                                # Python float is float64
        (pred, ro_index, np.float32(-1)),
        (pred_odd, index, np.float32(-1)),
    ]
    # twice over, in turn with fitting calls: the second round takes the entries kept per
    # argument keys, which must route alike
    for rnd in range(2):
        assert k(pred, index, np.float32(-1)) == "compiled"  # writable into a read-only param
        assert k(pred_ro, index, np.float32(-1)) == "compiled"
        for args in cases:
            out = k(*args)
            assert not isinstance(out, str), (rnd, args)
            if args[0].shape[0] == 3:
                np.testing.assert_array_equal(out, [0, 4, -1])
            else:
                np.testing.assert_array_equal(out, expect)
            assert k(pred, index, np.float32(-1)) == "compiled"
        assert len(calls) == 2 * (rnd + 1) + len(cases) * (rnd + 1)


def test_argument_keys():
    a = np.zeros((4, 3), np.float32)
    assert aot._argkey(a) == ("f4", 2, "C", False)
    assert aot._argkey(np.asfortranarray(a)) == ("f4", 2, "F", False)
    assert aot._argkey(a[:, :2]) == ("f4", 2, "A", False)
    assert aot._argkey(a.astype(">f4")) is None
    assert aot._argkey(np.zeros(3, "U2")) is None
    assert aot._argkey(True) == "b1" and aot._argkey(np.bool_(False)) == "b1"
    assert aot._argkey(3) == "i8" and aot._argkey(2 ** 70) is None
    assert aot._argkey(2 ** 63 - 1) == aot._argkey(-(2 ** 63)) == "i8"
    assert aot._argkey(2 ** 63) is None and aot._argkey(-(2 ** 63) - 1) is None
    assert aot._argkey(1.5) == "f8" and aot._argkey(np.float32(1)) == "f4"
    assert aot._argkey(np.int32(1)) == "i4" and aot._argkey("x") is None
    assert aot._fits(("f4", 2, "A", False), ["f4", 2, "A", False])
    assert aot._fits(("f4", 2, "C", False), ["f4", 2, "A", True])
    assert not aot._fits(("f4", 2, "A", False), ["f4", 2, "C", False])
    assert not aot._fits(("f4", 1, "C", False), ["f4", 2, "C", False])
    assert not aot._fits(None, "f8") and not aot._fits("i8", "f8")


def test_type_keys_of_exportable_signatures():
    """A signature is exported with the keys of its numba types; a callee's specialisation
    for a constant argument (a literal type, e.g. ``near_sample(..., 1, ...)`` called from
    another kernel) is no entry point and is left out (its build once failed on it)."""
    from numba import types

    assert aot._type_key(types.float32[:, ::1]) == ["f4", 2, "C", False]
    assert aot._type_key(types.int64) == "i8" and aot._type_key(types.boolean) == "b1"
    assert aot._type_key(types.literal(1)) is None
    assert aot._type_key(types.unicode_type) is None


def _copy_library(src: Path, dst: Path) -> dict:
    rec = json.loads((src / "_pcground_kernels_host.json").read_text())
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src / rec["library"], dst / rec["library"])
    return rec


def _write(dst: Path, rec: dict) -> None:
    (dst / "_pcground_kernels_host.json").write_text(json.dumps(rec))


@pytest.mark.parametrize("change, reason", [
    (lambda r: r.update(sources="0" * 64), "kernel sources changed"),
    (lambda r: r.update(numpy="0.0.1"), "numpy 0.0.1"),
    (lambda r: r.update(cpu_flags=["sse2"]), "another CPU"),
    (lambda r: r.update(format=99), "unknown record format"),
    (lambda r: r.update(library="../elsewhere.so"), "library file missing"),
    (lambda r: r.update(library="nothing-here.so"), "library file missing"),
])
def test_a_library_that_may_not_be_current_is_refused(full_library, tmp_path, isolated, change,
                                                      reason, caplog):
    rec = _copy_library(full_library, tmp_path)
    change(rec)
    _write(tmp_path, rec)
    _use(isolated, tmp_path)
    with caplog.at_level("WARNING", logger="pcground._kernels.aot"):
        st = aot.status()
        aot.status()
    assert not st["used"] and reason in st["reason"], st
    # a library that was built but cannot be used is said once, with the way out
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and reason in warned[0] and "pcground warmup --aot" in warned[0]
    k = aot.kernels("encoding", "backproject_1")
    assert not isinstance(k, aot._Kernel)  # the JIT dispatcher itself
    np.testing.assert_array_equal(
        k(np.arange(3, dtype=np.float32), np.array([2, -1], np.int32), np.float32(0)), [2, 0])


def test_missing_unreadable_disabled_or_other_target(full_library, tmp_path, isolated, caplog):
    _use(isolated, tmp_path / "none")
    with caplog.at_level("DEBUG", logger="pcground._kernels.aot"):
        assert "no compiled library" in aot.status()["reason"]
    # no library at all is the JIT's ordinary state: logged, not warned
    assert [r.levelname for r in caplog.records] == ["DEBUG"]
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "_pcground_kernels_host.json").write_text("{not json")
    _use(isolated, tmp_path / "bad")
    assert "unreadable record" in aot.status()["reason"]
    _use(isolated, full_library)
    assert aot.status()["used"]
    isolated.setenv("PCGROUND_AOT", "0")
    aot.reset()
    assert aot.status() == {**aot.status(), "used": False, "reason": "PCGROUND_AOT=0"}
    isolated.delenv("PCGROUND_AOT")
    isolated.setenv("NUMBA_CPU_NAME", "haswell")  # each target has its own library
    aot.reset()
    st = aot.status()
    assert st["target"] == "haswell" and not st["used"] and "no compiled library" in st["reason"]


@pytest.mark.filterwarnings("ignore::numba.NumbaPendingDeprecationWarning")
def test_build_is_atomic_replaces_the_old_library_and_restores_pycc(tmp_path, isolated):
    import numba.core.compiler
    import numba.pycc.compiler

    from pcground._kernels import lzf

    raw = (np.arange(3000) % 7).astype(np.uint8)
    packed = np.empty(len(raw) + len(raw) // 32 + 16, np.uint8)
    n = lzf.lzf_compress(raw, packed)             # the JIT's signatures: what gets compiled
    back = np.empty(len(raw), np.uint8)
    lzf.lzf_decompress(packed[:n], back)
    first = aot.build(tmp_path, modules=("lzf",))
    assert numba.pycc.compiler.Flags is numba.core.compiler.Flags
    assert first["signatures"] >= 2 and Path(first["library"]).is_file()
    rec = json.loads(Path(first["record"]).read_text())
    assert {e["name"] for e in rec["exports"]} == {"lzf_compress", "lzf_decompress"}
    assert rec["sources"] == aot.source_digest() and rec["target"] == "host"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".build-")]
    _use(isolated, tmp_path)
    comp, dec = aot.kernels("lzf", "lzf_compress", "lzf_decompress")
    assert isinstance(comp, aot._Kernel) and comp._compiled
    packed2 = np.empty_like(packed)
    assert comp(raw, packed2) == n and np.array_equal(packed2[:n], packed[:n])
    back2 = np.empty_like(back)
    assert dec(packed2[:n], back2) == len(raw) and np.array_equal(back2, raw)
    # a kernel of a module that was not compiled: imports its JIT only when called
    other = aot.kernels("encoding", "backproject_1")
    assert isinstance(other, aot._Kernel) and not other._compiled
    second = aot.build(tmp_path, modules=("lzf",))
    assert second["library"] != first["library"]
    assert not Path(first["library"]).exists() and Path(second["library"]).is_file()


def test_ready_says_whether_a_call_would_compile(isolated):
    """ready(): a library in use answers by its entries' fit to the arguments (without
    numba); numba's JIT by the signatures it holds in this process or in its cache."""
    params = (("f4", 2, "C", False), "i8")
    handle = aot._Kernel("mount", "near_sample", [(params, lambda *a: None)])
    isolated.setattr(aot, "kernels", lambda module, name: handle)
    a = np.zeros((8, 4), np.float32)
    ro = a.copy()
    ro.flags.writeable = False
    assert aot.ready("mount", "near_sample", a, 3)
    assert not aot.ready("mount", "near_sample", a.astype(np.float64), 3)
    assert not aot.ready("mount", "near_sample", a[::2], 3)   # strided: layout A
    assert not aot.ready("mount", "near_sample", ro, 3)
    assert not aot.ready("mount", "near_sample", a, 3.0)

    class Dispatcher:
        signatures: list = []

    disp = Dispatcher()
    isolated.setattr(aot, "kernels", lambda module, name: disp)
    cold = {"mount": True}
    isolated.setattr(aot, "jit_cache_empty", lambda d: cold["mount"])
    assert not aot.ready("mount", "near_sample", a, 3)   # nothing compiled, nothing cached
    cold["mount"] = False
    assert not aot.ready("mount", "near_sample", a, 3)   # decided once per process
    aot.reset()
    assert aot.ready("mount", "near_sample", a, 3)       # in numba's cache on disk
    aot.reset()
    disp.signatures = ["(array(float32, 2d, C), int64)"]
    cold["mount"] = True
    assert aot.ready("mount", "near_sample", a, 3)       # compiled in this process
