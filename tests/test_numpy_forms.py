"""The numpy forms of the first call's largest kernels (pcground._numpy_forms): the kernels'
results bit for bit, and used only while the kernel helper compiles those kernels."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from pcground import _numpy_forms as nf
from pcground._kernels import prewarm
from pcground.autodetect import _hypothesis_table


def _bits(v):
    """A value's bytes, so that -0.0 / 0.0 and NaN payloads count as different."""
    a = np.asarray(v)
    return a.dtype.str, a.shape, a.tobytes()


def _same(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        if isinstance(w, float) or isinstance(g, float):
            assert _bits(np.float64(g)) == _bits(np.float64(w)), (g, w)
        elif isinstance(w, (int, np.integer)):
            assert int(g) == int(w) and not isinstance(g, float)
        else:
            assert _bits(g) == _bits(w), (g, w)


def test_atan2_f32_is_the_kernels():
    import numba

    from pcground._kernels.encoding import _atan2_f32

    @numba.njit
    def loop(y, x):
        out = np.empty(y.size, np.float32)
        for i in range(y.size):
            out[i] = _atan2_f32(y[i], x[i])
        return out

    rng = np.random.default_rng(0)
    n = 400_000
    y = (rng.normal(size=n) * rng.uniform(0, 100, n)).astype(np.float32)
    x = rng.normal(size=n).astype(np.float32)
    y[:500], x[250:750], x[1000:1500], y[2000:2500] = 0, 0, -0.0, -0.0
    x[3000:3500] = y[3000:3500]          # the diagonals: |y| == |x|
    x[4000:4500] = -y[4000:4500]
    assert _bits(nf.atan2_f32(y, x)) == _bits(loop(y, x))


def _planes(rng):
    """Samples as the detection fits them: planes tilted 0-14 deg with clutter, a few points
    on cell edges, repeated points, heights tied."""
    out = []
    for k, tilt in enumerate((0.0, 3.0, 8.0, 14.0, 2.0, 0.5)):
        n_pts = int(rng.integers(300, 7000))
        nrm = np.array([np.sin(np.radians(tilt)), 0.03 * (k % 3), np.cos(np.radians(tilt))])
        nrm /= np.linalg.norm(nrm)
        r = rng.uniform(2, 25, n_pts)
        if k == 4:
            r[: n_pts // 4] = np.round(r[: n_pts // 4] / 2.0) * 2.0   # on the radial edges
        az = rng.uniform(-np.pi, np.pi, n_pts)
        if k == 5:
            az[: n_pts // 4] = np.round(az[: n_pts // 4] / (np.pi / 8)) * (np.pi / 8)
        x, y = r * np.cos(az), r * np.sin(az)
        z = (-1.73 - nrm[0] * x - nrm[1] * y) / nrm[2] + rng.normal(0, 0.02, n_pts)
        z[: n_pts // 6] += rng.uniform(0.3, 2.5, n_pts // 6)
        if k == 3:
            z = np.round(z, 1)   # many tied heights
        p = np.c_[x, y, z]
        if k == 2:
            p[1::7] = p[::7][: p[1::7].shape[0]]   # repeated points
        out.append(np.ascontiguousarray(p, dtype=np.float64))
    return out


def test_plane_below_is_the_kernels():
    from pcground._kernels.mount import plane_below

    rng = np.random.default_rng(5)
    cos_max = float(np.cos(np.radians(20.0)))
    samples = _planes(rng)
    wall = np.c_[rng.uniform(-5, 5, 400), np.full(400, 6.0), rng.uniform(-3, 3, 400)]
    steep = np.c_[rng.uniform(-20, 20, (3000, 2))]
    steep = np.c_[steep, steep[:, 0]]                                # a 45 deg slope
    cases = [(p, seed, n_rad) for p in samples for seed in (0, 3) for n_rad in (12,)]
    cases += [(samples[0], 0, 4), (samples[1], 1, 24),
              (np.ascontiguousarray(samples[0][:2]), 0, 12),        # too few seeds: 1
              (np.ascontiguousarray(steep), 0, 12),                  # nothing within 20 deg: 2
              (np.ascontiguousarray(wall), 0, 12)]
    statuses = set()
    for p, seed, n_rad in cases:
        for rows in (n_rad * 16, 40):           # a table too short for the seeds: 3
            table = _hypothesis_table(seed, rows)
            args = (p, 2.0, 2.0, n_rad, 16, table, cos_max, 10)
            want = plane_below(*args)
            _same(nf.plane_below(*args), want)
            statuses.add(int(want[0]))
    assert statuses == {0, 1, 2, 3}


def test_plane_below_is_the_kernels_on_simulated_scans():
    from pcground import sim
    from pcground._kernels.mount import plane_below
    from pcground.autodetect import _plane_sample

    cos_max = float(np.cos(np.radians(20.0)))
    for k, sensor in enumerate(("HDL-64E", "VLP-16", "HDL-32E", "OS1-64")):
        cloud, _ = sim.scan(sim.scenes.urban(seed=k), sensor=sensor, seed=k)
        p = _plane_sample(cloud.xyz, cloud.valid)
        args = (p, 2.0, 2.0, 12, 16, _hypothesis_table(0, 192), cos_max, 10)
        want = plane_below(*args)
        assert want[0] == 0
        _same(nf.plane_below(*args), want)


def test_split_points_and_split_rows4_are_the_kernels():
    from pcground._kernels.cloud import split_points, split_rows4

    rng = np.random.default_rng(2)
    for k in range(8):
        a = rng.normal(scale=20, size=(int(rng.integers(1, 3000)), 4 + k % 2))
        a = a.astype(np.float32)
        bad = rng.random(a.shape) < 0.05
        a[bad] = rng.choice(np.float32([np.nan, np.inf, -np.inf, 0.0, -0.0]), bad.sum())
        a[rng.random(a.shape[0]) < 0.05, :3] = 0.0
        if k == 3:
            a[:, 3] = rng.choice(np.float32([0.0, -0.0, np.nan]), a.shape[0])   # top: +-0
        if k == 4:
            a[:, 3] = np.float32(np.nan)                                       # none finite
        if k == 5:
            a = a[::2]                                                          # strided
        _same(nf.split_points(a), split_points(a))
        if a.shape[1] == 4 and a.flags.c_contiguous:
            flat = a.reshape(-1)
            _same(nf.split_rows4(flat, flat.view(np.uint32)),
                  split_rows4(flat, flat.view(np.uint32)))
    # a largest intensity of zero is +0.0 in every form, whatever the zeros' signs and order
    for a in (np.float32([[1, 2, 3, -0.0], [1, 2, 3, 0.0]]), np.float32([[1, 2, 3, -0.0]])):
        flat = a.reshape(-1)
        for got in (nf.split_points(a), split_points(a), split_points(a[::-1]),
                    nf.split_points(a[::-1]), nf.split_rows4(flat, flat.view(np.uint32)),
                    split_rows4(flat, flat.view(np.uint32))):
            assert str(got[3]) == "0.0"
    with pytest.raises(ValueError, match="bit patterns"):
        split_rows4(flat, flat[:2].view(np.uint32))
    with pytest.raises(ValueError, match="bit patterns"):
        nf.split_rows4(flat, flat[:2].view(np.uint32))


def test_ring_medians_spread_is_the_kernels():
    from pcground._kernels.mount import ring_medians_spread

    rng = np.random.default_rng(4)
    none = np.zeros(0, np.float64)
    for k in range(12):
        m, n = int(rng.integers(0, 4000)), int(rng.integers(1, 70))
        el = rng.normal(scale=8, size=m)
        if k % 3 == 1:
            el = np.round(el, 1)                        # ties: even counts' middle pairs
        el[rng.random(m) < 0.05] = np.nan
        r = rng.integers(-2, n + 2, m)                  # ids outside [0, n) ignored
        ref = none if k % 2 else np.where(rng.random(n) < 0.2, np.nan, rng.normal(scale=8, size=n))
        for min_count in (3, 1, 0):
            want = ring_medians_spread(el.copy(), r, n, min_count, ref)
            _same(nf.ring_medians_spread(el.copy(), r, n, min_count, ref), want)
    # no finite deviation: inf; a remembered medians' array of the wrong length: an error
    _same(nf.ring_medians_spread(np.full(5, np.nan), np.zeros(5, np.int64), 2, 3, none),
          ring_medians_spread(np.full(5, np.nan), np.zeros(5, np.int64), 2, 3, none))
    for fn in (nf.ring_medians_spread, ring_medians_spread):
        with pytest.raises(ValueError, match="one per ring"):
            fn(np.zeros(4), np.zeros(4, np.int64), 3, 1, np.zeros(2))


def test_helper_compiles_only_while_a_helper_runs_and_the_kernel_is_cold(monkeypatch):
    from pcground._kernels import aot

    monkeypatch.setattr(aot, "_load", lambda: (None, {}, "off"))
    monkeypatch.setattr(aot, "_handles", {})
    monkeypatch.setattr(aot, "_held", set())
    monkeypatch.setattr(aot, "jit_cache_empty", lambda disp: True)
    monkeypatch.setattr(aot, "_compiling_now", lambda: False)

    class Cold:
        signatures: list = []

    monkeypatch.setattr(aot, "kernels", lambda module, name: Cold())
    for helper in (None, (lambda: False, None)):   # no helper here nor elsewhere
        monkeypatch.setattr(aot, "_helper", helper)
        assert aot.helper_compiles("mount", "plane_below") is False
        # another process's helper compiling into this cache folder: the numpy form
        monkeypatch.setattr(aot, "_compiling_now", lambda: True)
        assert aot.helper_compiles("mount", "plane_below") is True
        monkeypatch.setattr(aot, "_compiling_now", lambda: False)
    monkeypatch.setattr(aot, "_helper", (lambda: True, lambda m, n: None))
    assert aot.helper_compiles("mount", "plane_below") is True
    monkeypatch.setattr(aot, "kernels", lambda module, name: type("Held", (), {
        "signatures": ["a signature"]})())
    # this process holds the kernel: never the numpy form
    assert aot.helper_compiles("mount", "plane_below") is False
    # ... and remembers so: later calls do not list the dispatcher's overloads again
    assert aot._held == {(aot._target(), "mount", "plane_below")}

    def no_lookup(module, name):
        raise AssertionError("a held kernel looked up again")

    monkeypatch.setattr(aot, "kernels", no_lookup)
    assert aot.helper_compiles("mount", "plane_below") is False
    aot.reset()   # forgets it, with the kernels handed out
    assert not aot._held
    monkeypatch.setattr(aot, "kernels", lambda module, name: Cold())
    with aot.kernels_compiled():   # a warm-up: the kernels themselves, to record them
        with aot.kernels_compiled():
            assert aot.helper_compiles("mount", "plane_below") is False
        assert aot.helper_compiles("mount", "plane_below") is False
    assert aot.helper_compiles("mount", "plane_below") is True
    for cache in (False, None):   # in the cache already, or no telling: the kernel
        monkeypatch.setattr(aot, "jit_cache_empty", lambda disp, c=cache: c)
        assert aot.helper_compiles("mount", "plane_below") is False


def test_the_kernels_ask_the_helpers_mark_file():
    from pcground._kernels import aot

    assert aot._compiling_now is prewarm.compiling_now   # set when prewarm is imported


def test_compiling_now_reads_the_mark_file(tmp_path, monkeypatch):
    """A helper compiles now where the mark file names a kernel, is recent, and its writer
    lives: not where it is missing, empty, stale or left by a process that has gone."""
    import time

    mark = tmp_path / prewarm.MARK_NAME
    monkeypatch.setattr(prewarm, "_mark_path", lambda: str(mark))
    assert prewarm.compiling_now() is False                       # no mark
    prewarm._write_mark(str(mark), "mount.plane_below")
    assert prewarm.compiling_now() is True                        # this process wrote it
    assert prewarm._read_mark(str(mark)) == "mount.plane_below"
    old = time.time() - prewarm.MARK_STALE_S - 5
    os.utime(mark, (old, old))
    assert prewarm.compiling_now() is False                       # stale
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    mark.write_text(f"mount.plane_below\n{int(gone.stdout)}\n")
    assert prewarm.compiling_now() is False                       # its writer has ended
    mark.write_text("mount.plane_below\n")
    assert prewarm.compiling_now() is False                       # no writer named
    prewarm._write_mark(str(mark), None)
    assert prewarm.compiling_now() is False


def test_every_deferred_kernel_has_a_numpy_form():
    for module, name in prewarm.DEFERRED:
        assert callable(getattr(nf, name)), f"{module}.{name}"
    listed = {(m, n) for m, n, _ in prewarm.manifest()["cnn"]}
    assert prewarm.DEFERRED <= listed


@pytest.mark.skipif(os.cpu_count() is None or os.cpu_count() < 2,
                    reason="the kernel helper needs two cores")
def test_a_cold_first_call_uses_the_numpy_forms_and_gives_the_kernels_results(tmp_path):
    """A process with an empty numba cache: its first call compiles none of the deferred
    kernels and runs their numpy forms; the helper compiles them afterwards; a segmenter made
    then runs the kernels (loaded from the cache) and gives the same mask and scores."""
    env = dict(os.environ, PCGROUND_AOT="0", NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    for k in ("PCGROUND_PREWARM", "PCGROUND_KERNEL_THREADS", "NUMBA_CPU_NAME"):
        env.pop(k, None)
    code = textwrap.dedent("""
        import json, sys
        import numpy as np
        from numba.core import event
        import pcground
        from pcground import _numpy_forms as nf
        from pcground._kernels import aot, prewarm
        from pcground.warmup import first_call_scan

        compiled, used = [], []
        class L(event.Listener):
            def on_start(self, ev):
                f = ev.data["dispatcher"].py_func
                compiled.append((f.__module__.rsplit(".", 1)[1], f.__name__))
            def on_end(self, ev):
                pass
        event.register("numba:compile", L())
        for name in sorted({n for _, n in prewarm.DEFERRED}):
            fn = getattr(nf, name)
            setattr(nf, name, lambda *a, _f=fn, _n=name: used.append(_n) or _f(*a))
        points = first_call_scan()
        first = pcground.make_segmenter("cnn").segment(points)
        helper = prewarm._state["proc"] is not None
        first_compiled = list(compiled)
        if helper:
            prewarm._state["proc"].wait(timeout=600)
        compiled.clear()
        used_first = list(used)
        used.clear()
        again = pcground.make_segmenter("cnn").segment(points)
        print(json.dumps({
            "helper": helper, "used_first": sorted(set(used_first)), "used_again": used,
            "compiled_first": sorted(set(map(tuple, first_compiled))),
            "compiled_again": sorted(set(map(tuple, compiled))),
            "same_mask": bool(np.array_equal(first.mask, again.mask)),
            "same_score": first.score.tobytes() == again.score.tobytes(),
            "cold_after": [aot.jit_cache_empty(getattr(__import__(
                "pcground._kernels." + m, fromlist=[n]), n)) for m, n in prewarm.DEFERRED]}))
    """)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["helper"], "no kernel helper started"
    deferred = {tuple(d) for d in prewarm.DEFERRED}
    assert not deferred & {tuple(c) for c in out["compiled_first"]}, out["compiled_first"]
    assert set(out["used_first"]) == {n for _, n in deferred}
    # the helper compiled them into the cache: the next segmenter loads, runs the kernels
    assert out["cold_after"] == [False] * len(deferred)
    assert out["used_again"] == [] and out["compiled_again"] == []
    assert out["same_mask"] and out["same_score"]


def test_near_sample_is_the_kernels():
    from pcground._kernels.mount import near_sample

    rng = np.random.default_rng(8)
    for _ in range(6):
        n = int(rng.integers(0, 5000))
        xyz = (rng.normal(scale=15, size=(n, 3))).astype(np.float32)
        valid = rng.random(n) < 0.9
        for step, r_min, r_max in ((1, 2.0, 25.0), (7, 0.1, 9.3), (0, 3.3, 3.3), (13, 30, 1)):
            _same([nf.near_sample(xyz, valid, step, r_min, r_max)],
                  [near_sample(xyz, valid, step, r_min, r_max)])


def test_wrap_rings_is_the_kernels():
    from pcground import sim
    from pcground._kernels.rings import wrap_rings

    rng = np.random.default_rng(9)
    clouds = []
    for k, sensor in enumerate(("HDL-64E", "VLP-16", "OS1-64")):
        c, _ = sim.scan(sim.scenes.urban(seed=k), sensor=sensor, seed=k)
        clouds.append((c.xyz, c.valid))
    xyz = rng.normal(size=(3000, 3)).astype(np.float32)
    xyz[::50] = 0.0                                   # points at the origin: s == 0
    clouds += [(xyz, rng.random(3000) < 0.8), (xyz[:0], np.zeros(0, bool)),
               (xyz[:1], np.ones(1, bool))]
    for xyz, valid in clouds:
        xyz, valid = np.ascontiguousarray(xyz), np.ascontiguousarray(valid)
        for ref in (0.0, 1.3, -2.9):
            for table, n_beams in ((np.zeros(0, np.int64), 0), (np.arange(80) - 3, 64),
                                   (np.arange(5)[::-1].copy(), 4)):
                args = (xyz, valid, float(np.cos(ref)), float(np.sin(ref)), table, n_beams)
                _same(nf.wrap_rings(*args), wrap_rings(*args))


def _encoding_inputs():
    """Clouds for the encoding's forms: simulated scans of three sensors with their rings,
    and random points with NaN / inf coordinates, rings outside the image, points on column
    edges (x or y zero, the +-180 deg seam) and an empty cloud."""
    from pcground import sim
    from pcground.rings import rings_of
    from pcground.sensors import get_sensor

    out = []
    for k, sensor in enumerate(("HDL-64E", "VLP-16", "OS1-64")):
        c, _ = sim.scan(sim.scenes.urban(seed=k), sensor=sensor, seed=k)
        prof = get_sensor(sensor)
        out.append((c.xyz, c.intensity, rings_of(c, prof), np.ascontiguousarray(c.valid),
                    prof.n_beams))
    rng = np.random.default_rng(12)
    n = 4000
    xyz = rng.normal(scale=20, size=(n, 3)).astype(np.float32)
    xyz[::37, 0] = 0.0                                      # on a column edge
    xyz[::41, 1] = 0.0
    xyz[::43, 1] = -0.0                                     # the seam from both sides
    xyz[::47, 0] = -np.abs(xyz[::47, 0])
    bad = rng.random(xyz.shape) < 0.02
    xyz[bad] = rng.choice(np.float32([np.nan, np.inf, -np.inf]), bad.sum())
    rings = rng.integers(-3, 20, n).astype(np.int32)        # some outside [0, 16)
    inten = rng.uniform(0, 1, n).astype(np.float32)
    out.append((xyz, inten, rings, rng.random(n) < 0.9, 16))
    out.append((xyz[:0], inten[:0], rings[:0], np.zeros(0, bool), 16))
    return out


def test_the_encodings_forms_are_the_kernels():
    from pcground._kernels.encoding import azimuth_positions, bin_points

    for xyz, inten, rings, valid, n_rings in _encoding_inputs():
        for columns in (360, 512, 2048, 7, 1):
            pos = azimuth_positions(xyz, columns)
            _same(nf.azimuth_positions(xyz, columns), pos)
            want = bin_points(xyz, inten, rings, valid, n_rings, columns, *pos)
            assert (want[0] >= 0).any() or not xyz.size
            _same(nf.bin_points(xyz, inten, rings, valid, n_rings, columns, *pos), want)
            _finish_both(want[1], want[2], n_rings, columns)
    with pytest.raises(ValueError, match="another number of points"):
        nf.bin_points(xyz, inten, rings, valid, 16, 360, np.zeros(3, np.float32),
                      np.zeros(3))


def _finish_both(sums, counts, n_rings, columns, height_norm=3.0):
    from pcground._kernels.encoding import finish_image

    out, valid = np.empty((3, n_rings, columns), np.float32), np.empty((n_rings, columns), bool)
    out2 = np.full((3, n_rings, columns), 9.0, np.float32)
    valid2 = np.ones((n_rings, columns), bool)
    finish_image(sums, counts, height_norm, out, valid)
    nf.finish_image(sums, counts, height_norm, out2, valid2)
    assert _bits(out) == _bits(out2) and _bits(valid) == _bits(valid2)


def test_finish_image_is_the_kernels_on_sparse_images():
    """Bins filled at random: full rings, rings of one filled bin, gaps over the seam, rings
    without a bin (above, between and below filled ones), an image without a point, ranges
    below the log's floor."""
    rng = np.random.default_rng(13)
    for k in range(40):
        n_rings, columns = int(rng.integers(1, 20)), int(rng.integers(1, 50))
        nb = n_rings * columns
        counts = np.where(rng.random(nb) < rng.uniform(0, 1), rng.integers(1, 9, nb), 0)
        counts = counts.astype(np.int32).reshape(n_rings, columns)
        if k % 5 == 1 and n_rings > 2:
            counts[rng.integers(0, n_rings, n_rings // 2)] = 0     # whole rings empty
        if k % 5 == 2:
            counts[:] = 0
            counts[rng.integers(0, n_rings), rng.integers(0, columns)] = 3   # one bin
        if k % 5 == 3:
            counts[0] = 0
            counts[-1] = 0
        counts = counts.ravel()
        sums = np.empty((nb, 3))
        sums[:, 0] = rng.normal(size=nb) * counts
        sums[:, 1] = rng.uniform(0, 90, nb) * counts
        sums[:, 1][::7] = 1e-9                                   # below the floor
        sums[:, 2] = rng.uniform(0, 1, nb) * counts
        _finish_both(sums, counts, n_rings, columns, float(rng.uniform(0.5, 4)))
    _finish_both(np.zeros((0, 3)), np.zeros(0, np.int32), 0, 0)


def test_finish_images_form_is_not_handed_out_with_svml(monkeypatch):
    """Where numba uses SVML, a kernel's loop may call vectorised logs that round otherwise:
    kernel_or_form hands out the kernel itself for the forms of SCALAR_LIBM."""
    import pcground._kernels as K
    from pcground._kernels import aot

    monkeypatch.setattr(aot, "helper_compiles", lambda module, name: True)
    assert K.kernel_or_form("encoding", "finish_image") is nf.finish_image
    assert K.kernel_or_form("encoding", "bin_points") is nf.bin_points
    monkeypatch.setattr(K, "_svml", lambda: True)
    assert K.kernel_or_form("encoding", "finish_image") is K.kernels("encoding",
                                                                     "finish_image")
    assert K.kernel_or_form("encoding", "bin_points") is nf.bin_points


def test_assign_cells_is_the_kernels():
    import pcground._kernels as K
    from pcground import sim
    from pcground._kernels import refine as refine_kernels
    from pcground._kernels.refine import assign_cells
    from pcground.cnn.inference import REFINE_R_EDGES, REFINE_SECTORS

    rng = np.random.default_rng(14)
    clouds = [sim.scan(sim.scenes.urban(seed=k), sensor=s, seed=k)[0].xyz
              for k, s in enumerate(("HDL-64E", "VLP-16"))]
    xyz = rng.normal(scale=40, size=(5000, 3)).astype(np.float32)
    xyz[::31, :2] = 0.0                                  # on the axis: d2 == 0
    xyz[::37, 0] = -0.0
    xyz[::41, 1] = -0.0
    xyz[::43, 0] = 4.0                                   # on a radial edge
    xyz[::43, 1] = 0.0
    xyz[::47, 0] = 1e-30                                 # d2 underflows to 0
    xyz[::47, 1] = 0.0
    bad = rng.random(xyz.shape) < 0.02
    xyz[bad] = rng.choice(np.float32([np.nan, np.inf, -np.inf]), bad.sum())
    clouds += [xyz, xyz[:0], xyz[:1]]
    # the kernel works in blocks of points: a last block short by one, full, and one point over
    blk = refine_kernels._CELL_BLOCK
    clouds += [xyz[:blk - 1], xyz[:blk], xyz[:blk + 1], xyz[:2 * blk + 1]]
    for edges, sectors in ((np.asarray(REFINE_R_EDGES, np.float64), REFINE_SECTORS),
                           (np.array([-2.0, 0.0, 4.0, 4.0, 9.5, 30.0]), 7),
                           (np.array([1.0, 2.0]), 1)):
        for x in clouds:
            x = np.ascontiguousarray(x)
            _same(nf.assign_cells(x, edges, sectors), assign_cells(x, edges, sectors))
    # the kernel the pipeline calls: compiled ahead where a library is in use (pycc compiles
    # the exported kernel with its own flags; the block callee keeps numba's numpy error
    # model, so a point on the axis divides by zero without an exception)
    in_use = K.kernels("refine", "assign_cells")
    edges = np.asarray(REFINE_R_EDGES, np.float64)
    for x in clouds[2:]:
        x = np.ascontiguousarray(x)
        _same(nf.assign_cells(x, edges, REFINE_SECTORS), in_use(x, edges, REFINE_SECTORS))


def test_steep_bins_is_the_kernels():
    from pcground._kernels.refine import steep_bins

    rng = np.random.default_rng(15)
    found = 0
    for _ in range(30):
        n_rows, cols = int(rng.integers(1, 40)), int(rng.integers(1, 60))
        data = np.zeros((3, n_rows, cols), np.float32)
        # heights with steps: walls between flat stretches, some above the threshold
        data[0] = (rng.normal(size=(n_rows, cols)).cumsum(axis=0) / 3).astype(np.float32)
        dist = rng.uniform(1, 60, (n_rows, cols))
        dist[rng.random((n_rows, cols)) < 0.2] = dist.max()         # runs away from the sensor
        valid = rng.random((n_rows, cols)) < rng.uniform(0.3, 1)
        args = (data, dist, valid, 3.0, float(np.tan(np.radians(rng.uniform(20, 80)))),
                float(rng.choice([0.0, 0.1, 0.3])), int(rng.integers(1, 4)))
        want_p = rng.random((n_rows, cols)).astype(np.float32)
        got_p = want_p.copy()
        want = steep_bins(*args, want_p)
        found += int(want.sum())
        got = nf.steep_bins(*args, got_p)
        assert _bits(got) == _bits(want) and _bits(got_p) == _bits(want_p)
        none = np.zeros((0, 0), np.float32)
        assert _bits(nf.steep_bins(*args, none)) == _bits(steep_bins(*args, none))
    assert found > 50   # the images have steep bins to find
    with pytest.raises(ValueError, match="probabilities' shape"):
        nf.steep_bins(data, dist, valid, 3.0, 1.0, 0.1, 2, np.zeros((1, 1), np.float32))
    with pytest.raises(ValueError, match="ranges' shape"):
        nf.steep_bins(data, dist[:0], valid, 3.0, 1.0, 0.1, 2, np.zeros((0, 0), np.float32))
