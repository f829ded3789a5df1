import numpy as np
import pytest

from pcground import as_cloud, io
from pcground.rings import elevation_deg, estimate_rings

from conftest import data_path


def _median_elevation(xyz, rings, origin=(0.0, 0.0, 0.0)):
    el = elevation_deg(xyz, origin)
    return np.array([np.median(el[rings == r]) for r in np.unique(rings)])


def test_scan_order_on_simulated_scan(urban_scan):
    cloud, _ = urban_scan
    rings = estimate_rings(cloud.xyz, "HDL-64E", method="scan_order")
    np.testing.assert_array_equal(rings, cloud.ring)


def test_elevation_on_simulated_scan_shuffled(urban_scan):
    cloud, _ = urban_scan
    perm = np.random.default_rng(0).permutation(len(cloud))
    rings = estimate_rings(cloud.xyz[perm], "HDL-64E")  # not in scan order any more
    assert np.mean(rings == cloud.ring[perm]) > 0.99


def test_bad_method():
    with pytest.raises(ValueError, match="valid"):
        estimate_rings(np.ones((3, 3)), method="magic")
    assert estimate_rings(np.zeros((0, 3))).shape == (0,)


@pytest.mark.parametrize("rel", ["semantickitti/seq00_000000.bin", "semantickitti/p3d_000056.bin",
                                 "kitti_unlabeled/object_000000.bin",
                                 "kitti_unlabeled/raw_bin/0000000000.bin",
                                 "kitti_unlabeled/raw_pcd/0000000000.pcd"])
def test_kitti_frames_have_64_falling_rings(rel):
    cloud = io.read_cloud(data_path(rel))
    rings = estimate_rings(cloud, "HDL-64E", method="scan_order")
    assert rings.max() + 1 == 64 and rings.min() == 0
    med = _median_elevation(cloud.xyz[cloud.valid], rings[cloud.valid])
    assert np.all(np.diff(med) < 0)
    assert med[0] > 0 and med[-1] < -20


def test_kitti_xyz_only():
    cloud = io.read_cloud(data_path("kitti_unlabeled/xyz_only/001000.bin"), xyz_only=True)
    rings = estimate_rings(cloud)
    assert rings.max() + 1 == 64
    assert np.all(np.diff(_median_elevation(cloud.xyz, rings)) < 0)


def test_nuscenes_rings_match_ring_column():
    cloud = io.read_cloud(data_path("other_sensors/nuscenes_hdl32e.pcd.bin"))
    bare = as_cloud(cloud.xyz, intensity=cloud.intensity)
    rings = estimate_rings(bare, "HDL-32E", numbering="native")
    assert np.mean(rings == cloud.ring) == 1.0
    el_only = estimate_rings(bare, "HDL-32E", method="elevation", numbering="native")
    far = np.hypot(cloud.xyz[:, 0], cloud.xyz[:, 1]) > 5
    assert np.mean(el_only[far] == cloud.ring[far]) > 0.9


def test_os128_organised_index_arithmetic():
    cloud = io.read_cloud(data_path("other_sensors/os128_000000.pcd"))
    assert cloud.meta["width"] == 1875 and cloud.meta["height"] == 128
    rings = estimate_rings(as_cloud(cloud.xyz, meta=cloud.meta), "OS-128", method="organized")
    # the file's ring field counts bottom-up (recovered rings are top-down); invalid (all-zero)
    # returns carry ring 0 in the file, index arithmetic still places them in their row
    v = cloud.valid
    np.testing.assert_array_equal(rings[v], 127 - cloud.ring[v])
    np.testing.assert_array_equal(rings, 127 - np.arange(len(cloud)) // 1875)


def test_vlp32c_firing_order_by_elevation():
    cloud = io.read_cloud(data_path("other_sensors/rellis_vlp32_000104.bin"))
    rings = estimate_rings(cloud, "VLP-32C")
    assert len(np.unique(rings)) == 32
    el = elevation_deg(cloud.xyz)
    spread = max(np.ptp(el[rings == r]) for r in np.unique(rings))
    assert spread < 0.2  # every recovered ring is one laser
    assert np.all(np.diff(_median_elevation(cloud.xyz, rings)) < 0)


def test_argoverse_merged_cloud():
    xyz = np.load(data_path("other_sensors/argoverse2_xyz.npy"))
    rings = estimate_rings(xyz, "VLP-32C", origin=(0.0, 0.0, 1.9))
    assert rings.min() >= 0 and rings.max() < 32
    assert len(np.unique(rings)) >= 30
    med = _median_elevation(xyz, rings, (0.0, 0.0, 1.9))
    assert np.all(np.diff(med) < 0)


def _mean_slope_reference(xyz, valid, rings, n, stride):
    """The scan-order check's per-ring mean of z / ||(x, y)|| in numpy."""
    x, y, z = (xyz[::stride, k].astype(np.float64) for k in range(3))
    r = rings[::stride]
    d = np.hypot(x, y)
    ok = valid[::stride] & (r >= 0) & (r < n) & (d > 1e-3)
    sums = np.bincount(r[ok], weights=z[ok] / d[ok], minlength=n)[:n]
    counts = np.bincount(r[ok], minlength=n)[:n]
    return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def test_ring_mean_slopes_kernel_is_the_numpy_sums(urban_scan):
    """The scan-order check's per-ring elevation slopes: the kernel's values bit for bit those
    of numpy's bincount sums, on a scan and on random points with rings outside [0, n),
    invalid points and points on the z axis; NaN for a ring without a sampled point; ids of
    another length refused."""
    from pcground._kernels.rings import front_crossing_rings, ring_mean_slopes

    cloud = urban_scan[0]
    valid = np.ascontiguousarray(cloud.valid)
    rings = front_crossing_rings(cloud.xyz, valid)
    for n, stride in ((64, 1), (64, len(cloud) // 6400), (40, 7)):
        got = ring_mean_slopes(cloud.xyz, valid, rings, n, stride)
        assert got.shape == (n,) and got.dtype == np.float64
        np.testing.assert_array_equal(got, _mean_slope_reference(cloud.xyz, valid, rings, n,
                                                                 stride))
    assert np.all(np.diff(got[np.isfinite(got)]) < 0.01)   # the rings fall (top first)
    rng = np.random.default_rng(5)
    for m in (1, 17, 2500):
        xyz = rng.normal(0.0, 10.0, (m, 3)).astype(np.float32)
        xyz[rng.random(m) < 0.1, :2] = 0.0
        ok = rng.random(m) > 0.2
        r = rng.integers(-2, 30, m).astype(np.int32)
        for n, stride in ((1, 1), (30, 3), (45, 1), (30, 50)):
            np.testing.assert_array_equal(ring_mean_slopes(xyz, ok, r, n, stride),
                                          _mean_slope_reference(xyz, ok, r, n, stride))
    assert np.isnan(ring_mean_slopes(xyz, ok, r, 45, 1)[30:]).all()   # no point in them
    with pytest.raises(ValueError, match="another number of points"):
        ring_mean_slopes(xyz, ok[:-1], r, 30, 1)


def test_front_crossing_ids_never_fall(urban_scan):
    """``_scan_order`` takes the last id as the ring count less one: the kernel's ids must
    never fall along the scan, whatever the points (a scan, invalid rows, points in every
    quadrant in random order, one point), and the ring count it gives is that of the ids."""
    from pcground._kernels.rings import front_crossing_rings
    from pcground.rings import _scan_order
    from pcground.sensors import get_sensor

    cloud = urban_scan[0]
    rng = np.random.default_rng(11)
    cases = [(cloud.xyz, np.ascontiguousarray(cloud.valid))]
    for m in (1, 2, 50, 5000):
        xyz = rng.normal(0.0, 10.0, (m, 3)).astype(np.float32)
        cases.append((xyz, rng.random(m) > 0.3))
    for xyz, valid in cases:
        ids = front_crossing_rings(xyz, valid)
        assert ids.shape == (len(xyz),) and ids.dtype == np.int32
        assert np.all(np.diff(ids) >= 0) and ids[0] >= 0
        assert ids[-1] == ids.max()
    # the count on the simulated HDL-64E scan: its 64 rings, as the ids say
    rings = _scan_order(cloud, get_sensor("HDL-64E"))
    assert rings is not None and int(rings.max()) + 1 == 64
    np.testing.assert_array_equal(rings, cloud.ring)
