import numpy as np
import pytest

from pcground.evaluation import evaluate


def test_hand_computed():
    pred = np.array([1, 1, 1, 0, 0, 0, 1, 0], bool)
    gt = np.array([1, 1, 0, 1, 0, 0, -1, -1])
    m = evaluate(pred, gt)
    # scored: first six; tp=2 fp=1 fn=1 tn=2
    assert (m.tp, m.fp, m.fn, m.tn, m.n) == (2, 1, 1, 2, 6)
    assert m.precision == pytest.approx(2 / 3) and m.recall == pytest.approx(2 / 3)
    assert m.f1 == pytest.approx(2 / 3) and m.iou == pytest.approx(0.5)
    assert m.accuracy == pytest.approx(4 / 6)
    assert np.isnan(m.ap)


def test_ap_and_range():
    gt = np.array([1, 1, 0, 0], bool)
    score = np.array([0.9, 0.8, 0.3, 0.1], np.float32)
    m = evaluate(score >= 0.5, gt, score=score)
    assert m.ap == pytest.approx(1.0)
    xyz = np.array([[1, 0, 0], [100, 0, 0], [2, 0, 0], [0, 70, 0]], float)
    near = evaluate(score >= 0.5, gt, xyz=xyz, max_range=60)
    assert near.n == 2
    with pytest.raises(ValueError, match="max_range needs xyz"):
        evaluate(score >= 0.5, gt, max_range=60)
    with pytest.raises(ValueError, match="shape"):
        evaluate(score[:3] >= 0.5, gt)
