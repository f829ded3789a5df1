"""Sensor, optical-centre, mounting and intensity detection (``sensor="auto"``), and the
invariances it buys every method."""

import numpy as np
import pytest

import pcground
import pcground.cnn.weights_io
import pcground.io
import pcground.rings
from pcground import sim
from pcground.autodetect import (
    DetectionError,
    _hypothesis_table,
    detect_setup,
    match_profile,
    roll_pitch_of_normal,
)
from pcground.cloud import as_cloud, intensity_scale
from pcground.geometry import rotation_rpy
from pcground.sensors import get_sensor


@pytest.fixture(scope="module")
def kitti_like():
    cloud, ground = sim.scan(sim.scenes.urban(seed=3), sensor="HDL-64E", seed=3)
    return cloud, ground


@pytest.mark.parametrize("name", ["HDL-64E", "HDL-32E", "VLP-16", "VLP-32C", "OS-128"])
@pytest.mark.parametrize("ring_field", [True, False])
def test_profile_and_mounting_are_detected(name, ring_field):
    prof = get_sensor(name)
    mount = sim.Mount(height=prof.mount_height)
    cloud, _ = sim.scan(sim.scenes.suburban(seed=5), sensor=name, seed=5, mount=mount)
    if not ring_field:
        cloud = as_cloud(cloud.xyz, intensity=cloud.intensity)
    s = detect_setup(cloud)
    if ring_field or name != "OS-128":  # scan order misses OS-128 rings that saw nothing
        assert s.sensor.name == name, s.sources
    assert abs(s.height - prof.mount_height) < 0.08
    assert abs(s.roll_deg) < 0.7 and abs(s.pitch_deg) < 0.7
    assert s.origin_z == 0.0
    assert s.rings.shape == (len(cloud),) and s.rings.min() >= 0
    assert s.rings.max() < prof.n_beams
    if ring_field:  # the sensor's own rings, renumbered top-down
        np.testing.assert_array_equal(s.rings[cloud.valid], cloud.ring[cloud.valid])


def test_a_cloud_whose_ground_is_at_zero_gets_its_optical_centre(kitti_like):
    cloud, _ = kitti_like
    up = as_cloud(cloud.xyz + np.float32([0, 0, 1.73]), intensity=cloud.intensity)
    s = detect_setup(up)
    assert abs(s.origin_z - 1.73) < 0.05 and abs(s.height - 1.73) < 0.08
    assert s.sources["origin_z"].startswith("cone_fit")


@pytest.mark.parametrize("offset", [(0.0, 0.0), (1.5, 0.0), (-1.0, 0.5)])
def test_an_unordered_cloud_gets_its_optical_centre_off_the_axis(offset):
    """No ring field, no scan order (the points shuffled): the centre comes from the
    elevation histogram, also where a vehicle frame puts it ahead of the origin; a sensor at
    the origin gets no offset."""
    prof = get_sensor("HDL-32E")
    cloud, _ = sim.scan(sim.scenes.suburban(seed=6), sensor="HDL-32E", seed=6,
                        mount=sim.Mount(height=prof.mount_height))
    rng = np.random.default_rng(1)
    keep = np.flatnonzero(cloud.valid)
    order = rng.permutation(keep)
    shift = np.float32([offset[0], offset[1], prof.mount_height])  # the ground at z = 0
    s = detect_setup(as_cloud(cloud.xyz[order] + shift))
    assert not s.sources["rings"].startswith(("scan", "firing")), s.sources
    assert abs(s.origin_z - prof.mount_height) < 0.1, s.sources
    assert abs(s.height - prof.mount_height) < 0.1
    if offset == (0.0, 0.0):
        assert s.origin_xy == (0.0, 0.0) and s.sources["origin_z"] == "histogram"
    else:
        assert s.sources["origin_xy"] == "histogram(off_axis)"
        assert np.hypot(s.origin_xy[0] - offset[0], s.origin_xy[1] - offset[1]) < 0.2


def test_tilt_is_measured_with_the_right_sign():
    rot = rotation_rpy(2.5, -3.0)  # levelling rotation of a sensor mounted with this tilt
    tilted, _ = sim.scan(sim.scenes.urban(seed=3), seed=3,
                         mount=sim.Mount(roll_deg=2.5, pitch_deg=-3.0))
    level, _ = sim.scan(sim.scenes.urban(seed=3), seed=3)
    s, s0 = detect_setup(tilted), detect_setup(level)  # the scene's own slope: s0
    assert abs(s.roll_deg - s0.roll_deg - 2.5) < 0.3
    assert abs(s.pitch_deg - s0.pitch_deg + 3.0) < 0.3
    np.testing.assert_allclose(roll_pitch_of_normal(rot.T @ [0, 0, 1]), (2.5, -3.0), atol=1e-9)


def test_given_values_always_win(kitti_like):
    cloud, _ = kitti_like
    s = detect_setup(cloud, "VLP-16", sensor_height=1.2, roll_deg=0.5, pitch_deg=0.0)
    assert s.sensor.name == "VLP-16" and s.height == 1.2 and s.roll_deg == 0.5
    assert s.pitch_deg == 0.0
    assert {s.sources[k] for k in ("sensor", "sensor_height", "roll_deg", "pitch_deg")} == {
        "given"}
    res = pcground.segment_ground(cloud, method="height", sensor_height=1.2)
    assert res.params["detected"]["sensor_height"] == 1.2
    assert res.params["detected"]["sources"]["sensor_height"] == "given"


def test_detection_failures_name_the_parameter():
    rng = np.random.default_rng(0)
    far = np.c_[rng.uniform(40, 60, 3000), rng.uniform(-5, 5, 3000), rng.uniform(-2, 0, 3000)]
    with pytest.raises(DetectionError, match="sensor_height"):  # nothing near the sensor
        detect_setup(far.astype(np.float32), "HDL-64E")
    wall = np.c_[np.full(3000, 8.0), rng.uniform(-5, 5, 3000), rng.uniform(-1, 3, 3000)]
    with pytest.raises(DetectionError, match="sensor_height"):
        detect_setup(wall.astype(np.float32), "HDL-64E")
    with pytest.raises(ValueError, match="sensor_height"):
        pcground.make_segmenter("height", sensor_height=0.0)
    # the far points above carry no hint (50 m is a plausible range); a scan in millimetres
    # or in a map frame, and a normalised one, do
    with pytest.raises(DetectionError) as err:
        detect_setup(far.astype(np.float32), "HDL-64E")
    assert "median horizontal range" not in str(err.value)
    cloud, _ = sim.scan(sim.scenes.urban(seed=1), sensor="HDL-64E", seed=1)
    with pytest.raises(DetectionError, match=r"median horizontal range is 8,\d{3}: .*metres.*"
                                             r"millimetres\? divide by 1000"):
        pcground.segment_ground((cloud.xyz * 1000).astype(np.float32), method="polar_grid")
    with pytest.raises(DetectionError, match=r"median horizontal range is 0\.0\d+: .*scaled"):
        pcground.segment_ground((cloud.xyz / 100).astype(np.float32), method="polar_grid")


def test_match_profile_rejects_far_fans():
    hdl = np.asarray(get_sensor("HDL-64E").elevation_deg)
    prof, err, worst = match_profile(hdl + 0.2, 64)
    assert prof.name == "HDL-64E" and err == pytest.approx(0.2) and worst == pytest.approx(0.2)
    seen = np.delete(hdl, [0, 1, 40])  # beams that returned nothing keep the rest in place
    prof, err, _ = match_profile(seen, 64, positional=False)
    assert prof.name == "HDL-64E" and err < 1e-9


def test_intensity_scales_agree_at_the_boundary():
    assert intensity_scale(np.array([0.0, 0.5, 0.99])) == 1.0
    assert intensity_scale(np.array([0.0, 12.0, 250.0])) == 255.0
    assert intensity_scale(np.array([0.0, 3000.0])) == 65535.0
    tiny = np.array([0.00015, 0.003, 0.012])
    assert intensity_scale(tiny) == pytest.approx(0.012)  # "tiny floats": the largest
    c = as_cloud(np.c_[np.ones((3, 3)), tiny])
    assert c.intensity.max() == pytest.approx(1.0)
    assert c.meta["intensity_scale"] == pytest.approx(0.012)
    assert intensity_scale(np.zeros(4)) == 1.0


# --------------------------------------------------------------------------------------------
# invariances, synthetic and real frames, for the default method and a classical one

def _frames():
    out = [("sim", sim.scan(sim.scenes.urban(seed=8), sensor="HDL-64E", seed=8)[0])]
    try:
        from conftest import data_path

        out.append(("kitti", pcground.io.read_cloud(data_path(
            "semantickitti/seq00_000000.bin"))))
    except pytest.skip.Exception:
        pass
    return out


FRAMES = _frames()


def _changed(a, b) -> float:
    return float(np.mean(a.mask != b.mask))


@pytest.mark.parametrize("method", ["cnn", "polar_grid"])
@pytest.mark.parametrize("frame", [f[0] for f in FRAMES])
def test_invariances(method, frame):
    cloud = dict(FRAMES)[frame]
    seg = pcground.make_segmenter(method)
    ref = seg.segment(cloud)
    assert ref.params.get("fallback_used") is None
    xyz = cloud.xyz.astype(np.float64)
    inten = cloud.intensity
    # intensity x 255: the same mask
    loud = as_cloud(cloud.xyz, intensity=inten * 255.0, ring=cloud.ring)
    assert _changed(ref, seg.segment(loud)) == 0.0
    # the ring field dropped (or never there): at most 0.5 % of the labels change
    bare = as_cloud(cloud.xyz, intensity=inten)
    other = as_cloud(cloud.xyz, intensity=inten, ring=pcground.rings.rings_of(cloud))
    assert _changed(seg.segment(bare), seg.segment(other)) <= 0.005
    # rotated about z: at most 1 % (scan-order rings and the levelled frame start at the
    # scan's own start azimuth, so grids and slices turn with the cloud)
    for yaw in (37.0, -120.0):
        rz = rotation_rpy(0, 0, yaw)
        turned = as_cloud((xyz @ rz.T).astype(np.float32), intensity=inten)
        assert _changed(seg.segment(bare), seg.segment(turned)) <= 0.01
    # translated in z (the cloud in a frame whose origin is the ground): at most 1 % (1.5 % for
    # the CNN on the KITTI frame: there the detected mounting height differs by 0.2 m between
    # the two clouds, 1.77 against 1.96 m, and the default L04-conv-dec changes 1.1 % of its
    # labels, L05+deconv 0.85 %, L03+deconv-inc 0.6 %; 2026-12-18)
    lifted = as_cloud((xyz + [0, 0, 1.73]).astype(np.float32), intensity=inten)
    res = seg.segment(lifted)
    # (KITTI's cones meet 0.19 m above its frame origin: the lifted apex is at 1.92 m)
    assert abs(res.params["detected"]["origin_z"] - 1.73) < 0.25
    bound = 0.015 if (method, frame) == ("cnn", "kitti") else 0.01
    assert _changed(seg.segment(bare), res) <= bound
    # pitched by 3 deg: at most 2 % (the beam cones tilt with the cloud: the cone fit finds
    # their axis, the plane the ground)
    for pitch in (3.0, -3.0):
        rp = rotation_rpy(0, pitch)
        pitched = as_cloud((xyz @ rp).astype(np.float32), intensity=inten)
        res = seg.segment(pitched)
        assert abs(res.params["detected"]["cones_tilted_deg"] - 3.0) < 0.2
        assert _changed(seg.segment(bare), res) <= 0.02
    if frame == "sim":  # and a sensor mounted pitched by 3 deg over the same scene
        scene = sim.scenes.urban(seed=8)
        pitched, _ = sim.scan(scene, seed=8, mount=sim.Mount(pitch_deg=3.0))
        level, _ = sim.scan(scene, seed=8)
        a, b = seg.segment(level), seg.segment(pitched)
        assert abs(a.mask.mean() - b.mask.mean()) <= 0.02


def test_cli_segment_records_what_it_detected(tmp_path):
    import json

    from pcground.cli import main

    a, _ = sim.scan(sim.scenes.suburban(seed=2), sensor="VLP-16", seed=2)
    src = tmp_path / "in"
    src.mkdir()
    pcground.io.write_cloud(src / "a.pcd", a)
    out = tmp_path / "out"
    assert main(["segment", str(src), "-o", str(out), "-m", "height", "-q"]) == 0
    det = json.loads((out / "detected.json").read_text())
    (entry,) = det.values()
    assert entry["sensor"] == "VLP-16" and entry["sources"]["sensor_height"] == "plane_fit"
    out2 = tmp_path / "out2"
    assert main(["segment", str(src), "-o", str(out2), "-m", "height", "-q",
                 "--sensor", "VLP-16", "--sensor-height", "1.0"]) == 0
    (entry,) = json.loads((out2 / "detected.json").read_text()).values()
    assert entry["sources"]["sensor"] == "given" and entry["sensor_height"] == 1.0
    cfg = json.loads((out2 / "config.json").read_text())
    assert cfg["params"]["sensor"] == "VLP-16" and cfg["params"]["sensor_height"] == 1.0


def test_cnn_anybeam_weights_cover_other_beam_counts():
    from pcground.cnn.weights_io import load_weights, shipped_anybeam
    from pcground.evaluation import evaluate

    meta = load_weights(shipped_anybeam("L05+deconv"))["meta"]
    assert meta["any_beams"] and meta["trained_rows"] == [16, 32, 64, 128]
    assert meta["ignore_intensity"] and "train_anybeam.py" in meta["training"]["recipe"]
    # cross-validated over the KITTI sources and the labelled OS1-64 frame (train_anybeam.py)
    cv = meta["metrics"]["cv"]["cnn, any-beam weights (CV)"]
    assert set(cv["folds"]) == {"seq00", "ssc", "p3d", "os1"} and cv["folds"]["os1"] > 0.9
    assert "os1" in meta["metrics"]["cv"]["protocol"]
    seg = pcground.make_segmenter("cnn", anybeam="shipped")
    for name in ("VLP-16", "OS-128"):
        cloud, ground = sim.scan(sim.scenes.suburban(seed=31), sensor=name, seed=31)
        res = seg.segment(cloud)
        assert res.params["weights_used"]["anybeam"].endswith("L05+deconv-anybeam.pt")
        assert "fallback_used" not in res.params
        assert evaluate(res, ground).f1 > 0.93
    # the default: the classical fallback, named
    res = pcground.make_segmenter("cnn").segment(cloud)
    assert res.params["fallback_used"]["method"] == "polar_grid"
    # a path to any-beam weights of another net than the main weights' (L05+deconv beside the
    # default L04-conv-dec): the file names its net (before: "holds weights of 'L05+deconv',
    # not 'L04-conv-dec'")
    assert pcground.make_segmenter("cnn").config.model != "L05+deconv"
    path = str(shipped_anybeam("L05+deconv"))
    res = pcground.make_segmenter("cnn", anybeam=path).segment(cloud)
    assert res.params["weights_used"]["anybeam"] == path
    with pytest.raises(FileNotFoundError):
        pcground.make_segmenter("cnn", anybeam="/no/such.pt").segment(cloud)
    # the default model's own weights are not any-beam-count weights
    main = str(pcground.cnn.weights_io.shipped_weights(seg.config.model))
    with pytest.raises(ValueError, match="any-beam"):
        pcground.make_segmenter("cnn", anybeam=main).segment(cloud)


def test_patchwork_sensor_height_auto(kitti_like):
    pytest.importorskip("pypatchworkpp")
    cloud, ground = kitti_like
    lifted = as_cloud(cloud.xyz + np.float32([0, 0, 1.73]), intensity=cloud.intensity)
    plain = pcground.segment_ground(lifted, "patchworkpp", sensor_height=1.723)  # published
    auto = pcground.segment_ground(lifted, "patchworkpp")  # the default: sensor_height="auto"
    ref = pcground.segment_ground(cloud, "patchworkpp", sensor_height="auto")
    assert auto.params["detected"]["origin_z"] == pytest.approx(1.73, abs=0.05)
    assert np.mean(auto.mask != ref.mask) <= 0.01
    from pcground.evaluation import evaluate

    assert evaluate(auto, ground).f1 > evaluate(plain, ground).f1 + 0.02
    assert "detected" not in plain.params
    with pytest.raises(ValueError, match="sensor_height"):
        pcground.make_segmenter("patchworkpp", sensor_height="tall")


# --- the detection kernels (pcground._kernels.mount) against plain numpy ---------------------

def test_tilted_cone_system_is_the_least_squares_fit():
    """The detection's 3 x 3 system gives the same (z0, gx, gy) as a full least-squares
    solve with one slope per ring; rings with fewer than 5 points and ids out of range are
    left out."""
    from pcground.autodetect import _tilted_cone_system as tilted_cone_system

    rng = np.random.default_rng(4)
    n_rings, m = 6, 3000
    r = rng.integers(0, n_rings, m).astype(np.int32)
    r[:3] = 7                                   # out of range: ignored
    r[3:6] = 5                                  # ring 5 gets few points ...
    r[r == 5] = 4
    r[3:6] = 5                                  # ... three: ignored
    d = rng.uniform(3, 60, m)
    az = rng.uniform(-np.pi, np.pi, m)
    x, y = d * np.cos(az), d * np.sin(az)
    slopes = np.linspace(-0.3, 0.05, n_rings)
    z = 0.4 + 0.02 * x - 0.01 * y + slopes[np.clip(r, 0, n_rings - 1)] * d
    z += rng.normal(0, 0.01, m)
    xyz = np.c_[x, y, z].astype(np.float32)
    idx = np.arange(m, dtype=np.int64)
    mat, b, cnt = tilted_cone_system(xyz, idx, r, n_rings, 5)
    z0, gx, gy = np.linalg.solve(mat, b)
    use = (r >= 0) & (r < 5)
    p = xyz[use].astype(np.float64)
    dd = np.hypot(p[:, 0], p[:, 1])
    cols = [np.ones(use.sum()), p[:, 0], p[:, 1]] + [dd * (r[use] == k) for k in range(5)]
    ref = np.linalg.lstsq(np.stack(cols, 1), p[:, 2], rcond=None)[0]
    np.testing.assert_allclose([z0, gx, gy], ref[:3], atol=1e-6)
    assert abs(z0 - 0.4) < 0.01 and abs(gx - 0.02) < 1e-3 and abs(gy + 0.01) < 1e-3
    assert cnt[5] == 3 and cnt.sum() == m - 3


# the numpy computation the detection used before its kernel (the reference)
def _ring_spread(el: np.ndarray, r: np.ndarray, med: np.ndarray) -> float:
    """Median over points of |elevation - its ring's median| (degrees)."""
    dev = np.abs(el - med[r])
    dev = dev[np.isfinite(dev)]
    return float(np.median(dev)) if dev.size else float("inf")


def _ring_medians(el: np.ndarray, r: np.ndarray, n: int, min_count: int = 3) -> np.ndarray:
    """(n,) median of ``el`` per ring id in ``r`` (NaN for rings with fewer than
    ``min_count`` values): one sort of a combined key."""
    fin = np.isfinite(el)
    el, r = el[fin], r[fin]
    med = np.full(n, np.nan)
    if el.size == 0:
        return med
    lo, span = float(el.min()), float(el.max() - el.min()) + 1.0
    order = np.argsort(r.astype(np.float64) + (el - lo) / span, kind="stable")
    cnt = np.bincount(r, minlength=n)
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    ok = cnt >= min_count
    es = el[order]
    lo_i = start[ok] + (cnt[ok] - 1) // 2
    hi_i = start[ok] + cnt[ok] // 2
    med[ok] = 0.5 * (es[lo_i] + es[hi_i])
    return med


def test_ring_medians_spread_equals_the_numpy_reference():
    """The kernel's per-ring medians and spread are exactly those of _ring_medians /
    _ring_spread (odd and even counts, NaN elevations, rings below min_count, empty rings),
    and ids out of range are ignored."""
    from pcground._kernels.mount import ring_medians_spread

    rng = np.random.default_rng(7)
    n = 9
    r = rng.integers(0, 7, 4001).astype(np.int64)   # rings 7, 8 empty
    r[:2] = 6                                       # ring 6: two values, below min_count 3
    r[r == 6] = 5
    r[:2] = 6
    el = rng.normal(-8, 5, r.size)
    el[10:20] = np.nan
    el[30] = np.inf
    none_ref = np.zeros(0)
    med, spread, n_both, diff = ring_medians_spread(el, r, n, 3, none_ref)
    assert n_both == 0 and np.isnan(diff)   # no remembered medians
    ref = _ring_medians(el, r, n)
    assert np.array_equal(med, ref, equal_nan=True)
    assert np.isnan(med[6:]).all() and np.isfinite(med[:6]).all()
    assert spread == _ring_spread(el, r, ref)
    bad = np.r_[r, -1, 9, 50]
    med2, spread2, _, _ = ring_medians_spread(np.r_[el, 0.0, 0.0, 0.0], bad, n, 3, none_ref)
    assert np.array_equal(med2, med, equal_nan=True) and spread2 == spread
    none, inf, _, _ = ring_medians_spread(np.zeros(0), np.zeros(0, np.int64), n, 3, none_ref)
    assert np.isnan(none).all() and inf == np.inf


def test_ring_medians_against_remembered_ones_give_their_difference():
    """A tracked sensor's check in the medians' kernel call: the same medians and spread, the
    rings finite here and in the remembered medians, and the median |difference| over them
    (NaN where none is); remembered medians of the wrong length are refused."""
    from pcground._kernels.mount import ring_medians_spread

    rng = np.random.default_rng(3)
    n = 8
    r = rng.integers(0, n, 3000).astype(np.int64)
    r[r == 7] = 6          # ring 7 empty: NaN median
    r[:40] = -1            # ids outside [0, n): ignored
    el = rng.normal(-8, 5, r.size)
    ref = rng.normal(-5, 3, n)
    ref[2] = np.nan
    med, spread, n_both, diff = ring_medians_spread(el, r, n, 3, ref)
    want, want_spread, _, _ = ring_medians_spread(el, r, n, 3, np.zeros(0))
    assert np.array_equal(med, want, equal_nan=True) and spread == want_spread
    both = np.isfinite(med) & np.isfinite(ref)
    assert n_both == int(both.sum()) == n - 2
    assert diff == float(np.median(np.abs(med[both] - ref[both])))
    *_, none_both, nan = ring_medians_spread(el, r, n, 3, np.full(n, np.nan))
    assert none_both == 0 and np.isnan(nan)
    with pytest.raises(ValueError, match="one per ring"):
        ring_medians_spread(el, r, n, 3, ref[:-1])

def test_median_selection_equals_numpy_median():
    """The kernels' selection gives np.median exactly: odd and even counts, ties, sorted,
    reversed and constant runs, one value, none (NaN); it reorders only its own input."""
    from pcground._kernels.mount import _median_of

    rng = np.random.default_rng(11)
    cases = [np.arange(n, dtype=np.float64) for n in (1, 2, 3, 10, 11)]
    cases += [np.arange(20, 0, -1, dtype=np.float64), np.full(9, 2.5), np.full(8, -1.0)]
    cases += [np.round(rng.normal(0, 3, rng.integers(1, 400)), rng.integers(0, 3))
              for _ in range(300)]
    for a in cases:
        b = a.copy()
        assert _median_of(b) == np.median(a), a
        assert np.array_equal(np.sort(b), np.sort(a))  # the same values, reordered
    assert np.isnan(_median_of(np.zeros(0)))


def test_ransac_plane_and_moments():
    from pcground._kernels.mount import plane_moments, ransac_plane

    rng = np.random.default_rng(2)
    n = np.array([0.05, -0.03, 1.0])
    n /= np.linalg.norm(n)
    xy = rng.uniform(-20, 20, (4000, 2))
    z = (-1.7 - n[0] * xy[:, 0] - n[1] * xy[:, 1]) / n[2]
    ground = np.c_[xy, z + rng.normal(0, 0.02, len(z))]
    clutter = np.c_[rng.uniform(-20, 20, (1500, 2)), rng.uniform(-1.0, 2.0, 1500)]
    p = np.ascontiguousarray(np.r_[ground, clutter])
    seeds = np.ascontiguousarray(ground[::40])
    tri = rng.integers(0, len(seeds), (400, 3))
    normal, c, kept = ransac_plane(seeds, tri, p, np.cos(np.radians(20)), 10)
    assert kept > 300 and normal[2] > 0
    assert np.degrees(np.arccos(min(1.0, normal @ n))) < 1.0
    assert abs(c / normal[2] - (-1.7 / n[2])) < 0.05
    cnt, mean, scatter = plane_moments(p, normal, c, 0.1)
    near = np.abs(p @ normal - c) < 0.1
    assert cnt == near.sum()
    np.testing.assert_allclose(mean, p[near].mean(0), atol=1e-9)
    e = p[near] - p[near].mean(0)
    np.testing.assert_allclose(scatter, e.T @ e, rtol=1e-9, atol=1e-6)
    # no hypothesis steep enough to keep: a zero normal
    wall = np.c_[np.zeros(50), rng.uniform(-5, 5, (50, 2))]
    _, _, kept = ransac_plane(wall, rng.integers(0, 50, (20, 3)), wall, 0.9, 10)
    assert kept == 0


def _ransac_reference(seeds, tri, p, cos_max, n_top):
    """``mount.ransac_plane``'s rule in numpy: every hypothesis's unit normal (up), the kept
    ones scored on the seeds, the ``n_top`` best (ties: the earlier) decided on ``p``."""
    u = seeds[tri[:, 1]] - seeds[tri[:, 0]]
    w = seeds[tri[:, 2]] - seeds[tri[:, 0]]
    nrm = np.c_[u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1], u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2],
                u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]]
    length = np.sqrt((nrm ** 2).sum(1))
    ok = length > 1e-9
    length = np.where(nrm[:, 2] < 0, -length, length)
    nrm = nrm / np.where(ok, length, 1.0)[:, None]
    ok &= nrm[:, 2] >= cos_max
    off = (nrm * seeds[tri[:, 0]]).sum(1)

    def score(q, h, tol):
        dd = q[:, 0] * nrm[h, 0] + q[:, 1] * nrm[h, 1] + q[:, 2] * nrm[h, 2] - off[h]
        return int((np.abs(dd) < tol).sum() - 2 * (dd < -0.5).sum())

    kept = np.flatnonzero(ok)
    if not kept.size:
        return None, 0
    s = {h: score(seeds, h, 0.15) for h in kept}
    top = sorted(kept, key=lambda h: (-s[h], h))[:n_top]
    full = [score(p, h, 0.1) for h in top]
    return top[int(np.argmax(full))], kept.size


def test_ransac_plane_is_its_rule_in_numpy():
    """The hypothesis ``ransac_plane`` takes, and how many it keeps, are the numpy rule's,
    exactly (its scores read the coordinates as columns of their own), on noisy planes with
    clutter, many ties and seeds that make degenerate or steep hypotheses."""
    from pcground._kernels.mount import ransac_plane

    rng = np.random.default_rng(11)
    cos_max = float(np.cos(np.radians(20.0)))
    for trial in range(12):
        m = int(rng.integers(5, 200))
        xy = rng.uniform(-20, 20, (m, 2))
        z = -1.7 + rng.uniform(-0.05, 0.05) * xy[:, 0] + rng.normal(0, 0.05 * (trial % 3), m)
        seeds = np.c_[xy, z]
        seeds[: m // 5, 2] += rng.uniform(0.5, 3.0, m // 5)   # objects among the seeds
        if trial % 4 == 3:
            seeds[1] = seeds[0]   # a repeated seed: degenerate hypotheses
        seeds = np.ascontiguousarray(seeds)
        p = np.ascontiguousarray(np.r_[seeds, np.c_[rng.uniform(-20, 20, (3000, 2)),
                                                   rng.uniform(-2.5, 1.0, 3000)]])
        tri = rng.integers(0, m, (400, 3))
        normal, off, kept = ransac_plane(seeds, tri, p, cos_max, 10)
        best, n_kept = _ransac_reference(seeds, tri, p, cos_max, 10)
        assert kept == n_kept
        if best is None:
            assert not normal.any()
            continue
        u, w = seeds[tri[best, 1]] - seeds[tri[best, 0]], seeds[tri[best, 2]] - seeds[tri[best, 0]]
        ref = np.cross(u, w)
        ref = ref / (np.linalg.norm(ref) * np.sign(ref[2]))
        np.testing.assert_allclose(normal, ref, rtol=0, atol=1e-12)
        assert abs(off - ref @ seeds[tri[best, 0]]) < 1e-9


def test_smallest_eigvec_is_numpy_eigh_s():
    from pcground._kernels.mount import _smallest_eigvec

    rng = np.random.default_rng(7)
    mats = [np.diag([3.0, 1.0, 2.0]), np.diag([1.0, 1.0, 0.5]), np.diag([2.0, 0.5, 0.5])]
    for _ in range(300):
        a = rng.normal(size=(3, 3)) * rng.uniform(0.01, 100)
        mats.append(a @ a.T)
    plane_like = []
    for _ in range(300):   # ground patches' scatters: two wide axes, one thin, any rotation
        e = rng.normal(size=(3000, 3)) * [rng.uniform(3, 15), rng.uniform(3, 15),
                                          rng.uniform(0.01, 0.3)]
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        plane_like.append((e @ rot.T).T @ (e @ rot.T))
    for m in mats + plane_like:
        v = _smallest_eigvec(np.ascontiguousarray(m))
        w, vecs = np.linalg.eigh(m)
        assert abs(np.linalg.norm(v) - 1.0) < 1e-12
        # an eigenvector of the smallest eigenvalue (either sign)
        np.testing.assert_allclose(m @ v, w[0] * v, atol=1e-8 * max(1.0, abs(w).max()))
        if w[1] - w[0] > 1e-3 * max(1.0, w[2]):   # unique up to sign
            assert abs(abs(v @ vecs[:, 0]) - 1.0) < 1e-9
    for m in plane_like:   # where the fit uses it: eigh's vector to rounding
        v, vecs = _smallest_eigvec(m), np.linalg.eigh(m)[1]
        assert min(np.abs(v - vecs[:, 0]).max(), np.abs(v + vecs[:, 0]).max()) < 1e-13
    for m in (np.zeros((3, 3)), np.eye(3) * 2.0):   # every vector an eigenvector
        np.testing.assert_array_equal(_smallest_eigvec(m), [0.0, 0.0, 1.0])


def _plane_below_in_steps(p, seed, cos_max, n_rad=12, n_sec=16):
    """The fit of ``mount.plane_below`` from its parts, with numpy's eigh."""
    from pcground._kernels.mount import lowest_two, plane_moments, ransac_plane

    low1, low2, count = lowest_two(p, 2.0, 2.0, n_rad, n_sec)
    pick = low2[(count >= 3) & (low2 >= 0)]
    if pick.size < 6:
        pick = low1[low1 >= 0]
    if pick.size < 3:
        return 1, None, None, 0
    seeds = np.ascontiguousarray(p[pick])
    tri = np.random.default_rng(seed).integers(0, len(seeds), size=(400, 3))
    n_vec, c, kept = ransac_plane(seeds, tri, p, cos_max, 10)
    if kept == 0:
        return 2, None, None, 0
    inl = 0
    for tol in (0.2, 0.1):
        cnt, mean, scatter = plane_moments(p, n_vec, c, tol)
        if cnt < 10:
            break
        vecs = np.linalg.eigh(scatter)[1]
        cand = np.ascontiguousarray(vecs[:, 0] if vecs[2, 0] > 0 else -vecs[:, 0])
        if cand[2] < cos_max:
            break
        n_vec, c, inl = cand, float(mean @ cand), int(cnt)
    return 0, n_vec, c, inl


def test_plane_below_in_one_call_is_its_steps():
    """The one-call plane fit (what the helper thread runs) gives the plane of its steps run
    one by one with numpy's eigh, to rounding; and its failures as status codes."""
    from pcground._kernels.mount import plane_below

    rng = np.random.default_rng(3)
    cos_max = float(np.cos(np.radians(20.0)))
    clouds = []
    for tilt in (0.0, 4.0, 12.0):
        n = np.array([np.sin(np.radians(tilt)), 0.02, np.cos(np.radians(tilt))])
        n /= np.linalg.norm(n)
        r = rng.uniform(2, 25, 6000)
        az = rng.uniform(-np.pi, np.pi, 6000)
        x, y = r * np.cos(az), r * np.sin(az)
        z = (-1.73 - n[0] * x - n[1] * y) / n[2] + rng.normal(0, 0.02, 6000)
        z[:800] += rng.uniform(0.3, 2.5, 800)   # clutter above the ground
        clouds.append(np.ascontiguousarray(np.c_[x, y, z]))
    for p in clouds:
        for seed in (0, 5):
            table = _hypothesis_table(seed, 192)
            status, normal, c, inl = plane_below(p, 2.0, 2.0, 12, 16, table, cos_max, 10)
            want = _plane_below_in_steps(p, seed, cos_max)
            assert status == 0 == want[0] and inl == want[3] > 1000
            np.testing.assert_allclose(normal, want[1], rtol=0, atol=1e-12)
            assert abs(c - want[2]) < 1e-12
    # two points: fewer than three seeds; a 45 degree slope: no plane within the tilt; a table
    # without a row for the seed count
    few = np.ascontiguousarray(clouds[0][:2])
    assert plane_below(few, 2.0, 2.0, 12, 16, _hypothesis_table(0, 192), cos_max, 10)[0] == 1
    slope = clouds[0][800:].copy()
    slope[:, 2] = slope[:, 0] + rng.normal(0, 0.01, len(slope))   # 45 degrees everywhere
    assert plane_below(slope, 2.0, 2.0, 12, 16, _hypothesis_table(0, 192), cos_max, 10)[0] == 2
    small = _hypothesis_table(0, 4)
    assert plane_below(clouds[0], 2.0, 2.0, 12, 16, small, cos_max, 10)[0] == 3
    # the table: every row the draw of its seed count, shared read-only
    tab = _hypothesis_table(0, 192)
    assert not tab.flags.writeable and tab.shape == (193, 400, 3)
    np.testing.assert_array_equal(tab[37], np.random.default_rng(0).integers(0, 37, (400, 3)))


def test_wrap_rings_maps_through_a_table_as_map_rings_does():
    from pcground._kernels.rings import wrap_rings
    from pcground.autodetect import _map_rings as map_rings

    rng = np.random.default_rng(5)
    turns = 6
    az = np.concatenate([np.linspace(-np.pi, np.pi, 300, endpoint=False) for _ in range(turns)])
    xyz = np.c_[10 * np.cos(az), 10 * np.sin(az), rng.normal(size=az.size)].astype(np.float32)
    valid = rng.uniform(size=az.size) > 0.1
    ref = (float(np.cos(-np.pi - 0.005)), float(np.sin(-np.pi - 0.005)))   # the scan's start
    raw, none, bad, counts = wrap_rings(xyz, valid, *ref, np.zeros(0, np.int64), 0)
    assert none.size == 0 and bad == 0 and int(raw[-1]) == turns - 1
    np.testing.assert_array_equal(counts, np.bincount(raw))
    # a table that reverses the rings, one that leaves a ring out (-1), one too short and
    # one with an id beyond the beam count: each as map_rings maps the ids
    for table, n_beams in ((np.arange(turns)[::-1].copy(), turns),
                           (np.array([0, 1, -1, 3, 4, 5]), turns),
                           (np.arange(4), turns), (np.arange(turns), 4)):
        r2, mapped, bad, _ = wrap_rings(xyz, valid, *ref, table.astype(np.int64), n_beams)
        want, want_bad = map_rings(raw, table.astype(np.int64), n_beams)
        np.testing.assert_array_equal(r2, raw)
        np.testing.assert_array_equal(mapped, want)
        assert bad == want_bad


def _wrap_rings_reference(xyz, valid, ref_cos, ref_sin):
    """The wrap count by its definition: the diamond angle of every valid point with
    |x| + |y| > 0, a new ring where it falls by more than 2 from one such point to the next."""
    x0, y0 = xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64)
    x, y = x0 * ref_cos + y0 * ref_sin, y0 * ref_cos - x0 * ref_sin
    s = np.abs(x) + np.abs(y)
    use = valid & (s > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(y >= 0, 1.0 - x / s, 3.0 + x / s)[use]
    step = np.zeros(len(xyz), np.int64)
    step[np.flatnonzero(use)[1:]] = (a[:-1] - a[1:]) > 2.0
    return np.cumsum(step).astype(np.int32)


def test_wrap_rings_counts_wraps_as_the_diamond_angle_defines_them():
    """The kernel divides only where the angle can fall by more than half a turn (from y < 0
    to y >= 0); its rings are those of the angle computed at every point: gaps of up to half
    a turn, points on the reference axis (y == 0 on either side), at the origin, invalid ones,
    a scan that starts below the axis, and points where the turn reverses."""
    from pcground._kernels.rings import wrap_rings

    rng = np.random.default_rng(11)
    for trial in range(20):
        turns = int(rng.integers(1, 8))
        az = np.concatenate([np.sort(rng.uniform(-np.pi, np.pi, 200)) for _ in range(turns)])
        keep = rng.uniform(size=az.size) > rng.uniform(0, 0.6)   # gaps
        az = az[keep]
        r = rng.uniform(0.5, 40, az.size)
        xyz = np.c_[r * np.cos(az), r * np.sin(az), rng.normal(size=az.size)]
        k = rng.integers(0, az.size, 12)
        xyz[k[:4], 1] = 0.0                 # on the axis, in front and behind
        xyz[k[4:6], :2] = 0.0               # at the origin
        xyz[k[6:8], 1] = -0.0
        xyz[k[8:], :] = np.nan              # invalid
        xyz = xyz.astype(np.float32)
        valid = np.isfinite(xyz).all(1) & (rng.uniform(size=len(xyz)) > 0.05)
        ref = float(rng.uniform(-np.pi, np.pi)) if trial % 2 else 0.0
        c, s = float(np.cos(ref)), float(np.sin(ref))
        raw, _, _, counts = wrap_rings(xyz, valid, c, s, np.zeros(0, np.int64), 0)
        want = _wrap_rings_reference(xyz, valid, c, s)
        np.testing.assert_array_equal(raw, want)
        # every ring's points (the invalid ones with the ring they take)
        assert counts.dtype == np.int64
        np.testing.assert_array_equal(counts, np.bincount(want))


def test_wrap_finds_a_splinter_ring_from_the_pass_counts():
    """A stray point at the scan's start azimuth late in a turn cuts a ring of three points
    off it: the pass counts it, and _wrap calls it a splinter against the median ring's
    points; without it none is, an invalid stray point makes none, and an empty scan has no
    rings."""
    from pcground._kernels.rings import wrap_rings
    from pcground.autodetect import _wrap

    az = np.concatenate([np.linspace(-np.pi, np.pi, 100, endpoint=False) for _ in range(4)])
    xyz = np.c_[10 * np.cos(az), 10 * np.sin(az), np.zeros(az.size)].astype(np.float32)
    start = -np.pi - 0.005
    valid = np.ones(len(xyz), bool)
    _, n_rings, splinter, _ = _wrap(xyz, valid, start)
    assert (n_rings, splinter) == (4, False)
    # a point at the start azimuth before the second turn's last two: a wrap there and one
    # after them
    stray = np.insert(xyz, 198, xyz[0] * np.float32(1.01), axis=0)
    ref = (float(np.cos(start)), float(np.sin(start)))
    counts = wrap_rings(stray, np.ones(len(stray), bool), *ref, np.zeros(0, np.int64), 0)[3]
    np.testing.assert_array_equal(counts, [100, 98, 3, 100, 100])
    assert _wrap(stray, np.ones(len(stray), bool), start)[1:3] == (5, True)
    # an invalid stray point takes the current ring: no splinter
    v = np.ones(len(stray), bool)
    v[198] = False
    assert _wrap(stray, v, start)[1:3] == (4, False)
    empty = _wrap(np.zeros((0, 3), np.float32), np.zeros(0, bool), start)
    assert empty[0].size == 0 and empty[1:3] == (0, False)

def test_lowest_two_of_a_gathered_sample_are_those_of_the_cloud():
    """lowest_two on the sample gathered from the cloud (float64) gives the cells of the
    cloud's float32 coordinates (numba's float() of a float32 stays float32; the azimuth by
    the encoding's float32 polynomial, which pcground._numpy_forms reproduces) and each
    cell's two lowest points by (z, index), points exactly on the sector edges and on the axes
    included; away from the edges the sectors are math.atan2's."""
    import math

    from numba import njit

    from pcground._kernels.encoding import _atan2_f32
    from pcground._kernels.mount import lowest_two

    @njit(cache=False)
    def cells(xyz, r_min, r_cell, n_rad, n_sec, poly):
        out = np.full(xyz.shape[0], -1, dtype=np.int64)
        for i in range(xyz.shape[0]):
            x = float(xyz[i, 0])   # float32, as numba's float() of a float32 is
            y = float(xyz[i, 1])
            ri = int((math.sqrt(x * x + y * y) - r_min) / r_cell)
            if 0 <= ri < n_rad:
                az = _atan2_f32(y, x) if poly else math.atan2(y, x)
                si = int((az + math.pi) / (2.0 * math.pi) * n_sec)
                out[i] = ri * n_sec + min(n_sec - 1, max(0, si))
        return out

    def reference(xyz, r_min, r_cell, n_rad, n_sec):
        """The cells by the polynomial; per cell the lowest two points by (z, index)."""
        cell = cells(xyz, r_min, r_cell, n_rad, n_sec, True)
        low1 = np.full(n_rad * n_sec, -1, np.int64)
        low2 = low1.copy()
        inside = np.flatnonzero(cell >= 0)
        order = inside[np.lexsort((inside, xyz[inside, 2], cell[inside]))]
        for k in np.unique(cell[inside]):
            mine = order[cell[order] == k]
            low1[k] = mine[0]
            low2[k] = mine[1] if mine.size > 1 else -1
        return low1, low2, np.bincount(cell[inside], minlength=n_rad * n_sec)

    rng = np.random.default_rng(6)
    edges = np.arange(16) * (2 * np.pi / 16) - np.pi
    ang = np.r_[edges, edges + 1e-7, edges - 1e-7, rng.uniform(-np.pi, np.pi, 20000)]
    r = rng.uniform(2.5, 25.0, ang.size)
    p = np.c_[r * np.cos(ang), r * np.sin(ang), rng.normal(size=ang.size)].astype(np.float32)
    p = np.ascontiguousarray(np.r_[p, np.float32([[-5, 0.0, 0], [-5, -0.0, 0], [0, -5, 0],
                                                  [0.0, 5, 0], [-0.0, 5, 0], [5, 5, 0],
                                                  [-5, -5, 0], [10.0, 0.5, 0]])])
    got = lowest_two(p.astype(np.float64), 2.0, 2.0, 12, 16)
    for a, b in zip(got, reference(p, 2.0, 2.0, 12, 16)):
        np.testing.assert_array_equal(a, b)
    # the polynomial's sectors are atan2's but within its error (< 3e-6 rad) of an edge
    az = np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))
    off_edge = np.abs((az + np.pi) / (2 * np.pi / 16) - np.round((az + np.pi) / (2 * np.pi / 16)))
    far = off_edge * (2 * np.pi / 16) > 1e-5
    by_poly, by_atan2 = cells(p, 2.0, 2.0, 12, 16, True), cells(p, 2.0, 2.0, 12, 16, False)
    assert far.sum() > 19000 and np.array_equal(by_poly[far], by_atan2[far])
    assert not np.array_equal(by_poly, by_atan2)   # the edge points: this test reaches them


def test_the_sample_helpers_equal_numpy():
    from pcground._kernels.mount import _median_of
    from pcground.autodetect import _first_valid, _median_above_zero, _median_small

    rng = np.random.default_rng(7)
    for n in range(1, 40):
        for _ in range(30):
            z = rng.normal(size=n) * rng.choice([0.0, 1.0], size=n, p=[0.2, 0.8])
            if n % 2 == 0 and rng.uniform() < 0.3:   # exactly half above zero
                z = np.r_[np.abs(z[: n // 2]) + 1e-3, -np.abs(z[n // 2:])]
            assert _median_above_zero(z) == bool(np.median(z) > 0), z
            assert _median_of(z.copy()) == float(np.median(z))
            assert _median_small(z) == float(np.median(z))
    assert np.isnan(_median_of(np.zeros(0))) and np.isnan(_median_small(np.zeros(0)))
    for v in (np.zeros(0, bool), np.array([False, False]), np.array([False, True, True]),
              np.array([True, False])):
        assert _first_valid(v) == (int(np.argmax(v)) if v.size else 0)


def test_tilted_cone_system_sums_as_its_loop_does():
    """The system is the loop's to the last bit: float32 terms per point, float64 sums in point
    order per ring, then in ring order (the numba kernel it replaced gave exactly these)."""
    from pcground.autodetect import _tilted_cone_system as tilted_cone_system

    rng = np.random.default_rng(11)
    m, n = 400, 5
    xyz = (rng.normal(size=(m, 3)) * [20, 20, 2]).astype(np.float32)
    rings = rng.integers(-1, n + 1, m).astype(np.int32)
    idx = rng.choice(m, 300).astype(np.int64)      # repeats and any order
    cnt = np.zeros(n)
    s = np.zeros((n, 14))   # dd, d, xd, yd, zd, x, y, xx, xy, yy, z, xz, yz
    for i in idx:
        r = rings[i]
        if not 0 <= r < n:
            continue
        x, y, z = xyz[i]
        d = np.sqrt(x * x + y * y)
        cnt[r] += 1.0
        for k, t in enumerate((d * d, d, x * d, y * d, z * d, x, y, x * x, x * y, y * y, z,
                               x * z, y * z)):
            s[r, k] += np.float64(t)
    col = {(0, 0): None, (0, 1): 5, (0, 2): 6, (1, 1): 7, (1, 2): 8, (2, 2): 9}
    want_m, want_b = np.zeros((3, 3)), np.zeros(3)
    for r in range(n):
        if cnt[r] < 5 or not s[r, 0] > 0.0:
            continue
        ad = (s[r, 1], s[r, 2], s[r, 3])
        for a in range(3):
            want_b[a] += s[r, 10 + a] - ad[a] * s[r, 4] / s[r, 0]
            for c in range(3):
                k = col[min(a, c), max(a, c)]
                want_m[a, c] += (cnt[r] if k is None else s[r, k]) - ad[a] * ad[c] / s[r, 0]
    mat, b, counts = tilted_cone_system(xyz, idx, rings, n, 5)
    np.testing.assert_array_equal(counts, cnt)
    np.testing.assert_array_equal(mat, want_m)
    np.testing.assert_array_equal(b, want_b)


def test_map_rings_maps_ids_and_counts_misses():
    from pcground.autodetect import _map_rings

    raw = np.array([0, 1, 2, 3, -1, 7, 2], np.int32)
    table = np.array([2, -1, 0, 9], np.int64)
    top, n_bad = _map_rings(raw, table, 4)
    assert top.dtype == np.int32
    np.testing.assert_array_equal(top, [2, -1, 0, -1, -1, -1, 0])
    assert n_bad == 4


def test_tilted_cone_system_skips_rings_without_range():
    """Points all on the z axis (d = 0) leave no ring slope to eliminate: the ring is left out,
    never a division by zero."""
    from pcground.autodetect import _tilted_cone_system as tilted_cone_system

    xyz = np.c_[np.zeros(20), np.zeros(20), np.arange(20.0)].astype(np.float32)
    mat, b, cnt = tilted_cone_system(xyz, np.arange(20, dtype=np.int64),
                                     np.zeros(20, np.int32), 1, 5)
    assert cnt[0] == 20 and not mat.any() and not b.any()


def test_ransac_frame_auto(kitti_like):
    """frame="auto" puts the cloud in its detected sensor frame: a cloud whose ground is at
    z = 0 gets the plane the sensor-frame cloud gets; frame="cloud" keeps the reference
    behaviour (no detection)."""
    cloud, ground = kitti_like
    lifted = as_cloud(cloud.xyz + np.float32([0, 0, 1.73]), intensity=cloud.intensity)
    auto = pcground.segment_ground(lifted, "ransac")   # the default: frame="auto"
    ref = pcground.segment_ground(cloud, "ransac", frame="cloud")
    assert auto.params["detected"]["origin_z"] == pytest.approx(1.73, abs=0.05)
    assert np.mean(auto.mask != ref.mask) <= 0.01
    plain = pcground.segment_ground(lifted, "ransac", frame="cloud")
    assert "detected" not in plain.params
    with pytest.raises(ValueError, match="frame"):
        pcground.make_segmenter("ransac", frame="sensor")


def test_scan_order_rings_are_cut_where_the_sweeps_start():
    """Without a ring field the scan-order rings used to be cut at the first valid point's
    azimuth; when the top laser sees only sky at the start of its sweep, that cut put the
    first 45 deg of every laser into the ring before (here z0 0.93 instead of 0.8, sensor
    height 1.02 instead of 0.89). The re-cut puts them back."""
    from pcground.autodetect import beam_structure

    cloud, _ = sim.scan(sim.scenes.suburban(seed=8), sensor="VLP-16", seed=8,
                        mount=sim.Mount(height=0.9, pitch_deg=2.0))
    true = np.asarray(cloud.attrs["ring"])
    bare = as_cloud(cloud.xyz + np.float32([0, 0, 0.8]), intensity=cloud.intensity)
    st = beam_structure(bare)
    assert st.source == "scan_order" and st.n == 16 and st.spread < 0.05
    s = detect_setup(bare)
    assert np.mean(s.rings == true) > 0.99
    assert s.origin_z == pytest.approx(0.8, abs=0.03)
    assert s.height == pytest.approx(detect_setup(cloud).height, abs=0.03)


# --------------------------------------------------------------------------------------------
# SetupTracker: the sensor of earlier frames, verified on each


def _same_setup(a, b):
    assert a.sensor.name == b.sensor.name
    np.testing.assert_array_equal(a.rings, b.rings)
    assert (a.origin_z, a.height, a.roll_deg, a.pitch_deg) == \
        (b.origin_z, b.height, b.roll_deg, b.pitch_deg)
    assert a.sources == b.sources


@pytest.mark.parametrize("ring_field", [True, False])
def test_a_tracked_stream_detects_what_each_frame_alone_does(ring_field):
    from pcground.autodetect import SetupTracker

    tr = SetupTracker()
    for seed in range(4):
        cloud, _ = sim.scan(sim.scenes.suburban(seed=seed), sensor="HDL-64E", seed=seed)
        if not ring_field:
            cloud = as_cloud(cloud.xyz, intensity=cloud.intensity)
        alone = detect_setup(cloud)
        tracked = detect_setup(cloud, tracker=tr)
        _same_setup(alone, tracked)
        assert tracked.details.get("setup_tracked", False) == (seed > 0)
        assert "setup_tracked" not in alone.details
    assert (tr.hits, tr.misses) == (3, 1)
    assert tr.sensor.name == "HDL-64E"


def test_a_tracker_redetects_another_sensor_and_a_moved_optical_centre(kitti_like):
    from pcground.autodetect import SetupTracker

    cloud, _ = kitti_like
    scan_order = as_cloud(cloud.xyz, intensity=cloud.intensity)
    tr = SetupTracker()
    detect_setup(scan_order, tracker=tr)
    # the same scan with the ground at z = 0: the cones meet 1.73 m up, not where remembered
    up = as_cloud(cloud.xyz + np.float32([0, 0, 1.73]), intensity=cloud.intensity)
    s = detect_setup(up, tracker=tr)
    assert "setup_tracked" not in s.details and tr.misses == 2
    assert abs(s.origin_z - 1.73) < 0.05
    # then a 16-beam sensor: another ring count
    vlp, _ = sim.scan(sim.scenes.suburban(seed=5), sensor="VLP-16", seed=5)
    s = detect_setup(as_cloud(vlp.xyz, intensity=vlp.intensity), tracker=tr)
    assert s.sensor.name == "VLP-16" and tr.misses == 3 and tr.hits == 0
    # a given profile is another key: what was detected without it is not taken
    s = detect_setup(scan_order, "HDL-64E", tracker=tr)
    assert "setup_tracked" not in s.details and tr.misses == 4


def test_a_tracker_does_not_remember_a_structure_it_cannot_verify():
    from pcground.autodetect import SetupTracker

    cloud, _ = sim.scan(sim.scenes.suburban(seed=2), sensor="HDL-64E", seed=2)
    shuffled = as_cloud(cloud.xyz[np.random.default_rng(0).permutation(len(cloud))])
    tr = SetupTracker()
    for _ in range(2):  # no ring structure: the elevation histogram, each frame in full
        s = detect_setup(shuffled, tracker=tr)
        assert "setup_tracked" not in s.details
    assert tr.sensor is None and tr.hits == 0


def test_segmenters_track_their_sensor_unless_told_not_to():
    clouds = [as_cloud(sim.scan(sim.scenes.urban(seed=s), sensor="HDL-64E", seed=s)[0].xyz)
              for s in range(3)]
    on = pcground.make_segmenter("ring_breakpoint")
    off = pcground.make_segmenter("ring_breakpoint")
    off.track_setup = False
    for c in clouds:
        a, b = on.segment(c), off.segment(c)
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_array_equal(a.score, b.score)
    assert (on.setup_tracker.hits, on.setup_tracker.misses) == (2, 1)
    assert off.setup_tracker is None
    assert pcground.make_segmenter("ring_breakpoint").setup_tracker.hits == 0  # per segmenter


def test_detect_setup_calls_then_once_the_plane_fit_is_handed_over(kitti_like, monkeypatch):
    """``then`` runs once, right after the ground-plane fit went to the helper thread and
    before the ring structure is searched; not where nothing is detected."""
    import pcground.autodetect as ad

    events = []
    real_run, real_beam = ad.run_beside, ad.beam_structure

    def run(n, fn, *a, **k):
        events.append("plane")
        return real_run(n, fn, *a, **k)

    def beam(c):
        events.append("rings")
        return real_beam(c)

    monkeypatch.setattr(ad, "run_beside", run)
    monkeypatch.setattr(ad, "beam_structure", beam)
    cloud = kitti_like[0]
    ref = detect_setup(cloud)
    events.clear()
    got = detect_setup(cloud, then=lambda: events.append("then"))
    assert events == ["plane", "then", "rings"]
    assert (got.sensor.name, got.height, got.roll_deg) == (ref.sensor.name, ref.height,
                                                           ref.roll_deg)
    events.clear()   # the mounting given: no plane fit, then still before the rings
    detect_setup(cloud, sensor_height=1.73, roll_deg=0.0, pitch_deg=0.0,
                 then=lambda: events.append("then"))
    assert events == ["then", "rings"]
    events.clear()   # too few points: nothing detected, nothing called
    detect_setup(cloud.xyz[:10], then=lambda: events.append("then"))
    assert events == []


def test_real_kitti_frames_tracked_as_detected_alone():
    from pcground.autodetect import SetupTracker

    from conftest import data_path

    files = sorted(data_path("semantickitti").glob("*.bin"))
    tr = SetupTracker()
    for f in files:
        c = as_cloud(pcground.io.read_kitti_bin(f))
        _same_setup(detect_setup(c), detect_setup(c, tracker=tr))
    assert tr.hits == len(files) - 1


@pytest.mark.parametrize("shift, step", [(1, 1), (0, 2), (5, 3)])
def test_a_ring_field_counted_from_one_or_with_a_stride_is_the_sensor_s(kitti_like, shift,
                                                                          step):
    """Laser numbers from 1 (65 ids for an HDL-64E) or every other id are the 64 rings, not a
    65- or 127-beam sensor (which would send the CNN to its fallback)."""
    cloud, _ = kitti_like
    pts = cloud.to_numpy(("intensity", "ring"))
    ref = pcground.segment_ground(pts, method="cnn")
    odd = pts.copy()
    odd[:, 4] = pts[:, 4] * step + shift
    res = pcground.segment_ground(odd, method="cnn")
    det = res.params["detected"]
    assert det["sensor"] == "HDL-64E" and det["sources"]["rings"] == "ring_field"
    assert "fallback_used" not in res.params
    np.testing.assert_array_equal(res.mask, ref.mask)
    # a tracked stream takes the same numbering frame after frame
    seg = pcground.make_segmenter("cnn")
    for _ in range(3):
        again = seg.segment(odd)
        np.testing.assert_array_equal(again.mask, ref.mask)
    assert seg.setup_tracker.hits == 2


def test_a_ring_field_with_a_dead_beam_keeps_its_numbering(kitti_like):
    """An empty id inside the span (a laser that returned nothing) is not renumbered away."""
    cloud, _ = kitti_like
    pts = cloud.to_numpy(("intensity", "ring"))
    keep = pts[:, 4] != 0  # the top laser dead: ids 1..63 of 64
    res = pcground.segment_ground(pts[keep], method="cnn")
    det = res.params["detected"]
    assert det["sensor"] == "HDL-64E" and "fallback_used" not in res.params
    rings = pcground.autodetect.detect_setup(pts[keep]).rings
    assert rings.min() == 1 and rings.max() == 63  # the top beam stays ring 0, unseen


@pytest.mark.parametrize("stray", [200, 64, 1000])
def test_a_ring_field_with_stray_ids_keeps_its_sensor(kitti_like, stray):
    """A few points with a garbage ring id beyond the sensor's (a driver's glitch) are not
    beams of their own: the field stays the HDL-64E's, the CNN runs, and those points take the
    beam nearest their elevation."""
    cloud, _ = kitti_like
    pts = cloud.to_numpy(("intensity", "ring"))
    bad = np.arange(100, len(pts), len(pts) // 7)[:7]
    pts[bad, 4] = stray
    res = pcground.segment_ground(pts, method="cnn")
    det = res.params["detected"]
    assert det["sensor"] == "HDL-64E" and "fallback_used" not in res.params, det
    setup = pcground.autodetect.detect_setup(pts)
    clean = pcground.autodetect.detect_setup(cloud.to_numpy(("intensity", "ring")))
    good = np.ones(len(pts), bool)
    good[bad] = False
    np.testing.assert_array_equal(setup.rings[good], clean.rings[good])
    assert (np.abs(setup.rings[bad] - clean.rings[bad]) <= 1).all()   # the nearest beam
    # as many points as a real beam holds are a beam: not dropped as stray
    from pcground.autodetect import _ring_field_ids

    ring = cloud.ring.copy()
    ring[ring == 5] = stray
    raw, n = _ring_field_ids(ring)
    assert n == stray + 1 and (raw == stray).sum() == (cloud.ring == 5).sum()


@pytest.mark.parametrize("name", ["HDL-64E", "HDL-32E", "VLP-16"])
def test_a_ring_field_out_of_elevation_order_is_ordered_by_its_angles(name):
    """Laser numbers (a ``laser_id`` field: the HDL-32E's and HDL-64E's lasers interleave in
    elevation) give the rings of the elevation-ordered field, not a custom sensor whose rows
    the CNN would read shuffled."""
    cloud, _ = sim.scan(sim.scenes.urban(seed=5), sensor=name, seed=5)
    pts = cloud.to_numpy(("intensity", "ring"))
    perm = np.random.default_rng(1).permutation(int(pts[:, 4].max()) + 1)
    shuffled = pts.copy()
    shuffled[:, 4] = perm[pts[:, 4].astype(int)]
    a, b = detect_setup(pts), detect_setup(shuffled)
    assert b.sensor.name == name and b.sources["sensor"] == "matched(ring_field)"
    assert "not in elevation order" in b.details["ring_order"]
    np.testing.assert_array_equal(a.rings, b.rings)
    seg = pcground.make_segmenter("cnn")
    ref = pcground.segment_ground(pts, method="cnn")
    for _ in range(3):  # tracked frame after frame like an ordered field
        np.testing.assert_array_equal(seg.segment(shuffled).mask, ref.mask)
    assert seg.setup_tracker.hits == 2


def test_order_tolerance():
    from pcground.autodetect import ORDER_TOLERANCE_DEG, _monotonic

    falling = -np.arange(10, dtype=float)
    assert _monotonic(falling) and _monotonic(-falling)
    near = falling.copy()
    near[4] -= 1.0 + ORDER_TOLERANCE_DEG / 2  # two near beams a hair out of order
    assert _monotonic(near)
    far = falling.copy()
    far[4] -= 1.0 + 2 * ORDER_TOLERANCE_DEG
    assert not _monotonic(far)
    interleaved = np.array([-30.67, -9.33, -29.33, -8.0, -28.0, -6.67])  # HDL-32E laser ids
    assert not _monotonic(interleaved)


def test_match_fan_takes_the_profile_that_fits_both_ways():
    from pcground.autodetect import match_fan

    hdl = np.asarray(get_sensor("HDL-64E").elevation_deg)
    rng = np.random.default_rng(0)
    # the peaks of an elevation histogram: every beam, a few split in two, the lowest unseen
    peaks = np.concatenate([hdl[:-3], hdl[rng.choice(61, 10, replace=False)] + 0.12])
    prof, err, w = match_fan(peaks + rng.normal(0, 0.02, peaks.size))
    assert prof.name == "HDL-64E" and err < 0.1 and w < 0.2
    vlp = np.asarray(get_sensor("VLP-16").elevation_deg)
    assert match_fan(vlp)[0].name == "VLP-16"
    assert match_fan(np.array([1.0]))[0] is None


def test_a_shuffled_scan_is_detected_from_its_elevation_histogram():
    """Point order lost (a filter that reorders) and no ring field: the histogram's peaks name
    the sensor; before, a KITTI frame's split peaks named a VLS-128 and the CNN fell back."""
    rng = np.random.default_rng(2)
    for name in ("HDL-64E", "HDL-32E", "VLP-16"):
        cloud, _ = sim.scan(sim.scenes.suburban(seed=4), sensor=name, seed=4)
        pts = cloud.to_numpy(("intensity",))[rng.permutation(len(cloud))]
        s = detect_setup(pts)
        assert s.sensor.name == name and s.sources["sensor"] == "matched(elevation_histogram)"


def test_a_shuffled_kitti_frame_keeps_the_cnn():
    from pcground.evaluation import evaluate

    from conftest import data_path

    pts = pcground.io.read_kitti_bin(data_path("semantickitti", "seq00_000000.bin"))
    gt = pcground.io.read_ground_truth(data_path("semantickitti", "seq00_000000.label"),
                                       len(pts))
    perm = np.random.default_rng(0).permutation(len(pts))
    res = pcground.segment_ground(pts[perm], method="cnn")
    assert res.params["detected"]["sensor"] == "HDL-64E" and "fallback_used" not in res.params
    ordered = evaluate(pcground.segment_ground(pts, method="cnn"), gt).f1
    assert evaluate(res.mask, gt[perm], valid=res.valid).f1 > ordered - 0.005


@pytest.mark.parametrize("roll, pitch", [(180.0, 0.0), (178.0, 3.0)])
def test_a_sensor_mounted_upside_down(roll, pitch):
    """Its ground lies above it in its own frame: the mounting is found turned over (before,
    a plane far below was taken and F1 fell to 0.02), and the methods segment as upright."""
    from pcground.evaluation import evaluate

    cloud, ground = sim.scan(sim.scenes.suburban(seed=3), sensor="VLP-16", seed=3,
                             mount=sim.Mount(roll_deg=roll, pitch_deg=pitch))
    pts = cloud.to_numpy(("intensity",))
    s = detect_setup(pts)
    assert abs(abs(s.roll_deg) - abs(roll)) < 1.0 and abs(s.pitch_deg - pitch) < 1.0
    assert s.height == pytest.approx(get_sensor("VLP-16").mount_height, abs=0.1)
    assert evaluate(pcground.segment_ground(pts, method="polar_grid"), ground).f1 > 0.95


def test_a_low_sensor_among_walls_is_not_turned_over():
    cloud, ground = sim.scan(sim.scenes.urban(seed=3), sensor="VLP-16", seed=3,
                             mount=sim.Mount(height=0.3))
    s = detect_setup(cloud.to_numpy(("intensity",)))
    assert abs(s.roll_deg) < 1.0 and s.height == pytest.approx(0.3, abs=0.05)


@pytest.fixture
def rows_kernel_ready(two_free_cores):
    """The raw-rows plane sample's kernel compiled in this process (numba's JIT) or ahead, so
    that start_plane_fit applies (it starts nothing that would compile)."""
    from pcground._kernels import aot, kernels

    kernels("mount", "plane_sample_rows")(np.zeros((8, 4), np.float32), 1, 2.0, 25.0, 10)
    aot._jit_ready.clear()
    yield two_free_cores
    aot._jit_ready.clear()


def _raw(cloud) -> np.ndarray:
    """x, y, z, intensity of a simulated scan as one float32 (N, 4) array (a KITTI scan)."""
    return np.ascontiguousarray(np.column_stack([cloud.xyz, cloud.intensity]), np.float32)


def _raw_variants(a: np.ndarray):
    rng = np.random.default_rng(0)
    nan_rows = a.copy()
    nan_rows[rng.integers(0, len(a), 3000)] = np.nan
    bad = a.copy()
    bad[rng.integers(0, len(a), 2000), 3] = np.inf      # invalid by its intensity
    bad[rng.integers(0, len(a), 2000), :3] = 0.0        # all-zero coordinates
    sparse = a[np.hypot(a[:, 0], a[:, 1]) > 24.0]       # few points in 2-25 m: every point
    ring = np.column_stack([a, np.arange(len(a)) % 64]).astype(np.float32)   # (N, 5)
    wide = np.column_stack([a, a]).astype(np.float32)[:, :4]   # rows of a wider array
    return {"plain": a, "nan rows": nan_rows, "invalid rows": bad, "sparse": sparse,
            "(N, 5)": ring, "strided": wide}


def test_plane_sample_from_the_raw_rows_is_the_sample_of_the_copy(kitti_like):
    """plane_sample_rows gives the very sample _plane_sample takes from as_cloud's copy and
    its valid rows, point for point (so the early fit is the detection's fit)."""
    from pcground._kernels import kernels
    from pcground.autodetect import _PLANE_POINTS, _plane_sample, _stride

    rows = kernels("mount", "plane_sample_rows")
    for name, a in _raw_variants(_raw(kitti_like[0])).items():
        c = as_cloud(a)
        got = rows(a, _stride(len(a), _PLANE_POINTS), 2.0, 25.0, _PLANE_POINTS)
        ref = _plane_sample(c.xyz, c.valid)
        assert got.dtype == np.float64 and got.shape[1] == 3, name
        np.testing.assert_array_equal(got, ref, err_msg=name)
    far = _raw(kitti_like[0])
    far = far[np.hypot(far[:, 0], far[:, 1]) > 26.0]
    assert rows(far, _stride(len(far), _PLANE_POINTS), 2.0, 25.0, _PLANE_POINTS).shape == (0, 3)


def test_plane_fit_started_from_the_raw_array_is_the_detections(kitti_like, rows_kernel_ready):
    """start_plane_fit runs the fit on the helper thread from the raw array; detect_setup
    with it gives the setup it detects alone; it does not apply to other inputs or without
    a free core."""
    from pcground.autodetect import start_plane_fit

    a = _raw(kitti_like[0])
    for name, b in _raw_variants(a).items():
        if name in ("sparse", "strided"):
            continue   # too few points for the ring structure; rows of another layout
        job = start_plane_fit(b)
        assert job is not None and job.started, name
        alone, early = detect_setup(as_cloud(b)), detect_setup(as_cloud(b), plane=job)
        _same_setup(alone, early)
        assert early.details["plane_inliers"] == alone.details["plane_inliers"], name
    for other in (a.astype(np.float64), a[:, :3].copy(), a[:1000], as_cloud(a), list(a[:5])):
        assert start_plane_fit(other) is None
    rows_kernel_ready.set_kernel_threads(1)
    assert start_plane_fit(a) is None


def test_an_early_plane_fit_without_enough_points_raises_the_detections_error(kitti_like,
                                                                             rows_kernel_ready):
    from pcground.autodetect import start_plane_fit

    a = _raw(kitti_like[0])
    far = np.concatenate([a[np.hypot(a[:, 0], a[:, 1]) > 26.0]] * 8)   # nothing in 2-25 m
    assert len(far) >= 20000
    with pytest.raises(DetectionError) as alone:
        detect_setup(as_cloud(far))
    with pytest.raises(DetectionError) as early:
        detect_setup(as_cloud(far), plane=start_plane_fit(far))
    assert str(early.value) == str(alone.value)
    assert "sensor_height" in str(early.value)


def test_segment_starts_the_plane_fit_before_the_input_copy(kitti_like, rows_kernel_ready,
                                                            monkeypatch):
    """A segmenter given a raw KITTI-style array fits the ground plane from it on the helper
    thread from its second frame on (the same result as from the Cloud); not where the
    mounting is given."""
    import pcground.autodetect as ad

    calls = []
    real = ad._fit_rows
    monkeypatch.setattr(ad, "_fit_rows", lambda p: calls.append(len(p)) or real(p))
    a = _raw(kitti_like[0])
    seg = pcground.make_segmenter("polar_grid")
    first = seg.segment(a)
    assert calls == []   # a segmenter's first frame: the detection's own fit
    got = seg.segment(a)
    assert calls == [len(a)]
    np.testing.assert_array_equal(got.score, first.score)
    ref_seg = pcground.make_segmenter("polar_grid")
    ref_seg.segment(as_cloud(a))
    ref = ref_seg.segment(as_cloud(a))   # tracked, as the second frame above
    assert calls == [len(a)]   # a Cloud: the detection's own fit
    np.testing.assert_array_equal(got.mask, ref.mask)
    np.testing.assert_array_equal(got.score, ref.score)
    assert got.params["detected"] == ref.params["detected"]
    given = pcground.make_segmenter("polar_grid", sensor_height=1.73, roll_deg=0.0,
                                    pitch_deg=0.0)
    given.segment(a)
    given.segment(a)
    assert calls == [len(a)]
