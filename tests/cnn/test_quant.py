"""int8 inference (pcground.cnn.quant): fidelity to fp32 for every topology, the calibration
file (written atomically, bound to its weights, refused when stale), how ``precision`` picks
it, the same probabilities with AVX2-only kernels, and the shipped calibrations."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import pcground  # noqa: E402
from pcground.cnn.quant import (  # noqa: E402
    calibrate,
    calibration_path,
    check_calibration,
    load_calibration,
    quantized_net,
)
from pcground.cnn.segmenter import calibrate_weights  # noqa: E402
from pcground.cnn.weights_io import shipped_weights  # noqa: E402
from pcground.runtime import cpu_info  # noqa: E402

from conftest import data_path  # noqa: E402

SHIPPED = ("L05+deconv", "L04-conv-dec", "L03+deconv-inc")


@pytest.fixture(scope="module")
def sim_scans():
    from pcground import sim

    return [(f"sim-{k}", sim.scan(sim.scenes.urban(seed=k), sensor="HDL-64E", seed=k)[0])
            for k in (11, 12, 13)]


def _fp32(model, **kw):
    return pcground.make_segmenter("cnn", model=model, device="cpu", precision="fp32",
                                   backend="torch", ensemble=(), **kw)


@pytest.mark.parametrize("model", SHIPPED)
def test_int8_form_follows_fp32_for_every_topology(model, sim_scans):
    seg = _fp32(model)
    imgs = [seg.network_input(c).data[None] for _, c in sim_scans]
    net = seg.engine._fast
    cal = calibrate(net, imgs[:2], frames=["a", "b"])
    assert cal["images"] == 2 and cal["frames"] == ["a", "b"]
    q = quantized_net(net, cal)
    x = torch.from_numpy(imgs[2])          # a scan the calibration did not see
    with torch.inference_mode():
        ref = torch.sigmoid(net(x)).numpy()
        got = torch.sigmoid(q(x)).numpy()
    assert got.shape == ref.shape == (1, 64, 360)
    assert np.abs(got - ref).mean() < 0.01
    assert ((got >= 0.5) == (ref >= 0.5)).mean() > 0.99
    # a quantised net really runs int8 convolutions (not a float copy)
    kinds = {type(m).__name__ for m in q.modules()}
    assert kinds & {"ConvReLU2d", "Conv2d"} and any("quantized" in type(m).__module__
                                                     for m in q.modules())


def test_building_restores_the_process_quantised_engine(sim_scans):
    seg = _fp32("L03+deconv-inc")
    cal = calibrate(seg.engine._fast, [seg.network_input(sim_scans[0][1]).data[None]])
    before = torch.backends.quantized.engine
    quantized_net(seg.engine._fast, cal)
    assert torch.backends.quantized.engine == before


def test_calibration_is_checked(sim_scans):
    seg = _fp32("L03+deconv-inc")
    net = seg.engine._fast
    cal = calibrate(net, [seg.network_input(sim_scans[0][1]).data[None]])
    layers = list(net.layers)
    check_calibration(cal, layers)
    with pytest.raises(ValueError, match="activation points"):
        check_calibration({**cal, "activations": cal["activations"][:-1]}, layers)
    with pytest.raises(ValueError, match="zero point"):
        check_calibration({**cal, "activations": [[0.0, 0]] + cal["activations"][1:]}, layers)
    with pytest.raises(ValueError, match="calibration"):
        check_calibration({"format": "other"}, layers)
    with pytest.raises(ValueError, match="at least one"):
        calibrate(net, [])
    with pytest.raises(ValueError, match=r"\(B, 3, R, W\)"):
        calibrate(net, [np.zeros((64, 360), np.float32)])


def test_calibration_file_is_bound_to_its_weights(tmp_path, sim_scans):
    w = tmp_path / "my.pt"
    shutil.copy(shipped_weights("L03+deconv-inc"), w)
    with pytest.raises(FileNotFoundError, match="calibrate-int8"):
        pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(w), precision="int8")
    # auto without a calibration: not int8, and no error
    auto = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(w), device="cpu")
    assert auto.precision in ("fp32", "bf16") and auto.backend == "torch"   # a .pt: torch
    out = calibrate_weights(w, sim_scans)
    assert out == calibration_path(w) == tmp_path / "my.int8.json"
    assert not list(tmp_path.glob(".*.tmp"))           # written atomically
    cal = json.loads(out.read_text())
    assert cal["weights"] == "my.pt" and cal["model"] == "L03+deconv-inc"
    assert cal["frames"] == [n for n, _ in sim_scans] and cal["agreement"] < 0.02
    seg = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(w),
                                  precision="int8")
    assert seg.precision == "int8"
    res = seg.segment(sim_scans[0][1])
    ref = pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(w),
                                  precision="fp32").segment(sim_scans[0][1])
    assert (res.mask == ref.mask).mean() > 0.995
    if cpu_info().fast_int8:
        assert pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(w),
                                       device="cpu").precision == "int8"
    # other weights under the same name: refused, and auto falls back
    blob = torch.load(w, weights_only=True)
    blob["state_dict"] = {k: v * 1.01 for k, v in blob["state_dict"].items()}
    torch.save(blob, w)
    with pytest.raises(ValueError, match="other weights"):
        load_calibration(w)
    assert pcground.make_segmenter("cnn", model="L03+deconv-inc", weights=str(w),
                                   device="cpu").precision in ("fp32", "bf16")
    out.write_text("{not json")
    with pytest.raises(ValueError, match="not a readable int8 calibration"):
        load_calibration(w)


def test_int8_refuses_what_it_cannot_run(tmp_path):
    with pytest.raises(ValueError, match="backend='torch'"):
        pcground.make_segmenter("cnn", precision="int8", backend="onnxruntime")
    with pytest.raises(ValueError, match="CPU"):
        pcground.make_segmenter("cnn", precision="int8", device="cuda")
    with pytest.raises(ValueError, match="precision"):
        pcground.make_segmenter("cnn", precision="int4")
    caffe = tmp_path / "x.caffemodel"
    caffe.write_bytes(b"")
    with pytest.raises(ValueError, match=".caffemodel"):
        calibrate_weights(caffe, [])


@pytest.mark.parametrize("model", SHIPPED)
def test_shipped_calibrations_are_current(model):
    cal = load_calibration(shipped_weights(model))     # sha-256 of the shipped .pt
    assert cal["model"] == model and cal["images"] >= 20
    assert all("semantickitti" not in f for f in cal["frames"])   # no labelled frame
    assert cal["agreement"] < 0.01


_AVX2_PROBE = """
import sys, numpy as np, torch, pcground
seg = pcground.make_segmenter("cnn", device="cpu", precision="int8", threads=1)
x = np.load(sys.argv[1])
np.save(sys.argv[2], seg.engine(x))
"""


def test_int8_gives_the_same_scores_with_avx2_kernels(tmp_path, sim_scans):
    info = cpu_info()
    if info.effective_isa not in ("AVX-512", "AMX"):
        pytest.skip(f"needs a CPU beyond AVX2 to compare with AVX2 kernels ({info.describe()})")
    seg = _fp32("L05+deconv")
    x = np.stack([seg.network_input(c).data for _, c in sim_scans])
    np.save(tmp_path / "x.npy", x)
    outs = []
    for tag, extra in (("native", {}), ("avx2", {"ONEDNN_MAX_CPU_ISA": "AVX2",
                                                  "ATEN_CPU_CAPABILITY": "avx2"})):
        env = {**os.environ, **extra}
        subprocess.run([sys.executable, "-c", _AVX2_PROBE, str(tmp_path / "x.npy"),
                        str(tmp_path / f"{tag}.npy")], env=env, check=True)
        outs.append(np.load(tmp_path / f"{tag}.npy"))
    assert np.abs(outs[0] - outs[1]).max() < 5e-3
    assert ((outs[0] >= 0.4) == (outs[1] >= 0.4)).mean() > 0.999


def test_shipped_default_int8_matches_fp32_on_real_frames():
    path = data_path("semantickitti")
    from pcground import io
    from pcground.evaluation import evaluate, semantickitti_gt

    q = pcground.make_segmenter("cnn", device="cpu", precision="int8")
    f = pcground.make_segmenter("cnn", device="cpu", precision="fp32")
    for p in sorted(path.glob("*.bin")):
        pts = io.read_kitti_bin(p)
        gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(pts)))
        a, b = q.segment(pts), f.segment(pts)
        assert (a.mask == b.mask).mean() > 0.998, p.name
        assert abs(evaluate(a.mask, gt).f1 - evaluate(b.mask, gt).f1) < 0.002, p.name


def test_cli_calibrate_int8(tmp_path, sim_scans):
    from pcground.cli import main
    from pcground.io import write_cloud

    w = tmp_path / "w.pt"
    shutil.copy(shipped_weights("L03+deconv-inc"), w)
    frames = tmp_path / "frames"
    for name, c in sim_scans[:2]:
        write_cloud(frames / f"{name}.bin", c)
    assert main(["calibrate-int8", "--weights", str(w), "--frames", str(frames), "-q"]) == 0
    assert load_calibration(w)["images"] == 2
    assert main(["calibrate-int8", "--weights", str(w), "--frames",
                 str(tmp_path / "none")]) == 2


def test_auto_goes_on_without_int8_where_torch_cannot_quantise(monkeypatch, caplog):
    from pcground.cnn import quant

    if not cpu_info().fast_int8:
        pytest.skip("auto picks int8 only with AVX2 or more")
    monkeypatch.setattr(quant, "_supported_engines", lambda: ["qnnpack"])   # no oneDNN
    with caplog.at_level("WARNING"):
        seg = pcground.make_segmenter("cnn", model="L03+deconv-inc", device="cpu",
                                      backend="torch")
    assert seg.precision in ("fp32", "bf16")
    assert "int8 unavailable" in caplog.text and "onednn" in caplog.text
    with pytest.raises(RuntimeError, match="onednn"):
        pcground.make_segmenter("cnn", model="L03+deconv-inc", precision="int8")
