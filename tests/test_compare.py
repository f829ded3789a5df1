import csv

import numpy as np
import pytest

import pcground
from pcground import io, sim
from pcground.cli import main

from conftest import data_path, patchworkpp_mask


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("simdata")
    sim.write_dataset(d, 2, scene="urban", seed=30)
    return d


def test_compare_cli_outputs(sim_data, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(sim_data), "--methods", "height,polar_grid,patchworkpp",
                 "--out", str(out), "-q", "--max-range", "60"]) == 0
    text = capsys.readouterr().out
    assert "| polar_grid |" in text
    for f in ("results.md", "results.csv", "per_frame.csv", "pr.png", "config.json"):
        assert (out / f).stat().st_size > 0
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["method"] for r in rows] == ["height", "polar_grid", "patchworkpp"]
    assert all(float(r["f1"]) > 0.9 for r in rows)
    assert rows[2]["ap"] == "nan"  # no score: drawn as a point
    per = list(csv.DictReader((out / "per_frame.csv").open()))
    assert len(per) == 6


def test_compare_holds_one_frame_at_a_time(tmp_path, monkeypatch):
    """A whole sequence must fit: compare reads each frame when a method needs it and lets
    it go, instead of loading every frame first; the results are those of the frames alone."""
    import gc
    import weakref

    from pcground.compare import compare
    from pcground.datasets import Dataset

    d = tmp_path / "seq"
    sim.write_dataset(d, 5, scene="suburban", seed=40)
    alive: list[weakref.ref] = []
    most = []
    stream = Dataset.stream

    def counting(self):
        for k, ref, cloud in stream(self):
            gc.collect()
            most.append(sum(r() is not None for r in alive))
            alive.append(weakref.ref(cloud))
            yield k, ref, cloud

    monkeypatch.setattr(Dataset, "stream", counting)
    out = compare(d, ["height", "polar_grid"], tmp_path / "out", progress=False)
    assert len(most) == 2 * 5 and max(most) <= 1  # at most the previous frame still held
    for summary, method in zip(out, ("height", "polar_grid")):
        seg = pcground.make_segmenter(method)
        for (name, m), ref in zip(summary.per_frame, Dataset(d).frames):
            cloud, gt = Dataset(d)[Dataset(d).frames.index(ref)]
            assert name == ref.name
            assert m.f1 == pcground.evaluation.evaluate(seg.segment(cloud), gt).f1


def test_compare_errors(tmp_path, capsys):
    d = tmp_path / "nolabels"
    c, _ = sim.scan(sim.scenes.flat(), seed=0)
    io.write_kitti_bin(d / "a.bin", c.to_numpy(("intensity",)))
    assert main(["compare", str(d), "--out", str(tmp_path / "o"), "-q"]) == 2
    assert "no frame has ground truth" in capsys.readouterr().err


def test_patchworkpp_matches_direct_call():
    p = data_path("semantickitti", "seq00_000001.bin")
    pts = io.read_kitti_bin(p)
    direct = patchworkpp_mask(pts)
    from pcground.peers import PUBLISHED

    ours = pcground.segment_ground(pts, method="patchworkpp", **PUBLISHED["patchworkpp"])
    np.testing.assert_array_equal(ours.mask, direct)
    # the default detects the mounting: KITTI's is close to the published 1.723 m
    auto = pcground.segment_ground(pts, method="patchworkpp")
    assert auto.params["detected"]["sensor_height"] == pytest.approx(1.73, abs=0.05)
    assert np.mean(auto.mask != direct) < 0.01


def test_compare_real_semantickitti_all_methods(tmp_path):
    d = data_path("semantickitti")
    out = tmp_path / "real"
    assert main(["compare", str(d), "--methods", "all", "--out", str(out), "-q"]) == 0
    rows = {r["method"]: r for r in csv.DictReader((out / "results.csv").open())}
    assert set(pcground.list_methods()) == set(rows)
    for name in ("polar_grid", "ring_breakpoint", "range_diff", "mrf"):
        assert float(rows[name]["f1"]) > 0.93


def test_eval_cli(sim_data, tmp_path, capsys):
    pred = tmp_path / "pred"
    assert main(["segment", str(sim_data), "--out", str(pred), "-m", "polar_grid", "--scores",
                 "-q"]) == 0
    capsys.readouterr()
    assert main(["eval", str(pred), str(sim_data)]) == 0
    out = capsys.readouterr().out
    assert "2 frames" in out and "| pooled |" in out
    f1 = float(out.split("| pooled |")[1].split("|")[2])
    assert f1 > 0.93
    assert main(["eval", str(pred), str(sim_data), "--max-range", "30"]) == 2
    assert main(["eval", str(pred), str(sim_data), "--max-range", "30", "--clouds",
                 str(sim_data)]) == 0


def test_show_cli(sim_data, tmp_path, capsys):
    f = sorted(sim_data.glob("*.bin"))[0]
    out = tmp_path / "show.png"
    assert main(["show", str(f), "-m", "height", "-o", str(out), "--no-3d"]) == 0
    assert out.stat().st_size > 20_000
    assert main(["show", str(f), "-m", "height", "-o", str(tmp_path / "s2.png")]) == 0
    text = capsys.readouterr().out
    # the Open3D render works headless here; elsewhere the fallback message is printed
    assert ("s2_3d.png" in text) or ("unavailable" in text)


def test_an_interrupted_compare_resumes_from_its_checkpoint(sim_data, tmp_path, monkeypatch):
    import pcground.methods as methods
    from pcground.compare import compare

    full = compare(sim_data, ["height", "polar_grid"], tmp_path / "full", progress=False)
    make = methods.make_segmenter
    calls = {"n": 0}

    class Interrupted(Exception):
        pass

    def failing(name, **kw):
        seg = make(name, **kw)
        if name == "polar_grid":
            real = seg.segment

            def segment(cloud):
                calls["n"] += 1
                if calls["n"] == 3:  # the warm-up, the first frame, then the power goes
                    raise Interrupted
                return real(cloud)

            seg.segment = segment
        return seg

    out = tmp_path / "cut"
    monkeypatch.setattr(methods, "make_segmenter", failing)
    with pytest.raises(Interrupted):
        compare(sim_data, ["height", "polar_grid"], out, progress=False, checkpoint_s=0.0)
    monkeypatch.setattr(methods, "make_segmenter", make)
    ck = out / ".compare-checkpoint"
    assert sorted(p.name for p in ck.iterdir()) == ["0.npz", "1.npz", "run.json"]
    with np.load(ck / "1.npz") as z:
        assert len(z["ms"]) == 1  # polar_grid had done one frame
    # another configuration does not take this checkpoint
    with pytest.raises(ValueError, match="records another methods"):
        compare(sim_data, ["height", "mrf"], out, progress=False, resume=True)
    got = compare(sim_data, ["height", "polar_grid"], out, progress=False, resume=True)
    assert not ck.exists()  # removed with the results written
    for a, b in zip(full, got):
        assert a.name == b.name and len(b.ms) == len(a.ms) == 2
        assert [n for n, _ in a.per_frame] == [n for n, _ in b.per_frame]
        assert [m.to_dict() for _, m in a.per_frame] == [m.to_dict() for _, m in b.per_frame]
        for k in ("ap", "best_f", "precision_at_recall", "f1"):
            assert a.pooled[k] == b.pooled[k] or (np.isnan(a.pooled[k]) and np.isnan(b.pooled[k]))
    rows = list(csv.DictReader((out / "per_frame.csv").open()))
    assert len(rows) == 4
    # a run without --resume starts afresh over an old checkpoint
    ck.mkdir()
    (ck / "run.json").write_text("{}")
    assert len(compare(sim_data, ["height"], out, progress=False)) == 1 and not ck.exists()


def test_pooled_state_round_trips():
    from pcground.evaluation import Accumulator

    rng = np.random.default_rng(1)
    for limit in (10**9, 1500):
        acc = Accumulator(exact_points=limit)
        for _ in range(3):
            gt = rng.random(1000) < 0.5
            score = rng.random(1000).astype(np.float32)
            acc.add(score >= 0.5, gt, score=score)
        back = Accumulator.from_state(acc.state())
        assert back.binned == acc.binned == (limit == 1500)
        assert back.pooled() == acc.pooled() and back.mean() == acc.mean()
        assert [m.to_dict() for m in back.frames] == [m.to_dict() for m in acc.frames]
    empty = Accumulator.from_state(Accumulator().state())
    assert empty.frames == [] and empty.pooled()["ap"] != empty.pooled()["ap"]  # NaN
