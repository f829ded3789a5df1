"""The shipped ONNX exports: same weights and metadata as the .pt files, and an onnxruntime
path that never imports torch."""

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

import pcground  # noqa: E402
from pcground.cnn.inference import OnnxEngine  # noqa: E402
from pcground.cnn.weights_io import shipped_onnx  # noqa: E402

ONNX_MODELS = ("L05+deconv", "L04-conv-dec", "L03+deconv-inc")


@pytest.fixture(scope="module")
def sim_cloud(urban_scan):
    return urban_scan[0]


@pytest.mark.parametrize("model", ONNX_MODELS)
def test_shipped_onnx_matches_the_shipped_weights(model):
    torch = pytest.importorskip("torch")
    from pcground.cnn.weights_io import load_weights, shipped_weights

    eng = OnnxEngine.from_file(shipped_onnx(model), threads=1)
    blob = load_weights(shipped_weights(model))
    assert eng.info["model"] == model
    assert eng.meta == json.loads(json.dumps(blob["meta"]))
    ref = pcground.make_segmenter("cnn", model=model, device="cpu", precision="fp32",
                                  ensemble=())
    x = np.random.default_rng(1).normal(size=(2, 3, 64, 360)).astype(np.float32)
    with torch.inference_mode():
        want = ref.engine(x)
    np.testing.assert_allclose(eng(x), want, atol=1e-4)


def test_onnxruntime_backend_runs_without_torch():
    code = ("import sys, numpy as np, pcground\n"
            "seg = pcground.make_segmenter('cnn', backend='onnxruntime')\n"
            "r = seg.segment(np.array([[10, 0, -1.73, .3], [5, 1, .5, .3]], np.float32))\n"
            "assert r.score.dtype == np.float32 and len(r) == 2\n"
            "assert seg.weights_path.endswith('L04-conv-dec.onnx'), seg.weights_path\n"
            "print('torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_onnx_and_torch_segment_alike(sim_cloud):
    pytest.importorskip("torch")
    a = pcground.make_segmenter("cnn", backend="onnxruntime").segment(sim_cloud)
    b = pcground.make_segmenter("cnn", device="cpu", precision="fp32").segment(sim_cloud)
    np.testing.assert_allclose(a.score, b.score, atol=1e-4)
    assert np.mean(a.mask != b.mask) < 1e-3


def test_onnx_weights_errors(tmp_path):
    torch = pytest.importorskip("torch")
    from pcground.cnn.inference import export_onnx
    from pcground.cnn.models import build_model

    bare = tmp_path / "bare.onnx"
    export_onnx(build_model("L03+deconv-inc").eval(), bare, in_channels=3, n_rings=64,
                columns=360)
    assert torch is not None
    with pytest.raises(ValueError, match="no pcground CNN metadata"):
        pcground.make_segmenter("cnn", model="L03+deconv-inc", backend="onnxruntime",
                                weights=str(bare))
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x08\x01not an onnx model")
    with pytest.raises(ValueError, match="junk.onnx"):
        pcground.make_segmenter("cnn", backend="onnxruntime", weights=str(junk))
    with pytest.raises(FileNotFoundError, match="no ONNX file"):
        pcground.make_segmenter("cnn", backend="onnxruntime", weights=str(tmp_path / "x.onnx"))
    with pytest.raises(ValueError, match="holds weights of 'L05"):
        pcground.make_segmenter("cnn", model="L03+deconv-inc", backend="onnxruntime",
                                weights=str(shipped_onnx("L05+deconv")))
    with pytest.raises(ValueError, match="backend='onnxruntime'"):
        pcground.make_segmenter("cnn", weights=str(shipped_onnx("L05+deconv")))


def test_engines_record_their_thread_count(sim_cloud):
    seg = pcground.make_segmenter("cnn", backend="onnxruntime", threads=1)
    seg.segment(sim_cloud)
    assert seg.engine.last_threads == 1
    auto = pcground.make_segmenter("cnn", backend="onnxruntime")
    auto.segment(sim_cloud)
    from pcground.runtime import available_cores

    assert 1 <= auto.engine.last_threads <= available_cores()


@pytest.mark.parametrize("name", ["L05+deconv", "L04-conv-dec", "L03+deconv-inc"])
def test_both_onnx_forms_give_the_torch_probabilities(name):
    """The inference form (output log_odds, the shipped files) and the module as it is (output
    logits) run under onnxruntime to the probabilities of the torch module."""
    torch = pytest.importorskip("torch")
    import io

    from pcground.cnn.inference import OnnxEngine, export_onnx
    from pcground.cnn.models import build_model

    torch.manual_seed(1)
    net = build_model(name).eval()
    for m in net.modules():
        if getattr(m, "bias", None) is not None:
            torch.nn.init.normal_(m.bias, 0.0, 0.1)
    x = np.random.default_rng(2).normal(size=(2, 3, 64, 360)).astype(np.float32)
    with torch.inference_mode():
        ref = torch.softmax(net(torch.from_numpy(x)), 1)[:, 0].numpy()
    for form, out in (("inference", "log_odds"), ("module", "logits")):
        buf = io.BytesIO()
        export_onnx(net, buf, in_channels=3, n_rings=64, columns=360, form=form)
        eng = OnnxEngine(buf.getvalue(), threads=1)
        assert eng.log_odds == (out == "log_odds")
        np.testing.assert_allclose(eng(x), ref, atol=1e-5)
    with pytest.raises(ValueError, match="form"):
        export_onnx(net, io.BytesIO(), in_channels=3, n_rings=64, columns=360, form="fast")


def test_shipped_onnx_files_are_the_inference_form():
    from pcground.cnn.inference import OnnxEngine

    for name in ("L05+deconv", "L04-conv-dec", "L03+deconv-inc"):
        assert OnnxEngine.from_file(shipped_onnx(name), threads=1).log_odds, name


def test_an_onnx_file_with_another_output_is_refused():
    torch = pytest.importorskip("torch")
    import io
    import warnings

    from pcground.cnn.models import build_model

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(build_model("L04-conv-dec").eval(), torch.zeros(1, 3, 8, 16), buf,
                          input_names=["range_image"], output_names=["scores"], dynamo=False)
    with pytest.raises(ValueError, match="output"):
        OnnxEngine(buf.getvalue(), source="other.onnx")
