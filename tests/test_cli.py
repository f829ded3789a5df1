import json

import numpy as np
import pytest

from pcground import io
from pcground.cli import main
from pcground.labels import LABEL_GROUND, LABEL_INVALID


def _frames(tmp_path, n=2):
    from pcground import sim

    d = tmp_path / "frames"
    for i in range(n):
        c, _ = sim.scan(sim.scenes.suburban(seed=i), seed=i)
        pts = c.to_numpy(("intensity",))
        pts[5] = np.nan
        io.write_kitti_bin(d / f"{i:06d}.bin", pts)
    return d


def test_version_and_methods(capsys):
    assert main(["--version"]) == 0
    assert "pcground 0.1.0" in capsys.readouterr().out
    assert main(["methods"]) == 0
    assert "height" in capsys.readouterr().out


def test_segment_folder_and_resume(tmp_path, capsys):
    d = _frames(tmp_path)
    out = tmp_path / "out"
    assert main(["segment", str(d), "--out", str(out), "-m", "height", "--format", "both",
                 "--scores", "-q", "-p", "max_height=0.3"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method"] == "height" and cfg["params"]["max_height"] == 0.3
    m = np.load(out / "000000.npy")
    n = len(io.read_kitti_bin(d / "000000.bin"))
    assert m.shape == (n,) and m.dtype == np.uint8 and set(np.unique(m)) <= {0, 1}
    lab = io.read_label(out / "000000.label", n)
    assert lab[5] == LABEL_INVALID and (lab[m == 1] == LABEL_GROUND).all()
    assert np.load(out / "000001.score.npy").dtype == np.float32
    capsys.readouterr()
    assert main(["segment", str(d), "--out", str(out), "-q", "--resume", "-m", "height",
                 "--format", "both", "--scores", "-p", "max_height=0.3"]) == 0
    assert "skipped 2 finished" in capsys.readouterr().out
    # resuming with other parameters would mix two configurations in one folder
    assert main(["segment", str(d), "--out", str(out), "-q", "--resume", "-m", "height",
                 "--format", "both", "--scores"]) == 2
    assert "records params" in capsys.readouterr().err
    assert json.loads((out / "config.json").read_text())["params"]["max_height"] == 0.3


def test_segment_errors(tmp_path, capsys):
    d = _frames(tmp_path, 1)
    assert main(["segment", str(d), "--out", str(tmp_path / "o"), "-m", "nope"]) == 2
    assert "valid methods" in capsys.readouterr().err
    assert main(["segment", str(d), "--out", str(tmp_path / "o"), "-p", "bogus=1", "-q"]) == 2
    assert main(["segment", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    # an output may never replace an input
    (d / "000000.npy").write_bytes(b"")
    np.save(d / "000000.npy", np.zeros((3, 3), np.float32))
    assert main(["segment", str(d / "000000.npy"), "--out", str(d), "-q"]) == 2
    assert "would overwrite an input" in capsys.readouterr().err


def test_demo(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--scene", "suburban", "--repeat", "1"]) == 0
    text = capsys.readouterr().out
    assert "| height |" in text
    for f in ("results.md", "results.csv", "pr.png", "bev_height.png", "config.json"):
        assert (out / f).stat().st_size > 0
    rows = (out / "results.csv").read_text().splitlines()
    f1 = float(rows[1].split(",")[3])
    assert 0.5 < f1 <= 1.0


def test_demo_bad_scene(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--scene", "moon"]) == 2
    assert "unknown scene preset" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [[], ["segment", "--help"]])
def test_help(argv, capsys):
    assert main(argv) == 0


def test_every_methods_option_has_the_short_form():
    from pcground.cli import build_parser

    parser = build_parser()
    for argv in (["compare", "d", "-o", "x"], ["label", "d", "-o", "x"], ["demo"],
                 ["warmup"]):
        args = parser.parse_args(argv + ["-m", "height,mrf"])
        assert args.methods == "height,mrf", argv
    assert parser.parse_args(["segment", "d", "-o", "x", "-m", "height"]).method == "height"


def test_a_warning_during_a_run_prints_above_the_progress_bar(tmp_path):
    # a VLP-16 scan makes the CNN fall back to polar_grid with a warning, mid-run
    from pcground import sim

    cloud, _ = sim.scan(sim.scenes.suburban(seed=1), sensor="VLP-16", seed=1)
    io.write_kitti_bin(tmp_path / "a.bin", cloud.to_numpy(("intensity",)))
    # a process of its own: the console's log handler is the one main() sets up
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "pcground", "segment", str(tmp_path / "a.bin"),
                          "-o", str(tmp_path / "out")], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    err = run.stderr
    warning = [line for line in err.split("\n") if "falls back" in line or
               "instead (CNNConfig.fallback)" in line]
    assert warning, err
    # the bar was cleared before the message: the message starts its own line
    assert warning[0].lstrip("\r ").startswith("WARNING pcground"), warning[0]


def test_warmup_fills_an_empty_kernel_cache(tmp_path):
    """``pcground warmup`` in a fresh process with an empty cache leaves the compiled kernels
    of the CNN pipeline and the baselines there."""
    import os
    import subprocess
    import sys

    cache = tmp_path / "numba"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    out = subprocess.run([sys.executable, "-c", "from pcground.cli import main; raise "
                          "SystemExit(main(['warmup', '--methods', 'cnn,height']))"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "cnn:" in out.stdout and "io:" in out.stdout and str(cache) in out.stdout
    names = {p.name.split("-")[0] for p in cache.rglob("*.nbi")}
    for kernel in ("encoding.azimuth_positions", "encoding.bin_points", "encoding.finish_image",
                   "rings.wrap_rings", "mount.near_sample", "mount.lowest_two",
                   "mount.cone_elevations", "mount.ring_medians_spread", "mount.ransac_plane",
                   "mount.plane_moments", "mount.plane_below", "cloud.copy_xyz",
                   "cloud.split_rows4", "cloud.valid_rows", "refine.gate_bins",
                   "refine.assign_cells",
                   "lzf.lzf_decompress"):
        assert kernel in names, (kernel, sorted(names))
    bad = subprocess.run([sys.executable, "-c", "from pcground.cli import main; raise "
                          "SystemExit(main(['warmup', '--methods', 'nope']))"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "nope" in bad.stderr


def test_warmup_aot_builds_a_library_later_processes_use(tmp_path):
    """``pcground warmup --aot`` writes the compiled library and its record into
    PCGROUND_AOT_DIR; a later process uses it and segments without importing numba."""
    import os
    import subprocess
    import sys

    from conftest import toolchain_missing

    missing = toolchain_missing()
    if missing:
        pytest.skip(f"numba's pycc cannot build a library: {missing}")

    env = dict(os.environ, PCGROUND_AOT_DIR=str(tmp_path / "aot"))
    env.pop("PCGROUND_AOT", None)
    env.pop("NUMBA_CPU_NAME", None)
    out = subprocess.run([sys.executable, "-m", "pcground", "warmup", "--aot", "--methods",
                          "height"], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "compiled" in out.stdout and str(tmp_path / "aot") in out.stdout
    assert (tmp_path / "aot" / "_pcground_kernels_host.json").is_file()
    code = ("import sys, numpy as np, pcground; from pcground._kernels import aot; "
            "from pcground import sim; c, _ = sim.scan(sim.scenes.flat(seed=0), "
            "sensor='VLP-16', seed=0); r = pcground.segment_ground(c, method='height'); "
            "print(aot.status()['used'], 'numba' in sys.modules, int(r.mask.sum()) > 0)")
    later = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, timeout=600)
    assert later.returncode == 0, later.stderr
    assert later.stdout.split() == ["True", "False", "True"], later.stdout


def test_warmup_status_says_which_kernels_run_and_why(tmp_path, monkeypatch, capsys):
    """``pcground warmup --status`` builds nothing and names the reason the JIT is used."""
    from pcground._kernels import aot

    monkeypatch.setenv("PCGROUND_AOT_DIR", str(tmp_path / "none"))
    monkeypatch.delenv("PCGROUND_AOT", raising=False)
    monkeypatch.delenv("PCGROUND_PREWARM", raising=False)
    monkeypatch.delenv("NUMBA_CPU_NAME", raising=False)
    aot.reset()
    try:
        assert main(["warmup", "--status"]) == 0
        out = capsys.readouterr().out
        assert "CPU: " in out and "numba JIT" in out and "no compiled library" in out
        assert "a helper process compiles" in out
        assert not (tmp_path / "none").exists()
        monkeypatch.setenv("PCGROUND_AOT", "0")
        monkeypatch.setenv("PCGROUND_PREWARM", "0")
        aot.reset()
        assert main(["warmup", "--status"]) == 0
        out = capsys.readouterr().out
        assert "PCGROUND_AOT=0" in out and "no helper process (PCGROUND_PREWARM=0)" in out
    finally:
        monkeypatch.undo()
        aot.reset()
