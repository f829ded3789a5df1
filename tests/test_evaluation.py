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


def test_pr_helpers_hand_computed():
    from pcground.evaluation import best_f, pr_curve, precision_at_recall, recall_at_precision

    gt = np.array([1, 1, 0, 1, 0], bool)
    score = np.array([0.9, 0.8, 0.7, 0.6, 0.1])
    p, r, t = pr_curve(score, gt)
    # thresholds 0.9: P 1, R 1/3; 0.8: P 1, R 2/3; 0.7: P 2/3, R 2/3; 0.6: P 3/4, R 1
    assert precision_at_recall(p, r, 0.99) == pytest.approx(0.75)
    assert recall_at_precision(p, r, 0.99) == pytest.approx(2 / 3)
    f, thr = best_f(p, r, t)
    assert f == pytest.approx(2 * 0.75 / 1.75) and thr == pytest.approx(0.6)
    m = evaluate(score >= 0.65, gt, score=score)
    assert m.best_f == pytest.approx(f) and m.best_threshold == pytest.approx(0.6)


def test_accumulator_mean_vs_pooled():
    from pcground.evaluation import Accumulator

    acc = Accumulator()
    # frame 1: tp 1 fp 1 -> P 0.5; frame 2: tp 3 fp 0 -> P 1.0
    acc.add(np.array([1, 1, 0], bool), np.array([1, 0, 0]))
    acc.add(np.array([1, 1, 1, 0], bool), np.array([1, 1, 1, 0]))
    assert acc.mean()["precision"] == pytest.approx(0.75)
    assert acc.pooled()["precision"] == pytest.approx(4 / 5)
    assert acc.pooled()["tp"] == 4 and acc.curve() is None


def test_semantickitti_protocols():
    from pcground.evaluation import semantickitti_gt

    lab = np.array([40, 48, 72, 70, 70, 0, 1, 10, 50, (7 << 16) | 44], np.uint32)
    xyz = np.zeros((10, 3))
    xyz[3, 2] = -1.6  # low vegetation
    xyz[4, 2] = 0.5
    np.testing.assert_array_equal(semantickitti_gt(lab),
                                  [1, 1, 1, -1, -1, -1, -1, 0, 0, 1])
    np.testing.assert_array_equal(semantickitti_gt(lab, xyz, protocol="patchwork")[3:5], [1, 0])
    np.testing.assert_array_equal(semantickitti_gt(lab, protocol="strict")[3:5], [0, 0])
    np.testing.assert_array_equal(semantickitti_gt(lab, class_map={10: -1})[7], -1)
    with pytest.raises(ValueError, match="needs xyz"):
        semantickitti_gt(lab, protocol="patchwork")
    with pytest.raises(ValueError, match="unknown protocol"):
        semantickitti_gt(lab, protocol="x")


def test_pooled_scores_past_the_exact_limit_fold_into_a_histogram():
    """A whole sequence's pooled scores stay bounded in memory: past ``exact_points`` they go
    into a 2**20-bin histogram, whose AP, best F and reference points agree with the exact
    figures (here to 1e-5 on scores that are not quantised)."""
    from pcground.evaluation import SCORE_BINS, Accumulator

    rng = np.random.default_rng(3)
    exact, binned = Accumulator(), Accumulator(exact_points=25_000)
    for _ in range(8):
        gt = rng.random(10_000) < 0.45
        score = np.clip(rng.normal(np.where(gt, 0.7, 0.3), 0.2), 0, 1).astype(np.float32)
        for acc in (exact, binned):
            acc.add(score >= 0.5, gt.astype(np.int8), score=score)
    assert not exact.binned and binned.binned
    a, b = exact.pooled(), binned.pooled()
    for k in ("precision", "recall", "f1", "iou", "tp", "fp", "fn", "tn"):
        assert a[k] == b[k], k  # the confusion counts do not depend on the scores' store
    for k in ("ap", "best_f", "precision_at_recall", "recall_at_precision"):
        assert abs(a[k] - b[k]) < 1e-5, (k, a[k], b[k])
    assert abs(a["best_threshold"] - b["best_threshold"]) <= 1.0 / SCORE_BINS + 1e-7
    p, r = binned.curve()
    assert p[-1] == 1.0 and r[-1] == 0.0 and np.all(np.diff(r) <= 0)
    # scores taking few values (a mask's 0 / 1, bins of a coarse net) are exact either way
    coarse = Accumulator(exact_points=0)
    ref = Accumulator()
    for _ in range(3):
        gt = rng.random(5_000) < 0.5
        score = np.round(np.clip(gt * 0.6 + rng.random(5_000) * 0.5, 0, 1), 2).astype(np.float32)
        coarse.add(score >= 0.5, gt, score=score)
        ref.add(score >= 0.5, gt, score=score)
    assert coarse.pooled()["ap"] == pytest.approx(ref.pooled()["ap"], abs=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        Accumulator().add(np.ones(3, bool), np.ones(3, np.int8),
                          score=np.array([0.5, np.nan, 1], np.float32))
    with pytest.raises(ValueError, match="exact_points"):
        Accumulator(exact_points=-1)
