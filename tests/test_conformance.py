"""One suite over every registered method (scikit-learn's check_estimator, for segmenters)."""

import numpy as np
import pytest

import pcground

METHODS = pcground.list_methods()


@pytest.fixture(scope="module")
def scan():
    from pcground import sim

    cloud, ground = sim.scan(sim.scenes.urban(seed=7), sensor="HDL-64E", seed=7)
    return cloud.to_numpy(("intensity",)), ground


@pytest.fixture(scope="module", params=METHODS)
def method(request):
    return request.param


def _seg(method):
    return pcground.make_segmenter(method)


def _assert_same_mask(seg, a, b):
    """Equal masks; for a method documented as racy (``deterministic = False``) at least
    99.9 % equal."""
    if seg.deterministic:
        np.testing.assert_array_equal(a, b)
    else:
        assert np.mean(a == b) >= 0.999


def _check_result(res, n):
    assert res.mask.shape == (n,) and res.mask.dtype == bool
    assert res.score.shape == (n,) and res.score.dtype == np.float32
    assert res.valid.shape == (n,) and res.valid.dtype == bool
    assert np.isfinite(res.score).all() and (res.score >= 0).all() and (res.score <= 1).all()
    assert not res.mask[~res.valid].any()
    assert res.timings["total"] >= 0
    assert 0 <= res.timings["input"] <= res.timings["total"]


def test_empty_cloud(method):
    res = _seg(method).segment(np.zeros((0, 4), np.float32))
    _check_result(res, 0)


def test_one_point(method):
    res = _seg(method).segment(np.array([[10.0, 0.0, -1.73, 0.3]], np.float32))
    _check_result(res, 1)


def test_nan_inf_rows_are_not_ground_and_keep_order(method, scan):
    pts, _ = scan
    bad = pts.copy()
    idx = np.arange(0, len(bad), 97)
    bad[idx[::2], 0] = np.nan
    bad[idx[1::2], 2] = np.inf
    res = _seg(method).segment(bad)
    _check_result(res, len(bad))
    assert not res.valid[idx].any() and not res.mask[idx].any()
    assert (res.score[idx] == 0).all()


def test_reasonable_on_simulated_urban(method, scan):
    pts, ground = scan
    res = _seg(method).segment(pts)
    _check_result(res, len(pts))
    acc = np.mean(res.mask == ground)
    assert acc > 0.8, f"{method} accuracy {acc:.3f} on a simple simulated scene"


def test_xyz_vs_xyzi_and_float64(method, scan):
    pts, _ = scan
    s = _seg(method)
    a = s.segment(pts)
    b = s.segment(pts[:, :3].copy())
    c = s.segment(pts.astype(np.float64))
    if not s.uses_intensity:
        _assert_same_mask(s, a.mask, b.mask)
    _assert_same_mask(s, a.mask, c.mask)


def test_numpy_vs_open3d_inputs(method, scan):
    o3d = pytest.importorskip("open3d")
    pts, _ = scan
    s = _seg(method)
    ref = s.segment(pts[:, :3].copy())
    leg = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[:, :3].astype(np.float64)))
    _assert_same_mask(s, s.segment(leg).mask, ref.mask)
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts[:, :3].copy()))
    t.point.intensity = o3d.core.Tensor(pts[:, 3:4].copy())
    _assert_same_mask(s, s.segment(t).mask, s.segment(pts).mask)


def test_input_not_mutated_and_deterministic(method, scan):
    pts, _ = scan
    before = pts.copy()
    s = _seg(method)
    r1 = s.segment(pts)
    r2 = _seg(method).segment(pts)
    np.testing.assert_array_equal(pts, before)
    _assert_same_mask(s, r1.mask, r2.mask)
    if s.deterministic:
        np.testing.assert_array_equal(r1.score, r2.score)


def test_a_used_segmenter_segments_like_a_fresh_one(method, scan):
    """What a segmenter keeps from frame to frame (the tracked sensor, adaptive state of a
    ``cacheable`` method) must not change the next frame's result: a frame of another scene,
    then this one with NaN rows, as a fresh segmenter segments it."""
    from pcground import sim

    s = _seg(method)
    if not s.cacheable:
        pytest.skip(f"{method} carries state from frame to frame by design")
    other, _ = sim.scan(sim.scenes.suburban(seed=8), sensor="HDL-64E", seed=8)
    pts, _ = scan
    bad = pts.copy()
    bad[::101, :3] = np.nan
    s.segment(other.to_numpy(("intensity",)))
    used, fresh = s.segment(bad), _seg(method).segment(bad)
    _assert_same_mask(s, used.mask, fresh.mask)
    if s.deterministic:
        np.testing.assert_array_equal(used.score, fresh.score)


def test_mask_follows_input_order(method, scan):
    pts, _ = scan
    s = _seg(method)
    ref = s.segment(pts)
    rev = s.segment(pts[::-1].copy())
    # order-sensitive methods (scan order, rings) may differ slightly; most points must agree
    agree = np.mean(rev.mask[::-1] == ref.mask)
    assert agree > 0.97


def test_params_are_recorded(method):
    s = _seg(method)
    res = s.segment(np.array([[10.0, 0.0, -1.73]], np.float32))
    extra = {k: v for k, v in res.params.items() if k not in s.params}
    assert res.method == method
    assert {k: v for k, v in res.params.items() if k in s.params} == s.params
    # what a method adds is what it detected (and a fallback it used)
    assert set(extra) <= {"detected", "fallback_used"}
    if s.detects_sensor:
        assert set(extra["detected"]["sources"]) >= {"sensor", "sensor_height"}
    # each result's params are its own: changing them (their lists too) changes no later
    # result's and not the segmenter's
    for v in res.params.values():
        if isinstance(v, list):
            v.append("changed")
    res.params["threshold"] = "changed"
    again = s.segment(np.array([[10.0, 0.0, -1.73]], np.float32))
    assert again.params is not res.params
    assert {k: v for k, v in again.params.items() if k in s.params} == s.params


def test_config_builds_from_defaults(method):
    cls = pcground.get_method(method)
    cfg = cls.Config()
    assert cls(cfg).params == cfg.to_dict()


def test_params_round_trip(method):
    s = _seg(method)
    again = type(s)(**s.params)
    assert again.params == s.params
    # the recorded parameters rebuild the segmenter through the public factory too
    assert pcground.make_segmenter(method, **s.params).params == s.params


def test_segmenter_pickles_for_worker_processes(method, scan):
    import pickle

    pts, _ = scan
    s = _seg(method)
    clone = pickle.loads(pickle.dumps(s))
    assert type(clone) is type(s) and clone.params == s.params
    _assert_same_mask(s, clone.segment(pts).mask, s.segment(pts).mask)


def test_segment_ground_reuses_a_cached_segmenter(method, scan, monkeypatch):
    from pcground import methods

    pts, _ = scan
    methods.clear_segmenter_cache()
    built = []
    real = methods.make_segmenter

    def counting(name, **params):
        built.append(name)
        return real(name, **params)

    monkeypatch.setattr(methods, "make_segmenter", counting)
    part = pts[: len(pts) // 4]  # a quarter revolution's rings: enough to detect the sensor
    a = pcground.segment_ground(part, method=method)
    b = pcground.segment_ground(part, method=method)
    seg = real(method)
    expected = 1 if seg.cacheable else 2
    assert len(built) == expected
    _assert_same_mask(seg, a.mask, b.mask)
    _assert_same_mask(seg, a.mask, seg.segment(part).mask)


def test_one_segmenter_shared_by_threads(method, scan):
    """A segmenter used from several threads at once (a ROS node's executor; the cached
    segmenters of segment_ground) gives every frame the result it gives alone."""
    import threading

    from pcground import sim

    s = _seg(method)
    if not s.cacheable:
        pytest.skip(f"{method} carries state from frame to frame by design")
    pts, _ = scan
    other, _ = sim.scan(sim.scenes.suburban(seed=8), sensor="HDL-64E", seed=8)
    bad = pts.copy()
    bad[::101, :3] = np.nan
    frames = [pts, other.to_numpy(("intensity",)), bad]
    alone = [s.segment(f) for f in frames]
    got: list[tuple[int, object]] = []
    errors: list[BaseException] = []

    def work(t):
        try:
            for k in range(2 * len(frames)):
                j = (k + t) % len(frames)
                got.append((j, s.segment(frames[j])))
        except BaseException as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    assert len(got) == 3 * 2 * len(frames)
    for j, res in got:
        _assert_same_mask(s, res.mask, alone[j].mask)
        if s.deterministic:
            np.testing.assert_array_equal(res.score, alone[j].score)
