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
