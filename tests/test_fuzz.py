"""Property-based tests: hostile clouds through ``as_cloud`` and every method, mutated files
through every reader.

What is asserted: the call returns a result of length N in input order, or raises
``ValueError`` / ``TypeError`` (``FormatError`` for files, naming the file); reading a file
allocates at most a bounded multiple of its size. Example counts are bounded so the suite
stays within CI time (profile ``ci``); ``make fuzz`` runs the ``fuzz`` profile (many more
examples). See docs/reliability.md.
"""

from __future__ import annotations

import os
import tracemalloc

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import pcground  # noqa: E402
from pcground import io, sim  # noqa: E402

settings.register_profile("ci", max_examples=25, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow,
                                                 HealthCheck.function_scoped_fixture])
settings.register_profile("fuzz", max_examples=int(os.environ.get("PCGROUND_FUZZ_EXAMPLES",
                                                                  "2000")),
                          deadline=None, suppress_health_check=list(HealthCheck))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

SPECIAL = [0.0, -0.0, np.nan, np.inf, -np.inf, 1e-30, -1e-30, 1e30, -1e30, 3.4e38, 1.73, -1.73]
floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                   st.sampled_from(SPECIAL), st.floats(-120, 120, width=32))


@st.composite
def point_arrays(draw, max_n: int = 300):
    """(N, 3..5) arrays of any real dtype with NaN / inf / huge / tiny / duplicate values."""
    n = draw(st.integers(0, max_n))
    cols = draw(st.sampled_from([3, 4, 5]))
    base = draw(st.sampled_from(["ground", "random"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if base == "ground":
        a = np.c_[rng.uniform(-40, 40, (n, 2)), rng.normal(-1.73, 0.3, n)]
    else:
        a = rng.normal(0, 30, (n, 3))
    extra = [rng.uniform(0, draw(st.sampled_from([1.0, 255.0, 65535.0, 1e6])), n)]
    extra.append(rng.integers(0, draw(st.sampled_from([1, 16, 64, 128, 2000])), n))
    a = np.column_stack([a] + extra[: cols - 3]) if cols > 3 else a
    for _ in range(draw(st.integers(0, 6))):  # plant special values anywhere
        if n:
            a[draw(st.integers(0, n - 1)), draw(st.integers(0, cols - 1))] = draw(floats)
    if n and draw(st.booleans()):
        a[: n // 2] = a[0]  # duplicate points
    dtype = draw(st.sampled_from([np.float32, np.float64, np.int32, np.int16]))
    with np.errstate(invalid="ignore", over="ignore"):
        if np.dtype(dtype).kind == "i":
            a = np.nan_to_num(a, nan=0, posinf=0, neginf=0)
            a = np.clip(a, np.iinfo(dtype).min, np.iinfo(dtype).max)
        return a.astype(dtype)


@st.composite
def structured_clouds(draw, max_n: int = 200):
    n = draw(st.integers(0, max_n))
    names = draw(st.permutations(["x", "y", "z", "intensity", "ring", "t", "reflectivity"]))
    keep = [f for f in names if f in "xyz" or draw(st.booleans())]
    types = {f: draw(st.sampled_from(["<f4", ">f4", "<f8", "<u2", "<i4", "u1"])) for f in keep}
    a = np.zeros(n, dtype=[(f, types[f]) for f in keep])
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    for f in keep:
        with np.errstate(invalid="ignore", over="ignore"):
            a[f] = rng.uniform(-50, 50, n) if a.dtype[f].kind == "f" else rng.integers(0, 70, n)
    return a


def _check_result(res, n: int) -> None:
    assert res.mask.shape == (n,) and res.mask.dtype == bool
    assert res.score.shape == (n,) and res.valid.shape == (n,)
    assert np.isfinite(res.score).all() and not res.mask[~res.valid].any()


@given(point_arrays())
def test_as_cloud_on_hostile_arrays(a):
    try:
        c = pcground.as_cloud(a)
    except (ValueError, TypeError) as err:
        assert str(err)
        return
    assert len(c) == a.shape[0] and c.xyz.dtype == np.float32
    finite = np.isfinite(a[:, :3].astype(np.float64)).all(axis=1)
    assert not c.valid[~finite].any()
    if c.intensity is not None:
        fin = np.isfinite(c.intensity)
        assert (c.intensity[fin] <= 1.0 + 1e-6).all() or c.meta.get("intensity_scale", 1) > 1


@given(structured_clouds())
def test_as_cloud_on_structured_arrays(a):
    try:
        c = pcground.as_cloud(a)
    except (ValueError, TypeError) as err:
        assert str(err)
        return
    assert len(c) == a.shape[0]


METHODS = [m for m in pcground.list_methods() if m != "linefit"] + ["linefit"]


@pytest.mark.parametrize("method", METHODS)
@given(a=st.one_of(point_arrays(max_n=400), structured_clouds()))
def test_every_method_on_hostile_clouds(method, a):
    if method not in pcground.list_methods():
        pytest.skip(f"{method} not installed")
    seg = _segmenter(method)
    try:
        res = seg.segment(a)
    except (ValueError, TypeError) as err:
        assert str(err)  # a clear refusal (e.g. ring ids the CNN weights do not cover)
        return
    _check_result(res, a.shape[0])


_SEGMENTERS: dict = {}


def _segmenter(method):
    if method not in _SEGMENTERS:
        params = {"model": "L03+deconv-inc"} if method == "cnn" else {}
        _SEGMENTERS[method] = pcground.make_segmenter(method, **params)
    return _SEGMENTERS[method]


# --- readers over mutated files --------------------------------------------------------------

@pytest.fixture(scope="module")
def seed_files(tmp_path_factory):
    """One small real-format file of every kind, from a simulated scan."""
    d = tmp_path_factory.mktemp("seeds")
    cloud, _ = sim.scan(sim.scenes.flat(seed=2), sensor="VLP-16", seed=2)
    c = cloud.subset(np.arange(0, len(cloud), 40))
    pts = c.to_numpy(("intensity",))
    files = [io.write_kitti_bin(d / "a.bin", pts)]
    struct = np.zeros(len(c), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                     ("intensity", "u1"), ("ring", "<u2")])
    for k, f in enumerate("xyz"):
        struct[f] = c.xyz[:, k]
    struct["intensity"] = (c.intensity * 255).astype(np.uint8)
    struct["ring"] = c.ring
    for kind in ("ascii", "binary", "binary_compressed"):
        files.append(io.write_pcd(d / f"{kind}.pcd", struct, data=kind))
    files.append(io.write_ply(d / "b.ply", struct, binary=True))
    files.append(io.write_ply(d / "t.ply", struct, binary=False))
    np.save(d / "n.npy", pts)
    files.append(d / "n.npy")
    text = "\n".join(" ".join(f"{v:.4f}" for v in row) for row in pts[:200]) + "\n"
    (d / "t.xyz").write_text("# x y z intensity\n" + text)
    files.append(d / "t.xyz")
    (d / "n.txt").write_text("x,y,z,intensity\n" + text.replace(" ", ","))
    files.append(d / "n.txt")
    try:
        import laspy

        las = laspy.create(point_format=3, file_version="1.2")
        las.x, las.y, las.z = (c.xyz[:, k].astype(np.float64) for k in range(3))
        las.intensity = (c.intensity * 255).astype(np.uint16)
        las.write(d / "l.las")
        files.append(d / "l.las")
    except ImportError:  # pragma: no cover - laspy is a test dependency here
        pass
    n = len(c)
    lab = np.where(np.arange(n) % 3 == 0, 40, 10).astype(np.uint32)
    gts = [io.write_label(d / "a.label", lab), io.write_ann(d / "a.bin.ann", lab == 40),
           io.write_labels(d / "a.gt.npy", (lab == 40).astype(np.int8))]
    return files, gts, n


@st.composite
def mutations(draw, data: bytes):
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "header", "delete", "number"]))
        if not b:
            break
        i = draw(st.integers(0, len(b) - 1))
        if op == "flip":
            b[i] = draw(st.integers(0, 255))
        elif op == "truncate":
            del b[i:]
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del b[i:i + draw(st.integers(1, 64))]
        elif op == "header":  # rewrite one header line of a text header
            head_end = max(b.find(b"DATA"), b.find(b"end_header"), 0)
            if head_end:
                j = draw(st.integers(0, head_end))
                e = b.find(b"\n", j)
                e = e if e >= 0 else len(b)
                words = [b"WIDTH", b"POINTS", b"HEIGHT", b"SIZE", b"COUNT", b"format", b"element",
                         b"property", b"TYPE", b"FIELDS", b"VIEWPOINT", b""]
                val = draw(st.sampled_from([b"", b"-1", b"0", b"99999999999", b"x", b"1e9",
                                            b"ascii", b"4 4", b"vertex -3", b"float"]))
                b[j:e] = draw(st.sampled_from(words)) + b" " + val
        elif op == "number":  # swap a decimal number for an extreme one
            b[i:i] = draw(st.sampled_from([b"300", b"-5", b"nan", b"1e400", b"-0", b"2147483648"]))
    return bytes(b)


def _read(path, n):
    name = path.name
    if name.endswith((".label", ".ann", ".gt.npy")):
        return io.read_ground_truth(path, n)
    return io.read_cloud(path)


@pytest.mark.parametrize("index", range(13))
@given(data=st.data())
def test_readers_on_mutated_files(seed_files, tmp_path_factory, index, data):
    files, gts, n = seed_files
    every = files + gts
    if index >= len(every):
        pytest.skip("an optional reader is not installed")
    src = every[index]
    mutated = data.draw(mutations(src.read_bytes()))
    d = tmp_path_factory.mktemp("mut")
    p = d / src.name
    p.write_bytes(mutated)
    tracemalloc.start()
    try:
        got = _read(p, n)
    except (ValueError, FileNotFoundError) as err:  # FormatError is a ValueError
        assert str(p) in str(err) or "ground-truth" in str(err), str(err)
        return
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak <= 64 * max(len(mutated), 1) + (32 << 20)
    assert len(got) >= 0
