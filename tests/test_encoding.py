"""The numba encoding against a slow, obviously-correct numpy reference."""

import numpy as np
import pytest

from pcground import as_cloud, io
from pcground.encoding import HEIGHT_NORM, backproject, encode, encode_batch

from conftest import data_path


def reference_means(xyz, inten, rings, valid, n_rings, columns):
    """Bin sums and counts with np.add.at, in float64, in point order."""
    x, y, z = (xyz[:, k].astype(np.float64) for k in range(3))
    with np.errstate(invalid="ignore"):
        col = np.floor((np.arctan2(y, x) + np.pi) / (2 * np.pi / columns))
    col = np.clip(np.nan_to_num(col), 0, columns - 1).astype(np.int64)
    ok = valid & (rings >= 0) & (rings < n_rings) & np.isfinite(xyz).all(axis=1)
    flat = np.where(ok, rings * columns + col, -1)
    sums = np.zeros((3, n_rings * columns))
    counts = np.zeros(n_rings * columns, dtype=np.int64)
    for ch, vals in enumerate((z, np.sqrt(x * x + y * y), inten.astype(np.float64))):
        np.add.at(sums[ch], flat[ok], vals[ok])
    np.add.at(counts, flat[ok], 1)
    return flat, sums.reshape(3, n_rings, columns), counts.reshape(n_rings, columns)


def reference_interpolate(img, valid):
    """Ring-wise circular linear interpolation, then across rings (straightforward loops)."""
    out = img.astype(np.float64).copy()
    n_rings, columns = valid.shape
    has = valid.any(axis=1)
    for r in np.flatnonzero(has):
        cols = np.flatnonzero(valid[r])
        ext = np.r_[cols - columns, cols, cols + columns]
        for ch in range(3):
            vals = np.tile(out[ch, r, cols], 3)
            out[ch, r] = np.interp(np.arange(columns), ext, vals)
    rows = np.flatnonzero(has)
    for r in np.flatnonzero(~has):
        for ch in range(3):
            out[ch, r] = [np.interp(r, rows, out[ch, rows, c]) for c in range(columns)]
    return out


def _check(cloud, rings, columns, n_rings=64):
    c = as_cloud(cloud)
    inten = c.intensity if c.intensity is not None else np.zeros(len(c), np.float32)
    img = encode(c, columns, rings=rings, n_rings=n_rings)
    flat, sums, counts = reference_means(c.xyz, inten, rings, c.valid, n_rings, columns)
    np.testing.assert_array_equal(img.index, flat)
    np.testing.assert_array_equal(img.counts, counts)
    np.testing.assert_array_equal(img.valid, counts > 0)
    v = counts > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        h = (sums[0] / counts / HEIGHT_NORM).astype(np.float32)
        i = (sums[2] / counts).astype(np.float32)
        d = np.log((sums[1] / counts).astype(np.float32))
    np.testing.assert_array_equal(img.data[0][v], h[v])  # bit-exact bin means
    np.testing.assert_array_equal(img.data[2][v], i[v])
    np.testing.assert_allclose(img.data[1][v], d[v], rtol=0, atol=1e-6)
    if v.any():
        raw = np.zeros_like(img.data)
        raw[0][v], raw[1][v], raw[2][v] = h[v], d[v], i[v]
        ref = reference_interpolate(raw, v)
        np.testing.assert_allclose(img.data, ref, rtol=0, atol=2e-5)
    assert img.data.dtype == np.float32 and img.data.shape == (3, n_rings, columns)
    return img


@pytest.mark.parametrize("columns", [360, 512, 1024, 2048, 7])
def test_random_cloud_matches_reference(columns):
    rng = np.random.default_rng(columns)
    n = 20000
    xyz = rng.normal(0, 20, (n, 3)).astype(np.float32)
    xyz[:50, 1] = 0.0  # exactly on the +-180 / 0 column edges
    xyz[50:100, 0] = -np.abs(xyz[50:100, 0])
    xyz[50:100, 1] = 0.0
    inten = rng.uniform(0, 1, n).astype(np.float32)
    rings = rng.integers(0, 70, n).astype(np.int32)  # some ring ids beyond the image
    rings[110:130] = -1  # no ring (a tracked sensor's unmapped points)
    xyz[100:110] = np.nan
    img = _check(np.c_[xyz, inten], rings, columns)
    assert (img.index[rings >= 64] == -1).all() and (img.index[100:130] == -1).all()


def test_float64_input_same_result():
    rng = np.random.default_rng(1)
    a = rng.normal(0, 10, (5000, 4))
    rings = rng.integers(0, 64, 5000)
    i32 = encode(a.astype(np.float32), rings=rings)
    i64 = encode(a, rings=rings)
    np.testing.assert_array_equal(i32.data, i64.data)


def test_sparse_rows_interpolated_across_rings():
    xyz = np.array([[10, 0, -1], [0, 10, -1], [10, 0, 1]], np.float32)
    rings = np.array([2, 2, 5], np.int32)
    img = _check(xyz, rings, 8, n_rings=8)
    assert img.valid.sum() == 3
    np.testing.assert_allclose(img.data[0, 0], img.data[0, 2])  # copied from below
    np.testing.assert_allclose(img.data[0, 3:5].mean(axis=0).mean(),
                               (img.data[0, 2].mean() + img.data[0, 5].mean()) / 2, atol=1e-6)


def test_empty_and_all_invalid():
    img = encode(np.zeros((0, 3), np.float32))
    assert not img.valid.any() and (img.data == 0).all() and img.index.shape == (0,)
    img = encode(np.full((4, 3), np.nan, np.float32), rings=np.zeros(4, np.int32))
    assert (img.index == -1).all() and np.isfinite(img.data).all()


def test_backproject_roundtrip_and_fill():
    rng = np.random.default_rng(3)
    xyz = rng.normal(0, 10, (3000, 3)).astype(np.float32)
    rings = rng.integers(0, 64, 3000).astype(np.int32)
    rings[:5] = 99
    img = encode(xyz, 360, rings=rings)
    pred = rng.random((64, 360)).astype(np.float32)
    vals = backproject(pred, img)
    ok = img.index >= 0
    np.testing.assert_array_equal(vals[ok], pred.reshape(-1)[img.index[ok]])
    assert np.isnan(vals[:5]).all()
    assert (backproject(pred, img, fill=0.0)[:5] == 0).all()
    multi = backproject(np.stack([pred, 1 - pred]), img)
    assert multi.shape == (3000, 2)
    with pytest.raises(ValueError, match="shape"):
        backproject(pred[:, :100], img)
    with pytest.raises(ValueError, match="columns"):
        encode(xyz, 0, rings=rings)
    with pytest.raises(ValueError, match="rings has shape"):
        encode(xyz, rings=rings[:10])


def test_batch():
    rng = np.random.default_rng(4)
    clouds = [rng.normal(0, 10, (1000, 4)).astype(np.float32) for _ in range(4)]
    rings = [rng.integers(0, 64, 1000) for _ in range(4)]
    data, valid, imgs = encode_batch([as_cloud(c, ring=r) for c, r in zip(clouds, rings)], 512)
    assert data.shape == (4, 3, 64, 512) and valid.shape == (4, 64, 512) and len(imgs) == 4
    np.testing.assert_array_equal(data[2], encode(clouds[2], 512, rings=rings[2]).data)


def test_simulated_and_real_frames(urban_scan, tmp_path):
    cloud, _ = urban_scan
    img = _check(cloud, cloud.ring, 360)
    assert img.valid.mean() > 0.7
    from pcground.viz import plot_range_image

    png = plot_range_image(img, tmp_path / "ri.png", title="sim")
    assert png.stat().st_size > 10_000
    real = io.read_cloud(data_path("semantickitti/seq00_000000.bin"))
    from pcground.rings import estimate_rings

    r = estimate_rings(real)
    for columns in (360, 2048):
        img = _check(real, r, columns)
    assert encode(real).valid.sum() == encode(real, rings=r).valid.sum()


def test_nuscenes_native_rings_are_flipped():
    c = io.read_cloud(data_path("other_sensors/nuscenes_hdl32e.pcd.bin"))
    img = encode(c, 360, sensor="HDL-32E")
    # row 0 is the top beam: it sees farther (log range) than the bottom row
    assert np.median(img.data[1, 0][img.valid[0]]) > np.median(img.data[1, -1][img.valid[-1]])


def test_extra_channels_against_a_reference():
    """``extra=`` adds the measured-bin mask, each bin's height span over H and log(1 +
    count) after the paper's three channels, which stay as they were; empty bins 0."""
    rng = np.random.default_rng(5)
    n = 8000
    pts = np.c_[rng.normal(0, 15, (n, 3)), rng.uniform(0, 1, n)].astype(np.float32)
    rings = rng.integers(0, 64, n).astype(np.int32)
    plain = encode(pts, rings=rings)
    names = ("log_count", "valid", "z_range")
    img = encode(pts, rings=rings, extra=names)
    assert img.data.shape == (6, 64, 360)
    np.testing.assert_array_equal(img.data[:3], plain.data)
    np.testing.assert_array_equal(img.index, plain.index)
    flat = img.index
    ok = flat >= 0
    lo = np.full(64 * 360, np.inf)
    hi = np.full(64 * 360, -np.inf)
    np.minimum.at(lo, flat[ok], pts[ok, 2])
    np.maximum.at(hi, flat[ok], pts[ok, 2])
    span = np.where(np.isfinite(lo), hi - lo, 0.0).reshape(64, 360) / HEIGHT_NORM
    counts = np.bincount(flat[ok], minlength=64 * 360).reshape(64, 360)
    np.testing.assert_allclose(img.data[3], np.log1p(counts), rtol=1e-6)
    np.testing.assert_array_equal(img.data[4], counts > 0)
    np.testing.assert_allclose(img.data[5], span, rtol=1e-6, atol=1e-7)
    assert (img.data[3:][:, counts == 0] == 0).all() and (span > 0).any()
    for bad in (("valid", "valid"), ("curvature",), "valid"):
        with pytest.raises(ValueError, match="extra channels"):
            encode(pts, rings=rings, extra=bad)


def test_z_range_kernel_skips_indices_outside_the_image():
    """The kernel's own bounds: flat bins below 0 or past the image are skipped (no write
    out of bounds), a bin of one point spans 0, an empty bin is 0."""
    from pcground._kernels import kernels

    z_range = kernels("encoding", "bin_z_range")
    xyz = np.zeros((6, 3), np.float32)
    xyz[:, 2] = [1.0, 3.0, -2.0, 5.0, 7.0, 4.0]
    index = np.array([0, 0, 2, -1, 9, 3], np.int32)
    out = z_range(xyz, index, 4)
    np.testing.assert_array_equal(out, np.float32([2.0, 0.0, 0.0, 0.0]))


class _Job:
    """A stand-in for a helper thread's job: counts the calls of ``result``."""

    def __init__(self, value):
        self.value, self.asked = value, 0

    def result(self):
        self.asked += 1
        return self.value


def test_encode_takes_azimuth_positions_computed_ahead_for_these_points_only(urban_scan):
    """Positions computed ahead (``meta[AZIMUTH_AHEAD]``, the CNN's helper-thread job) are
    used where they are of the very xyz array and column count that encode bins, and give the
    image computed without them; otherwise encode computes its own."""
    from pcground._kernels import kernels
    from pcground.cloud import Cloud
    from pcground.encoding import AZIMUTH_AHEAD

    cloud = urban_scan[0]
    plain = encode(cloud, 360)
    pos, rng = kernels("encoding", "azimuth_positions")(cloud.xyz, 360)

    def with_job(xyz, columns, value):
        job = _Job(value)
        return Cloud(cloud.xyz, cloud.attrs, cloud.valid,
                     {**cloud.meta, AZIMUTH_AHEAD: (xyz, columns, job)}), job

    ahead, job = with_job(cloud.xyz, 360, (pos, rng))
    img = encode(ahead, 360)
    assert job.asked == 1
    for a, b in ((img.data, plain.data), (img.index, plain.index), (img.counts, plain.counts)):
        np.testing.assert_array_equal(a, b)
    # the job's values reach the kernel: positions of another length are refused there
    short, job = with_job(cloud.xyz, 360, (pos[:-1], rng[:-1]))
    with pytest.raises(ValueError, match="azimuth positions of another number of points"):
        encode(short, 360)
    # of another array (a copy), of another column count: not taken
    for xyz, columns in ((cloud.xyz.copy(), 360), (cloud.xyz, 720)):
        other, job = with_job(xyz, columns, (pos[:-1], rng[:-1]))
        np.testing.assert_array_equal(encode(other, 360).data, encode(cloud, 360).data)
        assert job.asked == 0
    # with a height offset: taken (the positions are of x and y alone)
    shifted, job = with_job(cloud.xyz, 360, (pos, rng))
    np.testing.assert_array_equal(encode(shifted, 360, height_offset=0.5).data,
                                  encode(cloud, 360, height_offset=0.5).data)
    assert job.asked == 1


def test_encode_computes_the_positions_beside_the_ring_recovery(urban_scan, monkeypatch):
    """Without positions computed ahead, encode hands the azimuth positions to
    runtime.run_beside (a helper thread where a core is free) before it recovers the rings,
    and the image is the one computed on the calling thread alone."""
    from pcground import encoding, runtime

    cloud = urban_scan[0]
    events = []
    real_beside, real_rings = runtime.run_beside, encoding.rings_of

    def beside(n, fn, *args):
        events.append(("beside", getattr(fn, "__name__", None) or fn.name, n))
        return real_beside(n, fn, *args)

    def rings_of(*args, **kw):
        events.append(("rings",))
        return real_rings(*args, **kw)

    monkeypatch.setattr(runtime, "run_beside", beside)
    monkeypatch.setattr(encoding, "rings_of", rings_of)
    img = encode(cloud, 360)
    assert events == [("beside", "azimuth_positions", len(cloud)), ("rings",)]
    monkeypatch.undo()
    runtime.set_kernel_threads(1)   # every step on the calling thread
    try:
        alone = encode(cloud, 360)
    finally:
        runtime.set_kernel_threads(None)
    for a, b in ((img.data, alone.data), (img.index, alone.index), (img.rings, alone.rings)):
        np.testing.assert_array_equal(a, b)


def test_bin_points_refuses_positions_of_another_length():
    from pcground._kernels import kernels

    xyz = np.ones((5, 3), np.float32)
    pos, rng = kernels("encoding", "azimuth_positions")(xyz, 8)
    bin_points = kernels("encoding", "bin_points")
    args = (xyz, np.zeros(5, np.float32), np.zeros(5, np.int32), np.ones(5, bool), 2, 8)
    index, _, counts = bin_points(*args, pos, rng)
    assert counts.sum() == 5 and (index == index[0]).all()
    for p, r in ((pos[:4], rng), (pos, np.r_[rng, 0.0])):
        with pytest.raises(ValueError, match="another number of points"):
            bin_points(*args, p, r)
