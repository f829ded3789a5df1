"""The scripts in examples/ run on synthetic data (and on real data when present)."""

import importlib.util
from pathlib import Path

import pytest

from conftest import DATA

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_compare_methods(tmp_path, capsys):
    assert _load("compare_methods").main(["--frames", "2", "--out", str(tmp_path),
                                          "--methods", "height,polar_grid"]) == 0
    out = capsys.readouterr().out
    assert "within 60 m" in out and "polar_grid" in out
    assert (tmp_path / "near60" / "pr.png").exists()


def test_datmo_loop(capsys):
    assert _load("datmo_loop").main(["--count", "2"]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("sim-")]
    assert len(lines) == 2 and all("objects" in x for x in lines)
    n_obj = [int(x.split(" objects")[0].split()[-1]) for x in lines]
    assert all(n > 5 for n in n_obj)


def test_heuristic_labels(tmp_path, capsys):
    assert _load("heuristic_labels").main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count(": ground precision") == 3


def test_examples_on_real_data(tmp_path, capsys):
    d = DATA / "semantickitti"
    if not d.exists():
        pytest.skip(f"real data not available: {d}")
    assert _load("datmo_loop").main([str(d), "--count", "2"]) == 0
    pcap = DATA / "recordings" / "velodyne_hdl32e_rlu_a.pcap"
    if pcap.exists():  # a recording streams the same way
        pytest.importorskip("velodyne_decoder")
        capsys.readouterr()
        assert _load("datmo_loop").main([str(pcap), "--count", "3"]) == 0
        lines = [x for x in capsys.readouterr().out.splitlines() if "objects" in x]
        assert len(lines) == 3 and lines[0].startswith("velodyne_hdl32e_rlu_a.pcap#")
    assert _load("compare_methods").main([str(d), "--out", str(tmp_path), "--max-range", "60",
                                          "--methods", "polar_grid"]) == 0
    assert "polar_grid" in capsys.readouterr().out


def test_quickstart_and_range_image(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setattr(sys, "argv", ["quickstart", "--png", str(tmp_path / "q.png")])
    _load("quickstart").main()
    monkeypatch.setattr(sys, "argv", ["range_image", "-o", str(tmp_path / "r.png")])
    _load("range_image").main()
    assert (tmp_path / "q.png").exists() and (tmp_path / "r.png").exists()
    assert "F1" in capsys.readouterr().out
