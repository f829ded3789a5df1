import numpy as np
import pytest

import pcground
from pcground import as_cloud


def test_shapes_and_columns():
    a = np.arange(20, dtype=np.float64).reshape(4, 5)
    a[:, 4] = [0, 1, 2, 63]
    c = as_cloud(a)
    assert c.xyz.dtype == np.float32 and c.xyz.shape == (4, 3) and c.xyz.flags.c_contiguous
    # intensities up to 255 are 8-bit: brought to [0, 1] at the input boundary
    np.testing.assert_allclose(c.intensity, a[:, 3].astype(np.float32) / 255, rtol=1e-6)
    assert c.meta["intensity_scale"] == 255.0
    raw = as_cloud(a, normalize_intensity=False)
    np.testing.assert_array_equal(raw.intensity, a[:, 3].astype(np.float32))
    np.testing.assert_array_equal(c.ring, [0, 1, 2, 63])
    assert as_cloud(a[:, :3]).intensity is None
    assert as_cloud(a[:, :4]).ring is None


def test_zero_copy_and_no_mutation():
    a = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    before = a.copy()
    c = as_cloud(a)
    assert np.shares_memory(c.xyz, a)
    assert not c.xyz.flags.writeable
    assert a.flags.writeable  # the caller's array is untouched
    np.testing.assert_array_equal(a, before)


@pytest.mark.parametrize("bad", [np.zeros((5, 2)), np.zeros((5, 6)), np.zeros((2, 3, 3)),
                                 np.zeros(7)])
def test_bad_shapes(bad):
    with pytest.raises(ValueError, match="shape"):
        as_cloud(bad)


def test_bad_dtype_and_type():
    with pytest.raises(ValueError, match="dtype"):
        as_cloud(np.array([["a", "b", "c"]]))
    with pytest.raises(TypeError, match="cannot make a point cloud"):
        as_cloud({"x": 1})


def test_attribute_validation():
    xyz = np.ones((3, 3), np.float32)
    with pytest.raises(ValueError, match="'ring' has shape"):
        as_cloud(xyz, ring=[1, 2])
    with pytest.raises(ValueError, match="ring"):
        as_cloud(xyz, ring=[0, -1, 2])
    with pytest.raises(ValueError, match="NaN"):
        as_cloud(xyz, ring=[0.0, np.nan, 2.0])
    with pytest.raises(ValueError, match="whole numbers"):
        as_cloud(xyz, ring=[0.5, 1, 2])
    assert as_cloud(xyz, intensity=np.ones((3, 1))).intensity.shape == (3,)


def test_nonfinite_and_zero_rows_are_invalid_but_kept():
    a = np.array([[1, 2, 3], [np.nan, 0, 0], [np.inf, 1, 1], [0, 0, 0], [4, 5, 6]], np.float32)
    c = as_cloud(a)
    assert len(c) == 5
    np.testing.assert_array_equal(c.valid, [True, False, False, False, True])


@pytest.mark.parametrize("columns", [3, 4, 5])
def test_large_clouds_take_the_kernel_path_with_the_same_result(columns):
    """From KERNEL_POINTS on, the copy and the validity check are numba kernels (x, y, z,
    intensity and the check in one pass for (N, 4) / (N, 5) float32): the same coordinates,
    intensities, rings and invalid rows (NaN / inf coordinates, all-zero rows, NaN / inf
    intensity) as the numpy path on small clouds."""
    from pcground.cloud import KERNEL_POINTS

    rng = np.random.default_rng(0)
    a = rng.normal(size=(KERNEL_POINTS + 7, columns)).astype(np.float32)
    if columns == 5:
        a[:, 4] = np.arange(len(a)) % 64
    bad = {5: (0, np.nan), 6: (1, np.inf), 7: (2, -np.inf)}
    for row, (col, v) in bad.items():
        a[row, col] = v
    a[8, :3] = 0
    if columns >= 4:
        a[9, 3] = np.nan
        a[10, 3] = np.inf
    big = as_cloud(a)
    assert big.xyz.flags.c_contiguous and big.xyz.dtype == np.float32
    np.testing.assert_array_equal(big.xyz, a[:, :3])
    small = [as_cloud(a[i:i + 1000], normalize_intensity=False)
             for i in range(0, len(a), 1000)]
    np.testing.assert_array_equal(big.valid, np.concatenate([c.valid for c in small]))
    want = {5, 6, 7, 8} | ({9, 10} if columns >= 4 else set())
    assert set(np.flatnonzero(~big.valid)) == want
    if columns >= 4:
        raw = as_cloud(a, normalize_intensity=False)
        np.testing.assert_array_equal(raw.intensity, np.concatenate([c.intensity for c in small]))
        scale = big.meta["intensity_scale"]
        assert scale == 255.0  # the largest finite value is a few units: the 8-bit rule
        np.testing.assert_array_equal(big.intensity, a[:, 3] / np.float32(scale))
        assert not (big.xyz.flags.writeable or big.valid.flags.writeable
                    or big.intensity.flags.writeable)
    if columns == 5:
        np.testing.assert_array_equal(big.ring, np.concatenate([c.ring for c in small]))
        assert big.ring.dtype == np.int32
        override = as_cloud(a, ring=np.zeros(len(a), np.int32))  # an explicit ring wins
        assert not override.ring.any()
        a[3, 4] = -1
        with pytest.raises(ValueError, match="'ring'"):
            as_cloud(a)


def test_split_rows4_is_split_points_bit_for_bit():
    """The vectorised pass over a C-contiguous (N, 4) array (bit tests, an order key for the
    largest intensity) gives what the scalar pass over any strides gives: copies, valid rows
    (NaN, +-inf, all-zero rows of either sign, subnormals) and the largest finite intensity
    (-inf where none, +0.0 where it is zero)."""
    from pcground._kernels.cloud import split_points, split_rows4

    rng = np.random.default_rng(11)
    specials = np.float32([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-45, -1e-45, 3e38, -3e38])
    for k in range(60):
        a = rng.normal(scale=30, size=(int(rng.integers(0, 2000)), 4)).astype(np.float32)
        bad = rng.random(a.shape) < 0.15
        a[bad] = rng.choice(specials, bad.sum())
        if k % 4 == 1:
            a[:, 3] = rng.choice(np.float32([0.0, -0.0, np.nan, -np.inf, np.inf]), len(a))
        if k % 4 == 2:
            a[:, 3] = -np.abs(a[:, 3])
        want = split_points(a)
        flat = a.reshape(-1)
        got = split_rows4(flat, flat.view(np.uint32))
        for g, w in zip(got[:3], want[:3]):
            assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes()
        assert str(got[3]) == str(want[3]) and isinstance(got[3], float)
        finite = a[:, 3][np.isfinite(a[:, 3])]
        assert got[3] == (finite.max() if finite.size else -np.inf)


def test_strided_and_contiguous_inputs_give_the_same_cloud():
    """A strided (N, 4) view takes the scalar pass, its contiguous copy the vectorised one:
    the same cloud."""
    from pcground.cloud import KERNEL_POINTS

    rng = np.random.default_rng(3)
    wide = rng.normal(scale=20, size=(KERNEL_POINTS + 5, 6)).astype(np.float32)
    wide[::9, 1] = np.nan
    wide[::13, :3] = 0
    wide[:, 3] = rng.uniform(0, 200, len(wide))
    view = wide[:, :4]
    assert not view.flags.c_contiguous
    one, two = as_cloud(view), as_cloud(np.ascontiguousarray(view))
    for name in ("xyz", "valid", "intensity"):
        assert getattr(one, name).tobytes() == getattr(two, name).tobytes(), name
    assert one.meta["intensity_scale"] == two.meta["intensity_scale"] == 255.0


@pytest.mark.parametrize("case", ["unit", "8bit", "16bit", "tiny", "nan", "inf", "all_nan",
                                  "minus_inf", "zeros", "negative"])
def test_kernel_path_intensity_scale_is_the_rule_s(case):
    """The kernel path takes the intensity's largest finite value from its copy pass; the
    scale (and the intensities) are those of :func:`intensity_scale` on the column itself,
    NaN / inf values and all-non-finite columns included."""
    from pcground.cloud import KERNEL_POINTS, intensity_scale

    rng = np.random.default_rng(5)
    a = rng.normal(size=(KERNEL_POINTS + 3, 4)).astype(np.float32)
    v = {"unit": rng.uniform(0, 0.97, len(a)), "8bit": rng.uniform(0, 250, len(a)),
         "16bit": rng.uniform(0, 40000, len(a)), "tiny": rng.uniform(0, 0.012, len(a)),
         "nan": rng.uniform(0, 200, len(a)), "inf": rng.uniform(0, 200, len(a)),
         "all_nan": np.full(len(a), np.nan), "minus_inf": np.full(len(a), -np.inf),
         "zeros": np.zeros(len(a)), "negative": rng.uniform(-3, -1, len(a))}[case]
    a[:, 3] = v
    if case == "nan":
        a[::7, 3] = np.nan
        a[3, 3] = 70000.0   # the largest finite value decides, past the NaN rows
    if case == "inf":
        a[::5, 3] = np.inf
    c = as_cloud(a)
    want = intensity_scale(a[:, 3])
    assert c.meta.get("intensity_scale", 1.0) == want
    np.testing.assert_array_equal(c.intensity, a[:, 3] if want == 1.0
                                  else a[:, 3] / np.float32(want))


def test_empty():
    c = as_cloud(np.zeros((0, 4), np.float32))
    assert len(c) == 0 and c.intensity.shape == (0,)
    assert len(as_cloud(np.zeros(0))) == 0


def test_structured_aliases():
    dt = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("remission", "f4"), ("laser_id", "u2"),
          ("timestamp", "f8"), ("extra", "i4")]
    a = np.zeros(4, dtype=dt)
    a["x"] = [1, 2, 3, 4]
    a["remission"] = 0.5
    a["laser_id"] = [3, 2, 1, 0]
    c = as_cloud(a)
    np.testing.assert_array_equal(c.ring, [3, 2, 1, 0])
    np.testing.assert_allclose(c.intensity, 0.5)
    assert c.time.dtype == np.float64 and "extra" in c.attrs
    for name in ("channel", "ring"):
        b = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), (name, "u1")])
        b[name] = [5, 6]
        np.testing.assert_array_equal(as_cloud(b).ring, [5, 6])
    with pytest.raises(ValueError, match="lacks field"):
        as_cloud(np.zeros(2, dtype=[("x", "f4"), ("y", "f4")]))


def test_open3d_inputs(small_cloud):
    o3d = pytest.importorskip("open3d")
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(small_cloud[:, :3].astype(float)))
    c1 = as_cloud(legacy)
    np.testing.assert_allclose(c1.xyz, small_cloud[:, :3], atol=1e-6)
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(small_cloud[:, :3]))
    t.point.intensity = o3d.core.Tensor(small_cloud[:, 3:4])
    t.point.ring = o3d.core.Tensor(np.arange(len(small_cloud), dtype=np.int32)[:, None] % 64)
    c2 = as_cloud(t)
    np.testing.assert_array_equal(c2.xyz, small_cloud[:, :3])
    np.testing.assert_array_equal(c2.intensity, small_cloud[:, 3])
    np.testing.assert_array_equal(c2.ring, np.arange(len(small_cloud)) % 64)


def test_cloud_passthrough_and_subset(small_cloud):
    c = as_cloud(small_cloud)
    assert as_cloud(c) is c
    # with anything to add, a new cloud, the given one unchanged
    ring = np.arange(len(c), dtype=np.int32) % 4
    r = as_cloud(c, ring=ring)
    assert r is not c and np.array_equal(r.ring, ring) and c.ring is None
    m = as_cloud(c, meta={"source": "test"})
    assert m is not c and m.meta["source"] == "test" and "source" not in c.meta
    assert as_cloud(c, attrs={}) is c and as_cloud(c, meta={}) is c
    s = c.subset(np.arange(10))
    assert len(s) == 10 and s.intensity.shape == (10,)
    assert "Cloud(n=400" in repr(c)
    assert isinstance(c, pcground.Cloud)


def test_valid_point_count():
    pts = np.ones((6, 4), np.float32)
    pts[1, 0] = np.nan
    pts[4, 2] = np.inf
    c = as_cloud(pts)
    assert c.n_valid == 4 == int(c.valid.sum())
    assert c.n_valid == 4   # counted once, kept
    assert as_cloud(np.zeros((0, 3), np.float32)).n_valid == 0
    assert c.subset(np.array([0, 1, 2])).n_valid == 2


def test_array_protocol_objects_torch_tensors():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(500, 4)) * [10, 10, 1, 0.1]).astype(np.float32)
    pts[:, 3] = np.abs(pts[:, 3])
    t = torch.from_numpy(pts)
    c = as_cloud(t)
    np.testing.assert_array_equal(c.xyz, pts[:, :3])
    np.testing.assert_array_equal(c.intensity, as_cloud(pts).intensity)
    xyz = np.ascontiguousarray(pts[:, :3])
    assert np.shares_memory(as_cloud(torch.from_numpy(xyz)).xyz, xyz)  # no copy, as numpy's
    res = pcground.segment_ground(t, method="height", sensor_height=1.7)
    ref = pcground.segment_ground(pts, method="height", sensor_height=1.7)
    np.testing.assert_array_equal(res.mask, ref.mask)
    kept = res.select(t, invert=True)  # the caller's type back
    assert isinstance(kept, torch.Tensor) and kept.shape == (int((~ref.mask).sum()), 4)
    np.testing.assert_array_equal(kept.numpy(), pts[~ref.mask])
    with pytest.raises(ValueError, match="cloud has 499 points but the result has 500"):
        res.select(t[:499])
    # a tensor that cannot give its memory says what to do
    with pytest.raises(ValueError, match=r"torch\.Tensor as a point array.*detach\(\)\.cpu\(\)"):
        as_cloud(t.clone().requires_grad_(True))
    with pytest.raises(ValueError, match="shape"):
        as_cloud(t[:, :2])


def test_any_array_protocol_object():
    class Interface:  # an array exporter that is neither numpy nor torch
        def __init__(self, a):
            self.__array_interface__ = a.__array_interface__
            self._keep = a

    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    np.testing.assert_array_equal(as_cloud(Interface(pts)).xyz, pts)

    class Objects:
        def __array__(self, dtype=None, copy=None):
            return np.array([[object()] * 3], dtype=object)

    with pytest.raises(ValueError, match="Python objects"):
        as_cloud(Objects())
