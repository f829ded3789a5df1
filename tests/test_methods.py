import importlib.metadata as md

import numpy as np
import pytest

import pcground
from pcground.methods import GroundSegmenter, MethodConfig, get_method


def test_registry_lists_height_from_its_table():
    assert "height" in pcground.list_methods()
    # built-ins come from the registry table, not from (possibly stale) entry points
    eps = {ep.name: ep.value for ep in md.entry_points(group="pcground.methods")}
    assert "height" not in eps
    assert get_method("height").name == "height"


def test_segment_ground_cache_is_bounded_and_keyed_by_params(small_cloud):
    from pcground import methods

    methods.clear_segmenter_cache()
    cache = methods._cache
    for k in range(methods.SEGMENTER_CACHE_SIZE + 3):
        pcground.segment_ground(small_cloud, method="height", max_height=round(0.2 + 0.01 * k, 2))
    assert len(cache._items) == methods.SEGMENTER_CACHE_SIZE
    assert cache.misses == methods.SEGMENTER_CACHE_SIZE + 3 and cache.hits == 0
    a = pcground.segment_ground(small_cloud, method="height", max_height=0.3)
    b = pcground.segment_ground(small_cloud, method="height", max_height=0.21)
    assert a.params["max_height"] == 0.3 and b.params["max_height"] == 0.21
    assert cache.hits == 1  # max_height=0.3 was still cached, 0.21 had been evicted
    methods.clear_segmenter_cache()
    assert len(cache._items) == 0


def test_segment_ground_cache_across_threads(small_cloud):
    import threading

    from pcground import methods

    methods.clear_segmenter_cache()
    ref = pcground.make_segmenter("polar_grid").segment(small_cloud).mask
    errors, results = [], []

    def work():
        try:
            for _ in range(5):
                results.append(pcground.segment_ground(small_cloud, method="polar_grid").mask)
        except Exception as err:  # pragma: no cover - reported below
            errors.append(err)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == 20
    for m in results:
        np.testing.assert_array_equal(m, ref)
    assert len(methods._cache._items) == 1


def test_unknown_method_and_parameter():
    with pytest.raises(ValueError, match="valid methods: .*height"):
        pcground.make_segmenter("nope")
    with pytest.raises(ValueError, match="valid parameters: .*max_height"):
        pcground.make_segmenter("height", max_hieght=1)
    with pytest.raises(ValueError, match="softness"):
        pcground.make_segmenter("height", softness=-1)
    with pytest.raises(ValueError, match="unknown sensor"):
        pcground.make_segmenter("height", sensor="XYZ")


def test_segment_ground_is_make_segmenter(small_cloud):
    a = pcground.segment_ground(small_cloud, method="height", max_height=0.3)
    b = pcground.make_segmenter("height", max_height=0.3).segment(small_cloud)
    np.testing.assert_array_equal(a.mask, b.mask)
    assert a.params["max_height"] == 0.3 and a.method == "height"
    assert "total" in a.timings


def test_result_fields(small_cloud):
    r = pcground.segment_ground(small_cloud, method="height")
    assert r.mask.dtype == bool and r.score.dtype == np.float32
    assert ((r.score >= 0) & (r.score <= 1)).all()
    np.testing.assert_array_equal(r.mask, r.score >= 0.5)
    assert r.ground_indices.dtype == np.int64
    assert len(r.ground_indices) + len(r.nonground_indices) == len(small_cloud)
    assert r.mask[:300].mean() > 0.95 and r.mask[300:].mean() < 0.5
    g = r.select(small_cloud)
    assert isinstance(g, np.ndarray) and len(g) == r.n_ground
    assert len(r.select(small_cloud, invert=True)) == len(small_cloud) - r.n_ground
    assert "height:" in r.summary()
    with pytest.raises(ValueError, match="points"):
        r.select(small_cloud[:10])


def test_select_open3d_types(small_cloud):
    o3d = pytest.importorskip("open3d")
    r = pcground.segment_ground(small_cloud, method="height")
    leg = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(small_cloud[:, :3].astype(float)))
    out = r.select(leg)
    assert isinstance(out, o3d.geometry.PointCloud) and len(out.points) == r.n_ground
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(small_cloud[:, :3]))
    out_t = r.select(t, invert=True)
    assert isinstance(out_t, o3d.t.geometry.PointCloud)
    assert out_t.point.positions.shape[0] == len(small_cloud) - r.n_ground
    c = r.select(pcground.as_cloud(small_cloud))
    assert isinstance(c, pcground.Cloud) and len(c) == r.n_ground


def test_register_method_at_runtime(small_cloud):
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Cfg(MethodConfig):
        level: float = 0.0

    class Below(GroundSegmenter):
        name = "below_test"
        Config = Cfg

        def _segment(self, cloud, timings):
            m = cloud.xyz[:, 2] < self.config.level
            return m.astype(np.float32), m

    pcground.register_method("below_test", Below)
    r = pcground.segment_ground(small_cloud, method="below_test")
    np.testing.assert_array_equal(r.mask, small_cloud[:, 2] < 0)


def test_tilted_mount_is_undone():
    from baselines._common import mount_rotation

    rng = np.random.default_rng(2)
    level = np.c_[rng.uniform(5, 30, 500), rng.uniform(-10, 10, 500), np.full(500, -1.73)]
    rot = mount_rotation(4.0, -3.0)
    sensor_pts = (level @ rot).astype(np.float32)  # p_sensor = R^T p_level
    kw = {"sensor": "HDL-64E", "sensor_height": 1.73}
    plain = pcground.segment_ground(sensor_pts, method="height", roll_deg=0.0, pitch_deg=0.0,
                                    **kw)
    fixed = pcground.segment_ground(sensor_pts, method="height", roll_deg=4.0, pitch_deg=-3.0,
                                    **kw)
    auto = pcground.segment_ground(sensor_pts, method="height", **kw)  # tilt from the plane
    assert fixed.mask.all() and auto.mask.all()
    assert plain.mask.mean() < 0.9
    assert abs(auto.params["detected"]["roll_deg"] - 4.0) < 0.1


@pytest.mark.parametrize("rel", [
    "semantickitti/seq00_000000.bin", "kitti_unlabeled/object_000001.bin",
    "kitti_unlabeled/raw_bin/0000000001.bin", "kitti_unlabeled/raw_pcd/0000000003.pcd",
    "kitti_unlabeled/xyz_only/001001.bin", "other_sensors/nuscenes_hdl32e.pcd.bin",
    "other_sensors/os128_000002.pcd", "other_sensors/rellis_vlp32_000104.bin",
    "other_sensors/argoverse2_xyz.npy",
])
def test_segment_every_real_file_kind(rel):
    from pcground import io

    from conftest import data_path

    path = data_path(rel)
    cloud = io.read_cloud(path, xyz_only="xyz_only" in rel)
    res = pcground.segment_ground(cloud)  # the default, everything detected
    used = res.params.get("fallback_used")
    if "kitti" in rel:  # HDL-64E: the CNN itself
        assert used is None and res.params["detected"]["sensor"] == "HDL-64E"
    else:  # the CNN's weights are for HDL-64E: a logged, recorded fallback
        assert used["method"] == "polar_grid" and used["reason"]
    assert len(res) == len(cloud)
    assert not res.mask[~res.valid].any()
    np.testing.assert_array_equal(res.valid, cloud.valid)
    if "kitti" in rel:  # HDL-64E at 1.73 m, the default profile: a plausible ground share
        assert 0.2 < res.mask[res.valid].mean() < 0.8


def test_scores_outside_the_unit_range_are_brought_into_it_unless_a_method_vouches(small_cloud):
    """A method's NaN scores become 0 and the rest are clipped into [0, 1]; a method that
    says its scores are in range already (the private SCORES_IN_RANGE key of its info, which
    never reaches the params) skips that check."""
    from pcground.methods import SCORES_IN_RANGE

    class Wild(GroundSegmenter):
        name = "wild_test"
        Config = MethodConfig
        vouch = False

        def _segment(self, cloud, timings):
            s = np.linspace(-1.0, 2.0, len(cloud)).astype(np.float32)
            s[::5] = np.nan
            return s, np.ones(len(cloud), bool), ({SCORES_IN_RANGE: True, "note": 1}
                                                   if self.vouch else {"note": 1})

    seg = Wild()
    r = seg.segment(small_cloud)
    ok = r.valid
    want = np.linspace(-1.0, 2.0, int(ok.sum())).astype(np.float32)
    want[::5] = np.nan
    np.testing.assert_array_equal(r.score[ok], np.clip(np.nan_to_num(want, nan=0.0), 0, 1))
    assert r.params["note"] == 1 and SCORES_IN_RANGE not in r.params
    seg.vouch = True   # taken at its word: the scores as given
    r = seg.segment(small_cloud)
    assert np.isnan(r.score[ok]).sum() == np.isnan(want).sum() and np.nanmax(r.score[ok]) == 2.0
    assert SCORES_IN_RANGE not in r.params
