"""pcground.cnn.inference: the encoding's ring checks."""

import numpy as np
import pytest

import pcground
from pcground import sim
from pcground.cnn.inference import _same_data, encode_frame


def test_same_data_is_the_same_elements_only():
    a = np.arange(10, dtype=np.int32)
    assert _same_data(a, a) and _same_data(a, a.view()) and _same_data(a[2:], a[2:])
    assert not _same_data(a, a.copy())            # equal values, other memory
    assert not _same_data(a[1:], a[:-1])          # overlapping, shifted
    assert not _same_data(a[::2], a[:5])          # other strides
    assert not _same_data(a, a.view(np.uint32))   # other dtype


def test_encode_frame_refuses_ring_ids_beyond_the_weights_rows():
    """The ring field's maximum, read once where the image's rings are that field, still
    refuses an id the weights have no row for, and one the encoding converted."""
    cloud, _ = sim.scan(sim.scenes.urban(seed=5), sensor="HDL-64E", seed=5)
    ring = np.array(cloud.ring, dtype=np.int32)
    ok = encode_frame(cloud, columns=360, n_rings=64, sensor="HDL-64E")
    assert ok.rings.max() == ring.max() <= 63
    bad = ring.copy()
    bad[0] = 64   # 65 rings counted: within the count's tolerance, beyond the rows
    with pytest.raises(ValueError, match="ring ids up to 64 but"):
        encode_frame(pcground.as_cloud(cloud, ring=bad), columns=360, n_rings=64,
                     sensor="HDL-64E")
    # int64 ids: the encoding converts them (another array), whose maximum is read again
    with pytest.raises(ValueError, match="ring ids up to 64 but"):
        encode_frame(pcground.as_cloud(cloud, ring=bad.astype(np.int64)), columns=360,
                     n_rings=64, sensor="HDL-64E")


def test_ground_scores_are_numbers_in_the_unit_range_whatever_the_engine_gives():
    """Bins the engine gives as NaN score 0 and bins outside [0, 1] are clipped, checked on
    the bins (so the segmenter's result needs no pass over the points' scores); an engine's
    in-range output is taken as it is."""
    from pcground.cnn.inference import ground_scores
    from pcground.encoding import backproject

    cloud, _ = sim.scan(sim.scenes.urban(seed=6), sensor="HDL-64E", seed=6)
    kw = dict(columns=360, n_rings=64, sensor="HDL-64E")
    img = encode_frame(cloud, **kw)
    rng = np.random.default_rng(6)
    good = rng.uniform(0, 1, (1, 64, 360)).astype(np.float32)
    bad = good.copy()
    bad[0, ::3, ::7] = np.nan
    bad[0, 1::3, ::5] = 1.5
    bad[0, 2::3, ::4] = -0.25
    s_good = ground_scores(lambda b: good.copy(), [cloud], **kw)[0]
    np.testing.assert_array_equal(s_good, backproject(good[0], img, fill=0.0))
    s_bad = ground_scores(lambda b: bad.copy(), [cloud], **kw)[0]
    assert np.isfinite(s_bad).all() and s_bad.min() >= 0.0 and s_bad.max() <= 1.0
    want = np.clip(np.nan_to_num(bad[0], nan=0.0), 0.0, 1.0)
    np.testing.assert_array_equal(s_bad, backproject(want, img, fill=0.0))
    assert (s_bad == 0).sum() > (s_good == 0).sum()   # the NaN bins' points


def test_cnn_result_params_carry_no_private_range_key():
    from pcground.methods import SCORES_IN_RANGE

    cloud, _ = sim.scan(sim.scenes.urban(seed=8), sensor="HDL-64E", seed=8)
    res = pcground.make_segmenter("cnn", model="L03+deconv-inc", device="cpu").segment(cloud)
    assert SCORES_IN_RANGE not in res.params and "detected" in res.params
    assert res.score.min() >= 0.0 and res.score.max() <= 1.0
