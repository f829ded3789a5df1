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
