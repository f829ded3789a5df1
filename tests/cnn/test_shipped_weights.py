"""The weights shipped in the package: present, documented, trained without the val frames."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import pcground  # noqa: E402
from pcground.cnn import MODEL_NAMES  # noqa: E402
from pcground.cnn.weights_io import load_weights, shipped_weights  # noqa: E402

from conftest import data_path, patchworkpp_mask  # noqa: E402


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_shipped_weights_load_and_record_their_training(model):
    path = shipped_weights(model)
    assert path.is_file(), f"{path} missing: run `make weights`"
    assert path.stat().st_size < 8_000_000
    blob = load_weights(path)
    meta = blob["meta"]
    assert blob["model"] == model and meta["sensor"] == "HDL-64E"
    assert (meta["n_rings"], meta["columns"], meta["in_channels"]) == (64, 360, 3)
    tr = meta["training"]
    assert tr["model"] == model and tr["val_frames"]
    assert not (set(tr["pretrain_frames"]) | set(tr["finetune_frames"])) & set(tr["val_frames"])
    assert meta["metrics"]["val"]["mean"]["f1"] > 0.9
    seg = pcground.make_segmenter("cnn", model=model)
    res = seg.segment(np.array([[10.0, 0.0, -1.73, 0.3], [5.0, 1.0, 0.5, 0.3]], np.float32))
    assert res.score.dtype == np.float32 and len(res) == 2


def test_cnn_is_the_default():
    assert pcground.default_method() == "cnn"
    assert pcground.make_segmenter().name == "cnn"


def test_shipped_l05_beats_patchworkpp_on_the_validation_frames():
    from pcground import io
    from pcground.evaluation import evaluate, semantickitti_gt

    seg = pcground.make_segmenter("cnn", model="L05+deconv")
    ours, theirs, aps = [], [], []
    for name in seg.meta["training"]["val_frames"]:
        p = data_path("semantickitti", name)
        pts = io.read_kitti_bin(p)
        gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(pts)))
        r = seg.segment(pts)
        m = evaluate(r, gt)
        ours.append(m.f1)
        aps.append(m.ap)
        theirs.append(evaluate(patchworkpp_mask(pts), gt).f1)
    assert np.mean(ours) >= np.mean(theirs)
    assert min(aps) >= 0.99
