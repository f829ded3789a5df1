"""The per-point refinement: height above a locally fitted ground, and its gate."""

import numpy as np
import pytest

from pcground.cnn.inference import refine_scores


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-30, 30, (20000, 2))
    ground = np.c_[xy, 0.05 * xy[:, 0] - 1.7 + rng.normal(0, 0.01, len(xy))]
    # a car-sized box whose lower part a network might call ground: 0.1-1.5 m above the slope
    box_xy = np.c_[rng.uniform(10, 14, 800), rng.uniform(2, 4, 800)]
    box = np.c_[box_xy, 0.05 * box_xy[:, 0] - 1.7 + rng.uniform(0.1, 1.5, 800)]
    xyz = np.vstack([ground, box]).astype(np.float32)
    is_box = np.r_[np.zeros(len(ground), bool), np.ones(len(box), bool)]
    return xyz, is_box


def test_height_above_ground_follows_a_sloped_plane():
    from pcground._kernels.refine import height_above_ground

    xyz, is_box = _scene()
    score_ground = np.ones(len(xyz), bool)   # the box too: the fit must reject it
    edges = np.array([0.0, 10.0, 20.0, 45.0])
    dz = height_above_ground(xyz, score_ground, edges, 8, 30, 0.15, 4)
    assert dz.dtype == np.float32 and dz.shape == (len(xyz),)
    g = dz[~is_box & np.isfinite(dz)]
    assert np.abs(np.median(g)) < 0.01 and np.percentile(np.abs(g), 99) < 0.05
    true_h = xyz[is_box, 2] - (0.05 * xyz[is_box, 0] - 1.7)
    np.testing.assert_allclose(dz[is_box], true_h, atol=0.05)
    far = np.hypot(xyz[:, 0], xyz[:, 1]) >= 45.0
    assert np.isnan(dz[far]).all()   # outside the cells


def test_refine_scores_removes_points_above_the_local_ground():
    xyz, is_box = _scene(1)
    score = np.full(len(xyz), 0.9, np.float32)
    out = refine_scores(xyz, score, 0.5, height=0.3)
    h = xyz[:, 2] - (0.05 * xyz[:, 0] - 1.7)
    # where the box outnumbers the ground under it the plane settles a little above the ground
    assert (out[is_box & (h > 0.6)] == 0).all() and (out[is_box & (h > 0.4)] == 0).mean() > 0.9
    assert (out[is_box & (h < 0.2)] > 0.8).all()
    assert (out[~is_box] > 0.85).mean() > 0.999
    assert refine_scores(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), 0.5, 0.3).size == 0
    with pytest.raises(ValueError, match="positive"):
        refine_scores(xyz, score, 0.5, height=-1)


def test_refine_scores_takes_the_cells_computed_beforehand():
    from pcground.cnn.inference import refine_cells

    xyz, _ = _scene(2)
    score = np.random.default_rng(2).uniform(0, 1, len(xyz)).astype(np.float32)
    cells = refine_cells(xyz)
    cell, start = cells
    assert cell.dtype == np.int32 and cell.shape == (len(xyz),)
    far = np.hypot(xyz[:, 0], xyz[:, 1]) >= 120.0
    assert (cell[far] == -1).all() and (cell[~far] >= 0).all()
    # start: the points in the cells before each cell
    n_cells = start.size - 1
    np.testing.assert_array_equal(
        start, np.r_[0, np.cumsum(np.bincount(cell[cell >= 0], minlength=n_cells))])
    np.testing.assert_array_equal(refine_scores(xyz, score, 0.5, 0.3, cells=cells),
                                  refine_scores(xyz, score, 0.5, 0.3))
    with pytest.raises(ValueError, match="cells must be int32"):
        refine_scores(xyz, score, 0.5, 0.3, cells=cells._replace(cell=cell[:-1]))
    with pytest.raises(ValueError, match="cells must be int32"):
        refine_scores(xyz, score, 0.5, 0.3, cells=cells._replace(cell=cell.astype(np.int64)))
    with pytest.raises(ValueError, match="RefineCells"):
        refine_scores(xyz, score, 0.5, 0.3, cells=cell)
    with pytest.raises(ValueError, match="start must be int64"):
        refine_scores(xyz, score, 0.5, 0.3, cells=cells._replace(start=start[:-1]))
    # the cells of another cloud of as many points: refused in the kernel, nothing written
    # beyond a cell's count
    other = refine_cells(np.roll(xyz, 1, axis=1) * np.float32(3.0))
    with pytest.raises(ValueError, match="refine cells"):
        refine_scores(xyz, np.ones(len(xyz), np.float32), 0.5, 0.3,
                      cells=cells._replace(start=other.start))
    with pytest.raises(ValueError, match="xyz must be"):
        refine_scores(xyz[:-1], score, 0.5, 0.3)


def test_refine_bins_is_refine_scores_of_the_back_projected_bins():
    """The CNN's refinement from its bins (the back-projection inside the refinement's kernel):
    bit for bit refine_scores of the points' back-projected scores, with the bins as
    ground_scores makes them (NaN 0, the rest clipped into [0, 1]) and 0 for a point without a
    bin (-1, or an index beyond the image); its inputs checked."""
    from pcground.cnn.inference import _in_unit_range, refine_bins, refine_cells
    from pcground.encoding import backproject

    xyz, is_box = _scene(4)
    rng = np.random.default_rng(4)
    prob = rng.uniform(0.0, 1.0, (16, 40)).astype(np.float32)
    index = rng.integers(0, prob.size, len(xyz)).astype(np.int32)
    # the box's points in bins of their own that score ground: the gate must act
    box_bins = rng.integers(0, 40, is_box.sum())
    index[is_box] = box_bins
    prob.reshape(-1)[:40] = 0.95
    index[rng.random(len(xyz)) < 0.02] = -1
    index[:3] = prob.size + np.arange(3)   # beyond the image: no bin
    bad = prob.copy()
    bad.reshape(-1)[[50, 51, 52, 53]] = [np.nan, 1.5, -0.25, np.inf]
    cells = refine_cells(xyz)
    for p in (prob, bad):
        want = refine_scores(xyz, backproject(_in_unit_range(p), index, fill=0.0), 0.5, 0.3,
                             cells=cells)
        got = refine_bins(xyz, p, index, 0.5, 0.3, cells=cells)
        assert got.dtype == np.float32 and got.shape == (len(xyz),)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(refine_bins(xyz, p, index, 0.5, 0.3), want)  # own cells
    assert (got[is_box] < 0.5).mean() > 0.5 and np.isfinite(got).all()
    assert (got[:3] == 0).all() and (got[index == -1] == 0).all()
    assert refine_bins(np.zeros((0, 3), np.float32), prob, np.zeros(0, np.int32), 0.5,
                       0.3).shape == (0,)
    with pytest.raises(ValueError, match="xyz must be"):
        refine_bins(xyz[:-1], prob, index, 0.5, 0.3)
    with pytest.raises(ValueError, match="bin index must be 1-D"):
        refine_bins(xyz, prob, index[:, None], 0.5, 0.3)
    with pytest.raises(ValueError, match=r"bin probabilities must be \(R, C\)"):
        refine_bins(xyz, prob.reshape(-1), index, 0.5, 0.3)
    with pytest.raises(ValueError, match="cells must be int32"):
        refine_bins(xyz, prob, index, 0.5, 0.3, cells=refine_cells(xyz[:-1]))
    with pytest.raises(ValueError, match="positive"):
        refine_bins(xyz, prob, index, 0.5, band=0.0, height=0.3)


def test_gate_bins_kernel_refuses_ids_of_another_number_of_points():
    """The kernel itself checks the bin and cell ids' lengths (no read beyond an array)."""
    from pcground._kernels.refine import gate_bins
    from pcground.cnn.inference import REFINE_ITERATIONS, refine_cells

    xyz, _ = _scene(5)
    cell, start = refine_cells(xyz)
    pred = np.full(10, 0.9, np.float32)
    with pytest.raises(ValueError, match="refine bins"):
        gate_bins(xyz, pred, np.zeros(len(xyz) - 1, np.int32), cell, start, np.float32(0.5),
                  0.3, 0.1, 30, 0.15, REFINE_ITERATIONS)
    with pytest.raises(ValueError, match="refine bins"):
        gate_bins(xyz, pred, np.zeros(len(xyz), np.int32), cell[:-1], start, np.float32(0.5),
                  0.3, 0.1, 30, 0.15, REFINE_ITERATIONS)


def _refine_reference(xyz, score, threshold, height, band=0.1, min_points=30, inlier=0.15):
    """refine_scores in plain numpy: each cell's least-squares plane of its points scoring
    >= threshold, refitted to the points from 1 m below to ``inlier`` above it until they stay
    the same (at most REFINE_ITERATIONS refits), then the height gate."""
    from pcground.cnn.inference import REFINE_ITERATIONS, refine_cells

    cell, _ = refine_cells(xyz)
    p = xyz.astype(np.float64)
    out = score.copy()
    for k in np.unique(cell[cell >= 0]):
        members = np.flatnonzero(cell == k)
        fit = members[score[members] >= threshold]
        keep = np.ones(len(fit), bool)
        plane = None
        for _ in range(REFINE_ITERATIONS + 1):
            if keep.sum() < min_points:
                plane = None
                break
            q = p[fit[keep]]
            new = np.linalg.lstsq(np.c_[np.ones(len(q)), q[:, :2]], q[:, 2], rcond=None)[0]
            res = p[fit, 2] - (new[0] + new[1] * p[fit, 0] + new[2] * p[fit, 1])
            plane, nxt = new, (res <= inlier) & (res >= -1.0)
            if np.array_equal(nxt, keep):
                break
            keep = nxt
        if plane is None:
            continue
        above = p[members, 2] - (plane[0] + plane[1] * p[members, 0] + plane[2] * p[members, 1])
        gate = np.clip((height + band / 2 - above) / band, 0.0, 1.0)
        out[members] = np.where(score[members] > 0, score[members] * gate, score[members])
    return out.astype(np.float32)


def test_refine_scores_match_their_reference_in_scan_order_and_shuffled():
    """Scan order sends runs of points into one cell (the kernels keep a run's count and slot
    in registers); shuffled, the cells change from point to point: the same planes and gate
    both ways, and as the plain-numpy reference."""
    from pcground.cnn.inference import refine_cells

    xyz, _ = _scene(3)
    rng = np.random.default_rng(3)
    score = rng.uniform(0.2, 1.0, len(xyz)).astype(np.float32)
    score[rng.random(len(xyz)) < 0.05] = 0.0
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    order = np.lexsort((np.hypot(xyz[:, 0], xyz[:, 1]), np.round(az * 40)))  # runs of a cell
    xs, ss = np.ascontiguousarray(xyz[order]), score[order]
    cell, start = refine_cells(xs)
    assert np.count_nonzero(np.diff(cell)) < len(cell) // 5   # mostly runs
    np.testing.assert_array_equal(
        start, np.r_[0, np.cumsum(np.bincount(cell[cell >= 0], minlength=start.size - 1))])
    ordered = refine_scores(xs, ss, 0.5, 0.3)
    shuffled = refine_scores(xyz, score, 0.5, 0.3)
    np.testing.assert_allclose(ordered, shuffled[order], atol=2e-5)
    np.testing.assert_allclose(shuffled, _refine_reference(xyz, score, 0.5, 0.3), atol=2e-5)
    assert (shuffled < score - 0.5).sum() > 200   # the box's points gated: the test sees it


def test_cnn_takes_the_refinement_cells_started_during_the_detection(urban_scan,
                                                                     monkeypatch):
    """The CNN starts the refinement's cells of the valid points during the detection and
    takes them where the network sees those very points; where it levels or shifts them
    (a mounting outside what training covered) it computes the cells of what it sees."""
    import pcground
    from pcground.cnn import inference
    from pcground.cnn.segmenter import HEIGHT_ENVELOPE

    seen = []
    real = inference.refine_cells
    monkeypatch.setattr(inference, "refine_cells", lambda xyz: seen.append(xyz) or real(xyz))
    cloud = urban_scan[0]
    seg = pcground.make_segmenter("cnn")
    if seg.refine_height is None:
        pytest.skip("the default weights run without the refinement")
    a = seg.segment(cloud)
    assert len(seen) == 1 and len(seen[0]) == int(a.valid.sum())
    off = pcground.make_segmenter("cnn", refine_height=0)
    seen.clear()
    off.segment(cloud)
    assert seen == []                                   # no refinement: no cells at all
    # the same scan from a sensor mounted higher than the training's envelope: levelled and
    # shifted for the network, so the cells of the early job are not of its points
    high = cloud.xyz - np.float32([0.0, 0.0, HEIGHT_ENVELOPE + 1.0])
    seen.clear()
    b = seg.segment(np.c_[high, cloud.intensity])
    assert len(seen) == 2 and seen[1] is not seen[0]
    np.testing.assert_array_equal(b.score, pcground.make_segmenter("cnn").segment(
        np.c_[high, cloud.intensity]).score)


def test_cnn_takes_the_azimuth_positions_started_during_the_detection(urban_scan,
                                                                     monkeypatch):
    """The CNN queues the encoding's azimuth positions of the valid points during the
    detection (a step needed soon: runtime.queue_beside), then the refinement's cells (needed
    late: runtime.queue_late), and the encoding takes the positions where it bins those very
    points; where the network sees levelled points it computes its own. The scores are those
    of an encoding that computes every position itself."""
    import pcground
    from pcground import encoding, runtime
    from pcground.cnn.segmenter import HEIGHT_ENVELOPE

    real_positions = encoding._positions_beside
    real_queue = {"soon": runtime.queue_beside, "late": runtime.queue_late}
    taken, queued = [], []

    def positions(c, columns):
        ahead = c.meta.get(encoding.AZIMUTH_AHEAD)
        taken.append(None if ahead is None else (ahead[0] is c.xyz and ahead[1] == columns))
        return real_positions(c, columns)

    def queue(when):
        def q(n, fn, *args):
            queued.append((getattr(fn, "__name__", None) or fn.name, when))
            return real_queue[when](n, fn, *args)
        return q

    monkeypatch.setattr(encoding, "_positions_beside", positions)
    monkeypatch.setattr(runtime, "queue_beside", queue("soon"))
    monkeypatch.setattr(runtime, "queue_late", queue("late"))
    cloud = urban_scan[0]
    seg = pcground.make_segmenter("cnn")
    a = seg.segment(cloud)
    assert taken == [True]
    assert queued == [("azimuth_positions", "soon")] + (
        [("refine_cells", "late")] if seg.refine_height else [])
    high = np.c_[cloud.xyz - np.float32([0.0, 0.0, HEIGHT_ENVELOPE + 1.0]), cloud.intensity]
    taken.clear()
    b = seg.segment(high)
    assert taken == [False]
    monkeypatch.setattr(encoding, "_positions_beside", lambda c, columns: real_positions(
        _without_ahead(c), columns))
    for scan, res in ((cloud, a), (high, b)):
        np.testing.assert_array_equal(res.score,
                                      pcground.make_segmenter("cnn").segment(scan).score)


def _without_ahead(c):
    """``c`` without azimuth positions computed ahead."""
    from pcground.cloud import Cloud
    from pcground.encoding import AZIMUTH_AHEAD

    return Cloud(c.xyz, c.attrs, c.valid,
                 {k: v for k, v in c.meta.items() if k != AZIMUTH_AHEAD})


def test_cnn_refine_height_parameter(small_cloud):
    pytest.importorskip("torch")
    import pcground

    default = pcground.make_segmenter("cnn", precision="fp32")
    assert default.refine_height == default.meta.get("refine_height")  # the weights' value
    on = pcground.make_segmenter("cnn", precision="fp32", refine_height=0.3)
    assert on.refine_height == 0.3 and on.params["refine_height"] == 0.3
    off = pcground.make_segmenter("cnn", precision="fp32", refine_height=0)
    assert off.refine_height is None
    a, b = off.segment(small_cloud), on.segment(small_cloud)
    assert (b.score <= a.score + 1e-7).all()
    for bad in (-0.1, 20.0, True, "0.3"):
        with pytest.raises(ValueError, match="refine_height"):
            pcground.make_segmenter("cnn", refine_height=bad)


def test_cnn_ensemble_parameter(urban_scan):
    pytest.importorskip("torch")
    import pcground

    cloud = urban_scan[0]
    # the post-network settings off in all three (each weights file stores its own)
    off = dict(precision="fp32", refine_height=0, steep_deg=0, far_gain=0)
    both = pcground.make_segmenter("cnn", ensemble=("L03+deconv-inc",), **off)
    alone = pcground.make_segmenter("cnn", ensemble=(), **off)
    member = pcground.make_segmenter("cnn", model="L03+deconv-inc", **off)
    np.testing.assert_allclose(both.segment(cloud).score,
                               (alone.segment(cloud).score + member.segment(cloud).score) / 2,
                               atol=1e-6)
    assert alone.ensemble == () and both.ensemble == ("L03+deconv-inc",)
    # the default follows the weights' metadata
    default = pcground.make_segmenter("cnn")
    assert default.ensemble == tuple(default.meta.get("ensemble") or ())
    for bad in ("L03+deconv-inc", ("L99",), (3,)):
        with pytest.raises(ValueError, match="ensemble"):
            pcground.make_segmenter("cnn", ensemble=bad)


# --------------------------------------------------------------------------------------------
# the vertical-surface veto (steep bins)


def _image(z, d, valid=None, h_norm=3.0):
    from pcground.encoding import RangeImage

    z, d = np.asarray(z, np.float64), np.asarray(d, np.float64)
    data = np.stack([z / h_norm, np.log(d), np.zeros_like(z)]).astype(np.float32)
    valid = np.ones(z.shape, bool) if valid is None else valid
    return RangeImage(data, valid, valid.astype(np.int32), np.zeros(0, np.int32),
                      np.zeros(0, np.int32), h_norm)


def _steep_reference(img, angle_deg, step, reach=2):
    """Loops over the bins, as the docstring of steep_bins says."""
    z = img.data[0].astype(np.float64) * img.height_norm
    d = np.exp(img.data[1].astype(np.float64))
    t = np.tan(np.radians(angle_deg))
    rows, cols = img.valid.shape
    out = np.zeros((rows, cols), bool)
    for r in range(rows):
        for c in range(cols):
            if not img.valid[r, c]:
                continue
            up = next((q for q in range(r - 1, max(r - reach, 0) - 1, -1) if img.valid[q, c]),
                      None)
            dn = next((q for q in range(r + 1, min(r + reach, rows - 1) + 1)
                       if img.valid[q, c]), None)
            if up is None or dn is None:
                continue
            rise, fall = z[up, c] - z[r, c], z[r, c] - z[dn, c]
            out[r, c] = (rise > step and rise > t * (d[up, c] - d[r, c])
                         and fall > step and fall > t * (d[r, c] - d[dn, c]))
    return out


def test_steep_bins_find_a_wall_and_leave_the_ground():
    from pcground.cnn.inference import steep_bins

    # one column, rows top-down: 12 rows on a wall at 10 m (0.2 m apart), then ground
    # rows ever nearer at z = -1.7
    wall_z = -1.7 + 0.2 * np.arange(12, 0, -1)
    ground_d = np.linspace(9.0, 4.0, 8)
    z = np.r_[wall_z, np.full(8, -1.7)][:, None]
    d = np.r_[np.full(12, 10.0), ground_d][:, None]
    s = steep_bins(_image(z, d), 30.0, 0.04)[:, 0]
    assert s[1:11].all()           # the wall between its top and bottom rows
    assert not s[0]                # the top row: nothing above it
    assert not s[12:].any()        # the ground, its first row at the wall's foot included
    np.testing.assert_array_equal(s, _steep_reference(_image(z, d), 30.0, 0.04)[:, 0])
    # a step lower than the veto's: not steep
    assert not steep_bins(_image(z, d), 30.0, 0.25).any()


def test_steep_bins_match_their_reference_with_gaps():
    from pcground.cnn.inference import steep_bins

    rng = np.random.default_rng(4)
    z = rng.normal(-1.0, 0.8, (16, 40))
    d = rng.uniform(2.0, 40.0, (16, 40))
    valid = rng.uniform(size=(16, 40)) > 0.3
    img = _image(z, d, valid)
    for angle, step in ((20.0, 0.04), (45.0, 0.0), (80.0, 0.5)):
        got = steep_bins(img, angle, step)
        assert got.dtype == bool and got.shape == (16, 40)
        assert not got[~valid].any()
        np.testing.assert_array_equal(got, _steep_reference(img, angle, step))
    for bad in ((0.0, 0.04), (90.0, 0.04), (float("nan"), 0.04), (30.0, -0.1)):
        with pytest.raises(ValueError, match="steep"):
            steep_bins(img, *bad)


def test_cnn_steep_parameters(urban_scan):
    pytest.importorskip("torch")
    import pcground
    from pcground.cnn.inference import steep_bins

    cloud = urban_scan[0]
    default = pcground.make_segmenter("cnn", precision="fp32")
    meta_deg = default.meta.get("steep_deg")
    assert default.steep == ((float(meta_deg), float(default.meta.get("steep_step", 0.04)))
                             if meta_deg else None)
    off = pcground.make_segmenter("cnn", precision="fp32", refine_height=0, steep_deg=0)
    on = pcground.make_segmenter("cnn", precision="fp32", refine_height=0, steep_deg=30,
                                 steep_step=0.05)
    assert off.steep is None and on.steep == (30.0, 0.05)
    assert on.params["steep_deg"] == 30
    a, b = off.segment(cloud), on.segment(cloud)
    # the vetoed bins' points score 0, every other point as without the veto
    img = on.network_input(cloud)
    flat = steep_bins(img, 30.0, 0.05).reshape(-1)
    vetoed = np.zeros(len(img.index), bool)
    vetoed[img.index >= 0] = flat[img.index[img.index >= 0]]
    sub_a, sub_b = a.score[a.valid], b.score[b.valid]
    assert vetoed.any() and (sub_b[vetoed] == 0).all()
    np.testing.assert_array_equal(sub_b[~vetoed], sub_a[~vetoed])
    for bad in ({"steep_deg": -1}, {"steep_deg": 90}, {"steep_deg": True},
                {"steep_step": -0.1}, {"steep_step": "0.04"}):
        with pytest.raises(ValueError, match="steep"):
            pcground.make_segmenter("cnn", **bad)


def test_far_boost_raises_far_bins_only():
    from pcground.cnn.inference import FAR_FROM, far_boost

    d = np.array([[5.0, 19.9, 20.0, 30.0, 40.0, 60.0]])
    img = _image(np.zeros_like(d), d)
    p = np.array([[0.3, 0.3, 0.3, 0.3, 0.3, 0.3]], np.float32)
    got = far_boost(p, img, 1.0)
    assert got.dtype == np.float32 and got.shape == p.shape
    np.testing.assert_array_equal(got[0, :3], p[0, :3])     # up to 20 m: unchanged
    logit = np.log(got / (1 - got))
    want = np.log(0.3 / 0.7) + (d - FAR_FROM).clip(0) / 10.0
    np.testing.assert_allclose(logit[0, 3:], want[0, 3:], atol=1e-5)
    assert (np.diff(got[0]) >= 0).all()
    # certain bins stay certain, a gain of 0 changes nothing
    ends = np.array([[0.0, 1.0, 0.0, 1.0, 0.0, 1.0]], np.float32)
    np.testing.assert_array_equal(far_boost(ends, img, 2.0), ends)
    np.testing.assert_array_equal(far_boost(p, img, 0.0), p)
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="far gain"):
            far_boost(p, img, bad)
    with pytest.raises(ValueError, match="shape"):
        far_boost(p[:, :3], img, 1.0)


def test_cnn_far_gain_parameter(urban_scan):
    pytest.importorskip("torch")
    import pcground
    from pcground.cnn.inference import far_boost
    from pcground.geometry import horizontal_range

    cloud = urban_scan[0]
    off = pcground.make_segmenter("cnn", precision="fp32", refine_height=0, steep_deg=0,
                                  far_gain=0)
    a = off.segment(cloud)   # a frame before with_params: on follows its own settings
    on = off.with_params(far_gain=1.5)
    assert off.far_gain == 0.0 and on.far_gain == 1.5 and on.params["far_gain"] == 1.5
    assert on.engine is off.engine               # the loaded networks are shared
    b = on.segment(cloud)
    assert b.params["far_gain"] == 1.5
    np.testing.assert_array_equal(off.segment(cloud).score, a.score)   # off unchanged
    sa, sb = a.score[a.valid], b.score[b.valid]
    r = horizontal_range(pcground.as_cloud(cloud).xyz[a.valid])
    img = on.network_input(cloud)
    assert (r > 25).any() and (img.index >= 0).all()
    # points of bins within 20 m as without the gain (a bin's range is its points' mean); the
    # far ones raised, as far_boost raises their bins
    near = np.exp(img.data[1]).reshape(-1)[img.index] < 20.0
    np.testing.assert_array_equal(sb[near], sa[near])
    assert (sb >= sa - 1e-6).all() and (sb[r > 25] > sa[r > 25]).mean() > 0.9
    img_p = np.zeros(img.shape, np.float32)
    img_p.reshape(-1)[img.index] = sa
    np.testing.assert_allclose(sb, far_boost(img_p, img, 1.5).reshape(-1)[img.index], atol=1e-6)
    for bad in ({"far_gain": -1}, {"far_gain": 10}, {"far_gain": "1"}):
        with pytest.raises(ValueError, match="far_gain"):
            pcground.make_segmenter("cnn", **bad)


def test_cnn_with_params_shares_the_networks_and_checks_its_fields(small_cloud):
    pytest.importorskip("torch")
    import pcground

    seg = pcground.make_segmenter("cnn", precision="fp32")
    other = seg.with_params(threshold=0.3, refine_height=0.2, steep_deg=30, steep_step=0.05)
    assert other.threshold == 0.3 and other.refine_height == 0.2
    assert other.steep == (30.0, 0.05) and seg.config.threshold is None
    assert other.engine is seg.engine and other.setup_tracker is not seg.setup_tracker
    fresh = pcground.make_segmenter("cnn", precision="fp32", threshold=0.3, refine_height=0.2,
                                    steep_deg=30, steep_step=0.05)
    ra, rb = other.segment(small_cloud), fresh.segment(small_cloud)
    np.testing.assert_array_equal(ra.score, rb.score)
    np.testing.assert_array_equal(ra.mask, rb.mask)
    # back to the weights' threshold when None
    assert seg.with_params(threshold=None).threshold == seg.threshold
    with pytest.raises(ValueError, match="model.*needs a new segmenter"):
        seg.with_params(model="L03+deconv-inc")
    with pytest.raises(ValueError, match="threshold"):
        seg.with_params(threshold=1.5)


def test_far_gain_and_veto_with_the_ranges_given_are_the_same():
    """``ground_scores`` takes the bins' ranges once (:func:`bin_ranges`) for the far gain and
    the veto; given, they change neither."""
    from pcground.cnn.inference import bin_ranges, far_boost, steep_bins

    rng = np.random.default_rng(4)
    d = rng.uniform(3.0, 70.0, (16, 40))
    z = np.where(rng.uniform(size=d.shape) < 0.2, rng.uniform(0.2, 2.0, d.shape), -1.7)
    img = _image(z, d)
    dist = bin_ranges(img)
    assert dist.dtype == np.float64 and dist.shape == img.shape
    np.testing.assert_array_equal(dist, np.exp(img.data[1].astype(np.float64)))
    p = rng.uniform(size=img.shape).astype(np.float32)
    np.testing.assert_array_equal(far_boost(p, img, 1.5, dist), far_boost(p, img, 1.5))
    np.testing.assert_array_equal(steep_bins(img, 30.0, 0.05, dist=dist),
                                  steep_bins(img, 30.0, 0.05))
    with pytest.raises(ValueError, match="ranges of shape"):
        far_boost(p, img, 1.5, dist[:, :3])
    with pytest.raises(ValueError, match="ranges' shape"):
        steep_bins(img, 30.0, 0.05, dist=np.ascontiguousarray(dist[:, :3]))


def test_the_veto_kernel_is_the_steep_bins_at_zero():
    """ground_scores' veto inside the steep bins' kernel: the probabilities with the steep
    bins at 0, in place where they are writable (a read-only array is copied, not written);
    a NaN or an out-of-range value outside the steep bins stays for the range check that
    follows (_in_unit_range: NaN 0, the rest clipped), one inside them is 0."""
    from pcground.cnn.inference import _in_unit_range, _vetoed, bin_ranges, steep_bins

    rng = np.random.default_rng(9)
    d = rng.uniform(3.0, 70.0, (16, 40))
    z = np.where(rng.uniform(size=d.shape) < 0.3, rng.uniform(0.2, 2.0, d.shape), -1.7)
    valid = rng.uniform(size=d.shape) > 0.1
    img = _image(z, d, valid)
    steep = steep_bins(img, 30.0, 0.05)
    assert steep.any() and not steep.all()
    p = rng.uniform(size=img.shape).astype(np.float32)
    got = _vetoed(p, img, 30.0, 0.05, bin_ranges(img))
    np.testing.assert_array_equal(got, np.where(steep, np.float32(0.0), p))
    assert got.dtype == np.float32
    bad = p.copy()
    r, c = np.argwhere(~steep)[:3].T
    bad[r[0], c[0]], bad[r[1], c[1]], bad[r[2], c[2]] = np.nan, 1.5, -0.25
    got = _vetoed(bad.copy(), img, 30.0, 0.05, bin_ranges(img))
    # outside the steep bins the values stay for ground_scores' / refine_bins' range check
    np.testing.assert_array_equal(got, np.where(steep, np.float32(0.0), bad))
    assert np.isnan(got[r[0], c[0]]) and got[r[1], c[1]] == 1.5 and got[r[2], c[2]] == -0.25
    got = _in_unit_range(got)
    assert got[r[0], c[0]] == 0.0 and got[r[1], c[1]] == 1.0 and got[r[2], c[2]] == 0.0
    inside = p.copy()
    inside[steep] = np.nan   # vetoed: 0, and the check passes
    np.testing.assert_array_equal(_vetoed(inside, img, 30.0, 0.05, bin_ranges(img)),
                                  np.where(steep, np.float32(0.0), p))
    frozen = p.copy()
    frozen.flags.writeable = False
    out = _vetoed(frozen, img, 30.0, 0.05, bin_ranges(img))
    np.testing.assert_array_equal(out, np.where(steep, np.float32(0.0), p))
    np.testing.assert_array_equal(frozen, p)   # not written
    mine = p.copy()
    assert _vetoed(mine, img, 30.0, 0.05, bin_ranges(img)) is mine   # written in place
    with pytest.raises(ValueError, match="probabilities' shape"):
        _vetoed(p[:, :5], img, 30.0, 0.05, bin_ranges(img))
    with pytest.raises(ValueError, match="steep angle"):
        _vetoed(p, img, 95.0, 0.05, bin_ranges(img))
    with pytest.raises(ValueError, match="writable, C-contiguous float32"):
        steep_bins(img, 30.0, 0.05, veto=p.astype(np.float64))
