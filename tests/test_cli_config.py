"""--config files, per-peer parameters, eval of .label predictions, Dask labelling."""

from __future__ import annotations

import json

import numpy as np
import pytest

import pcground
from pcground import io, sim
from pcground.cli import main


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    sim.write_dataset(d, 3, scene="suburban", seed=40)
    return d


def test_config_file_repeats_a_run_and_p_overrides(frames, tmp_path, capsys):
    a = tmp_path / "a"
    assert main(["segment", str(frames), "-o", str(a), "-m", "height", "-p", "max_height=0.4",
                 "--format", "both", "-q"]) == 0
    b = tmp_path / "b"
    assert main(["segment", str(frames), "-o", str(b), "-c", str(a / "config.json"), "-q"]) == 0
    cfg = json.loads((b / "config.json").read_text())
    assert cfg["method"] == "height" and cfg["params"]["max_height"] == 0.4
    assert cfg["format"] == "both" and (b / "suburban_000040.label").is_file()
    for f in sorted(a.glob("*.npy")):
        np.testing.assert_array_equal(np.load(f), np.load(b / f.name))
    yml = tmp_path / "run.yaml"
    yml.write_text("method: height\nparams:\n  max_height: 0.1\n")
    c = tmp_path / "c"
    assert main(["segment", str(frames), "-o", str(c), "-c", str(yml), "-p", "min_height=-0.3",
                 "-q"]) == 0
    cfg = json.loads((c / "config.json").read_text())
    assert cfg["params"]["max_height"] == 0.1 and cfg["params"]["min_height"] == -0.3
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert main(["segment", str(frames), "-o", str(tmp_path / "d"), "-c", str(bad)]) == 2
    assert "expected a mapping" in capsys.readouterr().err


def test_compare_config_keeps_per_method_params(frames, tmp_path):
    a = tmp_path / "cmp"
    assert main(["compare", str(frames), "--methods", "height,polar_grid", "-p",
                 "height.max_height=0.35", "-o", str(a), "-q"]) == 0
    b = tmp_path / "cmp2"
    assert main(["compare", str(frames), "-c", str(a / "config.json"), "-o", str(b), "-q"]) == 0
    cfg = json.loads((b / "config.json").read_text())
    assert set(cfg["methods"]) == {"height", "polar_grid"}
    assert cfg["methods"]["height"]["max_height"] == 0.35
    assert (a / "results.csv").read_text().splitlines()[1].split(",")[:5] == \
        (b / "results.csv").read_text().splitlines()[1].split(",")[:5]


def test_patchworkpp_exposes_the_binding_parameters():
    pypatchworkpp = pytest.importorskip("pypatchworkpp")
    from pcground.peers import PUBLISHED

    for method, cls in (("patchworkpp", "Parameters"), ("patchwork", "PatchworkParams")):
        seg = pcground.make_segmenter(method)
        ref = getattr(pypatchworkpp, cls)()
        # every default is the binding's, except that the mounting is detected: the binding's
        # sensor height is the published setting
        assert seg.params["sensor_height"] == "auto"
        assert PUBLISHED[method] == {"sensor_height": ref.sensor_height}
        for name, value in seg.params.items():
            if name in ("sequence", "sensor_height"):
                continue
            want = getattr(ref, name)
            assert value == (list(want) if isinstance(want, (list, tuple)) else want), name
    cloud, ground = sim.scan(sim.scenes.flat(seed=1), seed=1)
    a = pcground.make_segmenter("patchworkpp").segment(cloud)
    b = pcground.make_segmenter("patchworkpp", th_dist=0.02, num_iter=5).segment(cloud)
    assert a.n_ground != b.n_ground  # the parameters reach the peer
    with pytest.raises(ValueError, match="num_sectors_each_zone"):
        pcground.make_segmenter("patchworkpp", num_zones=3)


def test_eval_reads_label_predictions(frames, tmp_path, capsys):
    out = tmp_path / "pred"
    assert main(["segment", str(frames), "-o", str(out), "-m", "height", "--format", "label",
                 "-q"]) == 0
    capsys.readouterr()
    assert main(["eval", str(out), str(frames)]) == 0
    text = capsys.readouterr().out
    assert "3 frames" in text and "| pooled |" in text
    npy = tmp_path / "npy"
    assert main(["segment", str(frames), "-o", str(npy), "-m", "height", "-q"]) == 0
    capsys.readouterr()
    assert main(["eval", str(npy), str(frames)]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == text.splitlines()[-1]


def test_label_on_a_dask_cluster_resumes(frames, tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "lab"
    ref = tmp_path / "ref"
    assert main(["label", str(frames), "-o", str(ref), "--methods", "polar_grid,height",
                 "-q"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        assert main(["label", str(frames), "-o", str(out), "--methods", "polar_grid,height",
                     "--scheduler", cluster.scheduler_address, "--shard", "0/2", "-q"]) == 0
        assert main(["label", str(frames), "-o", str(out), "--methods", "polar_grid,height",
                     "--scheduler", cluster.scheduler_address, "--resume", "-q"]) == 0
    assert "skipped 2 finished" in capsys.readouterr().out
    for f in sorted(ref.glob("*.npy")):
        np.testing.assert_array_equal(io.read_labels(f), io.read_labels(out / f.name))
    assert main(["label", str(frames), "-o", str(tmp_path / "x"), "--methods", "height",
                 "--scheduler", "tcp://127.0.0.1:1", "-q"]) == 1
    assert "Dask scheduler" in capsys.readouterr().err


def test_linefit_parameters_reach_the_peer(tmp_path):
    pytest.importorskip("linefit")
    cloud, _ = sim.scan(sim.scenes.urban(seed=5), seed=5)
    built_in = pcground.make_segmenter("linefit")
    assert built_in.config.toml() is None and not built_in.deterministic
    one = pcground.make_segmenter("linefit", sensor_height=1.73, n_threads=1, max_slope=0.2)
    assert one.deterministic
    text = one.config.toml()
    assert "[important]\nheight = 1.73" in text and "n_threads = 1" in text
    masks = [one.segment(cloud).mask for _ in range(5)]
    assert all(np.array_equal(m, masks[0]) for m in masks)
    steep = pcground.make_segmenter("linefit", sensor_height=1.73, n_threads=1, max_slope=0.6)
    assert steep.segment(cloud).n_ground != masks[0].sum()
    cfg = tmp_path / "lf.toml"
    cfg.write_text("[important]\nheight = 1.73\n[ground]\nmax_slope = 0.2\n")
    from_file = pcground.make_segmenter("linefit", config_path=str(cfg), n_threads=1,
                                        sensor_height=None)   # the file's height, as it is
    np.testing.assert_array_equal(from_file.segment(cloud).mask, masks[0])
    with pytest.raises(ValueError, match="n_bins"):
        pcground.make_segmenter("linefit", n_bins=0)


def test_label_config_repeats_the_labeller_settings(frames, tmp_path):
    a = tmp_path / "a"
    assert main(["label", str(frames), "-o", str(a), "--methods", "height,polar_grid",
                 "--ground-min", "0.9", "-q"]) == 0
    b = tmp_path / "b"
    assert main(["label", str(frames), "-o", str(b), "-c", str(a / "label_config.json"),
                 "-q"]) == 0
    cfg = json.loads((b / "label_config.json").read_text())["autolabel"]
    assert cfg["methods"] == ["height", "polar_grid"] and cfg["ground_min"] == 0.9
    for f in sorted(a.glob("*.npy")):
        np.testing.assert_array_equal(np.load(f), np.load(b / f.name))
