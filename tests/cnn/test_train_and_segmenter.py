import dataclasses
import importlib.util
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import pcground  # noqa: E402
from pcground import io, sim  # noqa: E402
from pcground.cli import main  # noqa: E402
from pcground.cnn.train import (  # noqa: E402
    IGNORE,
    TrainConfig,
    bin_targets,
    simulated_frames,
    train,
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A short real training run on simulated scans (L03: fast on the CPU)."""
    out = tmp_path_factory.mktemp("train")
    frames = simulated_frames(4, seed=500)
    val = simulated_frames(1, seed=900)
    cfg = TrainConfig(model="L03+deconv-inc", pretrain_steps=80, finetune_steps=20,
                      eval_every=20, seed=3, threads=2)
    final = train(cfg, out, pretrain=frames[:3], finetune=frames[3:], val=val, progress=False)
    return out, final, cfg, frames, val


def test_training_outputs(tiny_run):
    out, final, *_ = tiny_run
    for f in ("weights.pt", "history.csv", "curve.png", "metrics.json", "train_config.json",
              "checkpoint.pt"):
        assert (out / f).stat().st_size > 0
    rows = (out / "history.csv").read_text().splitlines()
    assert len(rows) == 1 + 5  # 4 pre-training + 1 fine-tuning evaluations
    # 100 steps on three simulated scans: far better than calling everything ground (~0.68)
    assert final["mean"]["f1"] > 0.85 and final["pooled"]["ap"] > 0.95
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["val"]["mean"]["f1"] == pytest.approx(final["mean"]["f1"])


def test_deterministic_with_seed(tiny_run, tmp_path):
    *_, frames, val = tiny_run
    cfg = TrainConfig(model="L03+deconv-inc", pretrain_steps=10, finetune_steps=0,
                      eval_every=10, seed=5, threads=2)
    r1 = train(cfg, tmp_path / "a", pretrain=frames, val=val, progress=False)
    r2 = train(cfg, tmp_path / "b", pretrain=frames, val=val, progress=False)
    a = torch.load(tmp_path / "a" / "weights.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "b" / "weights.pt", weights_only=True)["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    assert r1["mean"]["f1"] == pytest.approx(r2["mean"]["f1"])


def test_resume_continues_from_checkpoint(tiny_run, tmp_path):
    *_, frames, val = tiny_run
    cfg = TrainConfig(model="L03+deconv-inc", pretrain_steps=20, finetune_steps=0,
                      eval_every=10, seed=5, threads=2)
    train(cfg, tmp_path, pretrain=frames, val=val, progress=False)
    import dataclasses

    longer = dataclasses.replace(cfg, pretrain_steps=30)
    train(longer, tmp_path, pretrain=frames, val=val, resume=True, progress=False)
    lines = (tmp_path / "history.csv").read_text().splitlines()
    col = lines[0].split(",").index("step")
    assert [int(r.split(",")[col]) for r in lines[1:]] == [10, 20, 30]


def test_bin_targets():
    index = np.array([0, 0, 0, 1, 1, 2, -1, 3])
    labels = np.array([1, 1, 0, 0, -1, -1, 1, 1], np.int8)
    np.testing.assert_array_equal(bin_targets(index, labels, 5), [0, 1, IGNORE, 0, IGNORE])


def test_segmenter_from_trained_weights(tiny_run):
    out, *_ = tiny_run
    seg = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(out / "weights.pt"))
    cloud, ground = sim.scan(sim.scenes.urban(seed=77), seed=77)
    res = seg.segment(cloud)
    from pcground.evaluation import evaluate

    m = evaluate(res, ground)
    assert m.f1 > 0.85 and set(res.timings) >= {"encode", "infer", "total"}
    assert ("refine" if seg.refine_height else "backproject") in res.timings
    batch = seg.segment_batch([cloud, cloud])
    np.testing.assert_allclose(batch[0].score, res.score, atol=1e-5)


def test_weight_errors(tiny_run, tmp_path):
    out, *_ = tiny_run
    w = str(out / "weights.pt")
    with pytest.raises(ValueError, match="holds weights of"):
        pcground.make_segmenter("cnn", model="L05+deconv", weights=w)
    # a sensor the weights do not cover: the recorded fallback, or an error naming why
    from pcground import sim

    vlp, _ = sim.scan(sim.scenes.suburban(seed=1), sensor="VLP-16", seed=1)
    strict = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=w, sensor="VLP-16",
                                     fallback=None)
    with pytest.raises(ValueError, match="do not cover .*16-beam sensor"):
        strict.segment(vlp)
    res = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=w).segment(vlp)
    assert res.params["fallback_used"]["method"] == "polar_grid"
    assert res.params["detected"]["sensor"] == "VLP-16"
    with pytest.raises(ValueError, match="fallback"):
        pcground.make_segmenter("cnn", fallback="cnn")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable torch weights file"):
        pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(bad))
    other = tmp_path / "other.pt"
    torch.save({"format": "something"}, other)
    with pytest.raises(ValueError, match="not a pcground CNN weights file"):
        pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(other))
    with pytest.raises(FileNotFoundError):
        pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(tmp_path / "no.pt"))
    strict = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=w, fallback=None)
    pts = np.array([[10, 0, -1.7, 0.2, 70], [12, 1, -1.7, 0.2, 3]], np.float32)
    with pytest.raises(ValueError, match="too few valid points"):
        strict.segment(pts)
    with pytest.raises(ValueError, match="threshold"):
        pcground.make_segmenter("cnn", threshold=1.5)


def test_cli_train_and_export(tiny_run, tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    out, *_ = tiny_run
    data = tmp_path / "sim"
    sim.write_dataset(data, 2, scene="suburban", seed=60)
    frames = sorted(data.glob("*.bin"))
    assert main(["train", "--model", "L03+deconv-inc", "--finetune", str(frames[0]),
                 "--val", str(frames[1]), "--pretrain-steps", "0", "--finetune-steps", "5",
                 "--eval-every", "5", "--fill", "column", "--out", str(tmp_path / "t"),
                 "-q"]) == 0
    assert "validation: F1" in capsys.readouterr().out
    assert json.loads((tmp_path / "t" / "train_config.json").read_text())["fill"] == "column"
    assert main(["train", "--model", "L03+deconv-inc", "--finetune", str(frames[0]),
                 "--val", str(frames[0]), "--out", str(tmp_path / "t2"), "-q"]) == 2
    assert "also used for training" in capsys.readouterr().err
    onnx_path = tmp_path / "m.onnx"
    assert main(["export-onnx", "--model", "L03+deconv-inc", "--weights",
                 str(out / "weights.pt"), "-o", str(onnx_path)]) == 0
    text = capsys.readouterr().out
    diff = float(text.split("difference to torch: ")[1].split(")")[0])
    assert onnx_path.stat().st_size > 1000 and diff < 1e-4
    # extra input channels through the CLI, into the ONNX export and its segmenter
    assert main(["train", "--model", "L03+deconv-inc", "--finetune", str(frames[0]),
                 "--pretrain-steps", "0", "--finetune-steps", "3", "--eval-every", "3",
                 "--extra-channels", "valid,log_count", "--out", str(tmp_path / "t3"),
                 "-q"]) == 0
    cfg = json.loads((tmp_path / "t3" / "train_config.json").read_text())
    assert cfg["extra_channels"] == ["valid", "log_count"]
    x_onnx = tmp_path / "x.onnx"
    assert main(["export-onnx", "--model", "L03+deconv-inc", "--weights",
                 str(tmp_path / "t3" / "weights.pt"), "-o", str(x_onnx)]) == 0
    text = capsys.readouterr().out
    assert float(text.split("difference to torch: ")[1].split(")")[0]) < 1e-4
    cloud = io.read_cloud(frames[1])
    a = pcground.make_segmenter("cnn", model="L03+deconv-inc", precision="fp32",
                                weights=str(tmp_path / "t3" / "weights.pt")).segment(cloud)
    b = pcground.make_segmenter("cnn", model="L03+deconv-inc", backend="onnxruntime",
                                weights=str(x_onnx)).segment(cloud)
    np.testing.assert_allclose(a.score, b.score, atol=1e-4)
    assert main(["train", "--model", "L03+deconv-inc", "--finetune", str(frames[0]),
                 "--extra-channels", "valid,slope", "--out", str(tmp_path / "t4"),
                 "-q"]) == 2
    assert "extra channels" in capsys.readouterr().err


def test_one_inference_path(tiny_run):
    """Segmenter, batch segmentation, training-time evaluation and ONNX all agree."""
    pytest.importorskip("onnxruntime")
    from pcground.cnn.train import evaluate_model
    from pcground.evaluation import evaluate

    out, _, cfg, _, val = tiny_run
    w = str(out / "weights.pt")
    seg = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=w, precision="fp32")
    fr = val[0]
    res = seg.segment(fr.cloud)
    ev = evaluate_model(seg.net, [fr], cfg, seg.device)
    assert ev["per_frame"][fr.name] == pytest.approx(evaluate(res, fr.labels).f1, abs=1e-9)
    ort = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=w,
                                  backend="onnxruntime")
    np.testing.assert_allclose(ort.segment(fr.cloud).score, res.score, atol=1e-4)


def test_export_onnx_never_replaces_its_input(tiny_run, tmp_path, capsys):
    out, *_ = tiny_run
    w = tmp_path / "w.pt"
    w.write_bytes((out / "weights.pt").read_bytes())
    before = w.read_bytes()
    assert main(["export-onnx", "--model", "L03+deconv-inc", "--weights", str(w),
                 "-o", str(w)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert w.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_training_from_init_weights(tiny_run, tmp_path):
    """A fine-tuning run that starts from a shared pre-training: starts where it left off,
    records its frames, stores the threshold, and refuses another topology."""
    from pcground.cnn.weights_io import load_weights

    out, _, cfg, frames, val = tiny_run
    init = out / "weights.pt"
    # zero steps: the weights are the init's, exactly
    same = TrainConfig(model="L03+deconv-inc", pretrain_steps=0, finetune_steps=0, seed=3)
    train(same, tmp_path / "z", init=init, val=val, progress=False, threshold=0.4)
    a, b = load_weights(init), load_weights(tmp_path / "z" / "weights.pt")
    for k in a["state_dict"]:
        torch.testing.assert_close(a["state_dict"][k], b["state_dict"][k])
    assert b["meta"]["threshold"] == 0.4 and b["meta"]["training"]["init"] == str(init)
    assert set(a["meta"]["training"]["pretrain_frames"]) <= set(
        b["meta"]["training"]["pretrain_frames"])
    # a few fine-tuning steps from the init beat the same steps from scratch
    ft = TrainConfig(model="L03+deconv-inc", pretrain_steps=0, finetune_steps=5,
                     eval_every=5, seed=3)
    warm = train(ft, tmp_path / "w", init=init, finetune=frames[3:], val=val, progress=False)
    cold = train(ft, tmp_path / "c", finetune=frames[3:], val=val, progress=False)
    assert warm["mean"]["f1"] > cold["mean"]["f1"]
    with pytest.raises(ValueError, match="not 'L05"):
        train(TrainConfig(model="L05+deconv", pretrain_steps=0, finetune_steps=0), tmp_path / "x",
              init=init, progress=False)
    with pytest.raises(ValueError, match="threshold"):
        train(same, tmp_path / "y", init=init, progress=False, threshold=1.0)


def test_range_weighted_loss():
    from pcground.cnn.train import _loss

    ce = torch.nn.CrossEntropyLoss(ignore_index=IGNORE)
    logits = torch.randn(2, 2, 4, 6, generator=torch.Generator().manual_seed(0))
    target = torch.randint(0, 2, (2, 4, 6), generator=torch.Generator().manual_seed(1))
    target[0, 0, :3] = IGNORE
    x = torch.zeros(2, 3, 4, 6)
    x[:, 1] = np.log(10.0)                      # every bin at 10 m: weights cancel
    torch.testing.assert_close(_loss(ce, logits, target, x, 0.0), ce(logits, target))
    torch.testing.assert_close(_loss(ce, logits, target, x, 2.0), ce(logits, target))
    # far bins wrong, near bins right: weighting by range raises the loss
    x[:, 1, :, 3:] = np.log(50.0)
    good = torch.zeros(2, 2, 4, 6)
    good[:, 0] = 5.0 * (target == 0)
    good[:, 1] = 5.0 * (target == 1)
    good[..., 3:] = -good[..., 3:]
    assert _loss(ce, good, target, x, 1.0) > _loss(ce, good, target, x, 0.0)
    with pytest.raises(ValueError, match="range_weight"):
        TrainConfig(range_weight=-1.0)


def test_weights_trained_without_intensity_never_see_it(tiny_run, tmp_path):
    """TrainConfig.ignore_intensity: the weights record it, the segmenter then zeroes the
    intensity (a cloud gives the same scores with any intensity); a run from such weights
    with intensity records its own choice."""
    from pcground.cnn.segmenter import CNNSegmenter
    from pcground.cnn.weights_io import load_weights

    out, _, cfg, frames, val = tiny_run
    flat = TrainConfig(model=cfg.model, pretrain_steps=20, finetune_steps=0, eval_every=20,
                       seed=3, threads=2, ignore_intensity=True)
    train(flat, tmp_path / "flat", pretrain=frames[:2], val=val, progress=False)
    w = tmp_path / "flat" / "weights.pt"
    assert load_weights(w)["meta"]["ignore_intensity"] is True
    assert "ignore_intensity" not in load_weights(out / "weights.pt")["meta"]
    seg = CNNSegmenter(model=cfg.model, weights=str(w), backend="torch", precision="fp32",
                       sensor="HDL-64E", refine_height=0, steep_deg=0, far_gain=0)
    pts = val[0].cloud.to_numpy()[:, :4].astype(np.float32)
    other = pts.copy()
    other[:, 3] = np.random.default_rng(0).uniform(0, 1, len(pts))
    np.testing.assert_array_equal(seg.segment(pts).score, seg.segment(other).score)
    # a run from those weights with intensity (a transfer) records its own choice
    train(TrainConfig(model=cfg.model, pretrain_steps=0, finetune_steps=5, threads=2),
          tmp_path / "mixed", finetune=frames[:1], init=w, progress=False)
    assert "ignore_intensity" not in load_weights(tmp_path / "mixed" / "weights.pt")["meta"]


def test_boundary_weighted_loss():
    """class_boundary marks the labelled bins next to a labelled bin of the other class (rows
    without wrap, columns wrapping, ignored bins never); the boundary weight raises the loss
    of a net wrong only there, and multiplies the range weight."""
    from pcground.cnn.train import _loss, class_boundary

    t = torch.full((1, 3, 5), 1, dtype=torch.long)
    t[0, 2] = 0                  # ground in the lowest row
    t[0, 0, 4] = 0               # and one bin top right, next to column 0 across the seam
    t[0, 1, 2] = IGNORE          # an ignored bin is no boundary, nor makes one
    want = torch.zeros(1, 3, 5, dtype=torch.bool)
    want[0, 1, [0, 1, 3, 4]] = True   # above the ground row (not the ignored bin)
    want[0, 2, [0, 1, 3, 4]] = True   # the ground under them
    want[0, 0, [0, 3, 4]] = True      # the top-right bin, its left neighbour, column 0
    want[0, 1, 4] = True              # below the top-right bin
    torch.testing.assert_close(class_boundary(t), want)
    ce = torch.nn.CrossEntropyLoss(ignore_index=IGNORE)
    x = torch.zeros(1, 3, 3, 5)
    x[:, 1] = np.log(10.0)
    good = torch.zeros(1, 2, 3, 5)
    good[:, 0] = 5.0 * (t == 0)
    good[:, 1] = 5.0 * (t == 1)
    wrong_at_edges = torch.where(want, -good, good)
    torch.testing.assert_close(_loss(ce, good, t, x, 0.0, 0.0), ce(good, t))
    assert _loss(ce, wrong_at_edges, t, x, 0.0, 3.0) > _loss(ce, wrong_at_edges, t, x, 0.0, 0.0)
    assert _loss(ce, wrong_at_edges, t, x, 1.0, 3.0) > _loss(ce, wrong_at_edges, t, x, 1.0, 0.0)
    with pytest.raises(ValueError, match="boundary_weight"):
        TrainConfig(boundary_weight=-0.5)


def test_weights_meta_is_stored_as_plain_values(tiny_run, tmp_path):
    """NumPy numbers in the metadata (e.g. CV figures) must not make a file that
    ``weights_only`` loading refuses."""
    from pcground.cnn.weights_io import load_weights, save_weights

    out, *_ = tiny_run
    blob = load_weights(out / "weights.pt")
    meta = {**blob["meta"], "cv": {"mean": np.float64(0.98), "n": np.int64(3),
                                   "folds": np.array([0.97, 0.99]), "pair": (1, 2)}}
    dest = save_weights(tmp_path / "w.pt", blob["model"], blob["state_dict"], meta)
    back = load_weights(dest)["meta"]["cv"]
    assert back == {"mean": 0.98, "n": 3, "folds": [0.97, 0.99], "pair": (1, 2)}
    assert type(back["mean"]) is float and type(back["n"]) is int
    with pytest.raises(TypeError, match=r"meta\['bad'\]"):
        save_weights(tmp_path / "x.pt", blob["model"], blob["state_dict"], {"bad": object()})
    assert not (tmp_path / "x.pt").exists()


def test_weight_averaging(tiny_run, tmp_path, monkeypatch):
    """average_last: the saved weights are the mean of the iterates after the last steps of
    the fine-tuning (recorded here after every optimiser step), and a resumed run restores the
    running mean from the checkpoint."""
    import pcground.cnn.train as tr
    from pcground.cnn.weights_io import load_weights

    out, _, _, frames, val = tiny_run
    iterates = []
    make = tr._optimizer

    def recording(net, cfg, steps):
        opt, sched = make(net, cfg, steps)
        step = opt.step

        def stepped(*a, **k):
            r = step(*a, **k)
            iterates.append({k: v.detach().clone() for k, v in net.state_dict().items()})
            return r

        opt.step = stepped
        return opt, sched

    monkeypatch.setattr(tr, "_optimizer", recording)
    cfg = TrainConfig(model="L03+deconv-inc", pretrain_steps=0, finetune_steps=8,
                      eval_every=4, seed=3, average_last=0.5, threads=2)
    train(cfg, tmp_path / "avg", init=out / "weights.pt", finetune=frames[3:], val=val,
          progress=False)
    assert len(iterates) == 8
    got = load_weights(tmp_path / "avg" / "weights.pt")["state_dict"]
    for k in got:
        want = torch.stack([it[k] for it in iterates[4:]]).mean(0)
        torch.testing.assert_close(got[k], want, rtol=1e-5, atol=1e-6)
        assert not torch.equal(got[k], iterates[-1][k]) or not got[k].any()
    assert load_weights(tmp_path / "avg" / "weights.pt")["meta"]["training"][
        "average_last"] == 0.5
    # without averaging the same run ends on the last iterate
    iterates.clear()
    last = TrainConfig(model="L03+deconv-inc", pretrain_steps=0, finetune_steps=8,
                       eval_every=4, seed=3, threads=2)
    train(last, tmp_path / "last", init=out / "weights.pt", finetune=frames[3:],
          progress=False)
    plain = load_weights(tmp_path / "last" / "weights.pt")["state_dict"]
    for k in plain:
        torch.testing.assert_close(plain[k], iterates[-1][k])
    # a finished run resumed: the average comes back from the checkpoint
    iterates.clear()
    train(cfg, tmp_path / "avg", init=out / "weights.pt", finetune=frames[3:], resume=True,
          progress=False)
    assert iterates == []
    again = load_weights(tmp_path / "avg" / "weights.pt")["state_dict"]
    for k in got:
        torch.testing.assert_close(again[k], got[k])
    with pytest.raises(ValueError, match="average_last"):
        TrainConfig(average_last=1.0)


def test_column_fill_is_trained_recorded_and_reproduced(tiny_run, tmp_path):
    """TrainConfig.fill="column": the training images fill empty bins per column across rings
    (as encode_frame does for the authors' nets), the weights record it and the segmenter
    encodes the same way; the ring fill stays the default."""
    import pcground.cnn.train as tr
    from pcground.cnn.inference import encode_frame
    from pcground.cnn.weights_io import load_weights

    out, _, _, frames, val = tiny_run
    with pytest.raises(ValueError, match="fill must be 'ring' or 'column'"):
        TrainConfig(model="L03+deconv-inc", fill="rows")
    fr = frames[0]
    plain = TrainConfig(model="L03+deconv-inc", augment=False)
    col = TrainConfig(model="L03+deconv-inc", augment=False, fill="column")
    rng = np.random.default_rng(0)
    ring_img, t_ring = tr._sample(fr, plain, rng, 64)
    col_img, t_col = tr._sample(fr, col, rng, 64)
    want = encode_frame(fr.cloud, columns=360, n_rings=64, sensor="HDL-64E", fill="column")
    np.testing.assert_array_equal(col_img, want.data)
    np.testing.assert_array_equal(t_ring, t_col)          # the targets do not move
    assert not np.array_equal(ring_img, col_img)          # the simulated scan has empty bins
    np.testing.assert_array_equal(col_img[:, want.valid], ring_img[:, want.valid])
    cfg = TrainConfig(model="L03+deconv-inc", pretrain_steps=0, finetune_steps=4,
                      eval_every=4, seed=3, fill="column", threads=2)
    # fine-tuning on another fill than the pre-training's is refused, naming both
    with pytest.raises(ValueError, match="fill='ring'.*fill='column'"):
        train(cfg, tmp_path / "mixed", init=out / "weights.pt", finetune=frames[3:],
              progress=False)
    train(dataclasses.replace(cfg, pretrain_steps=4, finetune_steps=0), tmp_path / "col",
          pretrain=frames[:3], val=val, progress=False)
    meta = load_weights(tmp_path / "col" / "weights.pt")["meta"]
    assert meta["fill"] == "column" and meta["training"]["fill"] == "column"
    assert load_weights(out / "weights.pt")["meta"]["fill"] == "ring"
    seg = pcground.make_segmenter("cnn", model="L03+deconv-inc",
                                  weights=str(tmp_path / "col" / "weights.pt"), device="cpu")
    np.testing.assert_array_equal(seg.network_input(fr.cloud).data, want.data)
    if importlib.util.find_spec("onnxruntime") is not None:  # the fill travels with the export
        assert main(["export-onnx", "--model", "L03+deconv-inc", "--weights",
                     str(tmp_path / "col" / "weights.pt"), "-o", str(tmp_path / "c.onnx")]) == 0
        onnx_seg = pcground.make_segmenter("cnn", model="L03+deconv-inc",
                                           weights=str(tmp_path / "c.onnx"), device="cpu")
        assert onnx_seg.backend == "onnxruntime"
        np.testing.assert_array_equal(onnx_seg.network_input(fr.cloud).data, want.data)


def test_frames_read_on_use_train_as_frames_in_memory(tmp_path, monkeypatch):
    """A whole sequence of labels must train in bounded memory: past IN_MEMORY_FRAMES (or with
    lazy=True) load_frames hands out a FrameStore that reads a frame when a step draws it,
    and training on it is the training on the same frames in memory, bit for bit."""
    import pcground.cnn.train as tr

    d = tmp_path / "seq"
    sim.write_dataset(d, 4, scene="urban", seed=70)
    eager = tr.load_frames([d])
    assert isinstance(eager, list) and len(eager) == 4
    monkeypatch.setattr(tr, "IN_MEMORY_FRAMES", 3)
    store = tr.load_frames([d])
    assert isinstance(store, tr.FrameStore) and len(store) == 4
    assert store.names == [f.name for f in eager] and store.ring_counts == [None] * 4
    store.cache = 2
    for a, b in zip(eager, store):
        np.testing.assert_array_equal(a.cloud.xyz, b.cloud.xyz)
        np.testing.assert_array_equal(a.cloud.ring, b.cloud.ring)
        np.testing.assert_array_equal(a.labels, b.labels)
        assert a.source == b.source == "human"
    assert len(store._cached) == 2  # no more kept than the cache holds
    assert store[1] is store[1]  # a cached frame is not read again
    extra = simulated_frames(1, seed=901)
    both, both_eager = store + extra, eager + extra
    assert isinstance(both, tr.FrameStore) and len(both) == 5 and both[4] is extra[0]
    assert (extra + store).names[0] == extra[0].name
    cfg = TrainConfig(model="L03+deconv-inc", pretrain_steps=6, finetune_steps=0,
                      eval_every=6, seed=4, threads=2, batch=2)
    train(cfg, tmp_path / "lazy", pretrain=both, progress=False)
    train(cfg, tmp_path / "eager", pretrain=both_eager, progress=False)
    a = torch.load(tmp_path / "lazy" / "weights.pt", weights_only=True)
    b = torch.load(tmp_path / "eager" / "weights.pt", weights_only=True)
    for k in a["state_dict"]:
        torch.testing.assert_close(a["state_dict"][k], b["state_dict"][k], rtol=0, atol=0)
    assert a["meta"]["training"]["pretrain_frames"] == [f.name for f in both_eager]
    assert tr.load_frames([d], lazy=False) and isinstance(tr.load_frames([d], lazy=True),
                                                          tr.FrameStore)


def test_main_weights_trained_without_intensity_ignore_it(tiny_run, tmp_path):
    """Weights whose meta says ``ignore_intensity`` (the any-beam recipe's) see zero intensity
    as main weights too, as they did in training: before, only the any-beam route zeroed it."""
    from pcground.cnn.weights_io import load_weights, save_weights

    out, *_ = tiny_run
    blob = load_weights(out / "weights.pt")
    cloud, _ = sim.scan(sim.scenes.urban(seed=78), seed=78)
    c = pcground.as_cloud(cloud)
    zeroed = pcground.as_cloud(c, intensity=np.zeros(len(c), np.float32))

    def scores(name, meta, cl):
        p = save_weights(tmp_path / name, blob["model"], blob["state_dict"], meta)
        return pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(p),
                                       precision="fp32").segment(cl).score

    plain = scores("plain.pt", blob["meta"], c)
    assert np.abs(plain - scores("plain.pt", blob["meta"], zeroed)).max() > 1e-3
    np.testing.assert_array_equal(
        scores("flag.pt", {**blob["meta"], "ignore_intensity": True}, c),
        scores("plain.pt", blob["meta"], zeroed))


def test_extra_input_channels_are_trained_recorded_and_reproduced(tmp_path):
    """TrainConfig.extra_channels: the net takes 3 + k channels, the weights record them, the
    segmenter encodes them again (its network input is the training encoding), an ensemble
    member or init weights without them are refused, and bad names are refused."""
    from pcground.cnn.inference import encode_frame
    from pcground.cnn.weights_io import load_weights

    frames = simulated_frames(2, seed=510)
    extra = ("valid", "z_range", "log_count")
    cfg = TrainConfig(model="L03+deconv-inc", pretrain_steps=4, finetune_steps=0,
                      eval_every=4, seed=1, threads=2, batch=2, extra_channels=list(extra))
    assert cfg.extra_channels == extra
    train(cfg, tmp_path / "x", pretrain=frames, val=frames[:1], progress=False)
    meta = load_weights(tmp_path / "x" / "weights.pt")["meta"]
    assert meta["in_channels"] == 6 and meta["extra_channels"] == list(extra)
    seg = pcground.make_segmenter("cnn", model="L03+deconv-inc", precision="fp32",
                                  weights=str(tmp_path / "x" / "weights.pt"))
    cloud, ground = sim.scan(sim.scenes.urban(seed=79), seed=79)
    img = seg.network_input(cloud)
    assert img.data.shape == (6, 64, 360)
    c = pcground.as_cloud(cloud)
    ref = encode_frame(seg._prepare(c)[1], columns=360, n_rings=64, sensor="HDL-64E",
                       extra=extra)
    np.testing.assert_array_equal(img.data, ref.data)
    res = seg.segment(cloud)
    assert res.score.shape == (len(c),) and np.isfinite(res.score).all()
    plain = TrainConfig(model="L03+deconv-inc", pretrain_steps=2, finetune_steps=0,
                        eval_every=2, seed=1, threads=2, batch=2)
    with pytest.raises(ValueError, match="extra input channels"):
        train(plain, tmp_path / "y", pretrain=frames, init=tmp_path / "x" / "weights.pt",
              progress=False)
    with pytest.raises(ValueError, match="extra channels"):
        TrainConfig(model="L03+deconv-inc", extra_channels=("slope",))
