"""The weights shipped in the package: present, documented, and their recorded cross-validation
(leave-one-source-out, benchmarks/bench_cv.py) against Patchwork++ measured now."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import pcground  # noqa: E402
from pcground.cnn import MODEL_NAMES  # noqa: E402
from pcground.cnn.weights_io import load_weights, shipped_weights  # noqa: E402

from conftest import data_path, patchworkpp_mask  # noqa: E402

SOURCES = ("seq00", "ssc", "p3d")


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
    assert tr["model"] == model and tr["pretrain_frames"]
    # every topology: the CV recipe's final weights, trained on all three labelled sources;
    # the honest figure is the CV record (its row is this topology's)
    assert "bench_cv.py" in tr["recipe"] and len(tr["finetune_frames"]) == 6
    cv = meta["metrics"]["cv"]
    assert cv["row"].startswith(f"CV recipe {model} + ")
    assert set(cv["folds"]) == set(SOURCES) and cv["mean"] > 0.97 and cv["ap"] > 0.99
    assert not any(f.startswith(SOURCES) for f in tr["pretrain_frames"])
    assert 0.0 < meta["threshold"] < 1.0
    seg = pcground.make_segmenter("cnn", model=model)
    res = seg.segment(np.array([[10.0, 0.0, -1.73, 0.3], [5.0, 1.0, 0.5, 0.3]], np.float32))
    assert res.score.dtype == np.float32 and len(res) == 2


def test_default_reports_the_time_of_every_stage():
    """The default's ``timings``: every stage of its pipeline, none negative, adding up to no
    more than the whole call (what bench_cnn.py's per-stage rows read); the back-projection is
    a stage of its own only without the refinement (with it, it runs in the refinement's
    kernel)."""
    from pcground import sim

    seg = pcground.make_segmenter("cnn")
    assert seg.refine_height and seg.steep  # the stages below all run
    cloud, _ = sim.scan(sim.scenes.urban(seed=3), seed=3)
    res = seg.segment(cloud)
    stages = ("input", "detect", "encode", "infer", "calibrate", "refine")
    assert set(res.timings) == {*stages, "total"}
    assert all(res.timings[k] >= 0 for k in stages)
    assert sum(res.timings[k] for k in stages) <= res.timings["total"]
    off = pcground.make_segmenter("cnn", refine_height=0).segment(cloud)
    assert set(off.timings) == {*stages[:-1], "backproject", "total"}


def test_cnn_is_the_default():
    assert pcground.default_method() == "cnn"
    assert pcground.make_segmenter().name == "cnn"


def _labelled():
    from pcground import io
    from pcground.evaluation import semantickitti_gt

    folder = data_path("semantickitti")
    for p in sorted(folder.glob("*.bin")):
        pts = io.read_kitti_bin(p)
        yield p.name, pts, semantickitti_gt(io.read_label(p.with_suffix(".label"), len(pts)))


def test_recorded_cv_of_the_default_beats_patchworkpp_measured_now():
    """The CV record of the default's shipped weights against Patchwork++'s per-source F1 and
    its recall of the ground beyond 20 m computed now, and the shipped net on the frames it was
    fine-tuned on (a sanity floor, not a test figure)."""
    from pcground.evaluation import evaluate
    from pcground.geometry import horizontal_range

    seg = pcground.make_segmenter("cnn")
    cv = seg.meta["metrics"]["cv"]
    pw = {s: [] for s in SOURCES}
    fitted = []
    far = np.zeros(2, np.int64)
    for name, pts, gt in _labelled():
        m = patchworkpp_mask(pts)
        pw[name.split("_")[0]].append(evaluate(m, gt).f1)
        beyond = (gt == 1) & (horizontal_range(pts[:, :3]) > 20.0)
        far += (np.count_nonzero(m[beyond]), np.count_nonzero(beyond))
        fitted.append(evaluate(seg.segment(pts), gt).f1)
    pw_mean = np.mean([np.mean(v) for v in pw.values()])
    assert cv["mean"] >= pw_mean + 0.01
    for s in SOURCES:
        assert cv["folds"][s] >= np.mean(pw[s]), s
    # the accuracy issue's far-range target: at least Patchwork++'s recall beyond 20 m
    assert cv["far_recall"] >= far[0] / far[1]
    # the default is one net (the recipe's choice): no ensemble, its own CV row
    assert seg.config.model == "L04-conv-dec"
    assert seg.ensemble == () and "averaged" not in cv["row"]
    assert cv["row"].startswith("CV recipe L04-conv-dec + refinement + threshold + steep veto")
    assert min(fitted) > 0.98
    with pytest.raises(ValueError, match="threshold"):
        pcground.make_segmenter("cnn", threshold=1.5)
