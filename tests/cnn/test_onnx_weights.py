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


def _fresh_process(code: str) -> str:
    """stdout of ``code`` run in a fresh interpreter (asserting it succeeded)."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_onnxruntime_backend_runs_without_torch():
    out = _fresh_process(
        "import sys, numpy as np, pcground\n"
        "seg = pcground.make_segmenter('cnn', backend='onnxruntime')\n"
        "r = seg.segment(np.array([[10, 0, -1.73, .3], [5, 1, .5, .3]], np.float32))\n"
        "assert r.score.dtype == np.float32 and len(r) == 2\n"
        "assert seg.weights_path.endswith('L04-conv-dec.onnx'), seg.weights_path\n"
        "print('torch' in sys.modules)\n")
    assert out.strip() == "False"


def test_the_default_runs_without_torch():
    """backend='auto' (the default) takes the shipped ONNX file on a CPU machine: the first
    call does not pay for ``import torch`` (the first-call target of docs/speed.md)."""
    out = _fresh_process(
        "import sys, pcground\n"
        "from pcground import sim\n"
        "cloud = sim.scan(sim.scenes.urban(seed=3), sensor='HDL-64E', seed=3)[0]\n"
        "r = pcground.segment_ground(cloud)\n"
        "print(r.params['engine']['backend'], 'torch' in sys.modules)\n")
    from pcground.cnn.segmenter import _cuda_possible

    if _cuda_possible():
        pytest.skip("an NVIDIA driver is installed: backend='auto' takes torch (CUDA)")
    assert out.split() == ["onnxruntime", "False"]


def test_auto_backend_takes_torch_where_asked_or_needed(tmp_path):
    from pcground.cnn.segmenter import CNNConfig, resolve_backend

    def pick(**kw):
        return resolve_backend(CNNConfig(**kw))[0]

    assert pick(backend="torch") == "torch"
    assert pick(backend="onnxruntime") == "onnxruntime"
    assert pick(device="cpu") == "onnxruntime"
    assert pick(device="cuda") == "torch"
    assert pick(device="cpu", precision="int8") == "torch"
    assert pick(device="cpu", precision="bf16") == "torch"
    assert pick(device="cpu", precision="fp32") == "onnxruntime"
    # a .pt file has no ONNX form (torch loads it anyway); an .onnx file has only that
    assert pick(device="cpu", weights=str(tmp_path / "w.pt")) == "torch"
    assert pick(device="cpu", weights=str(tmp_path / "w.onnx")) == "onnxruntime"
    # no ONNX file is shipped for the multi-channel net
    assert pick(device="cpu", model="L03+deconv-inc-multich") == "torch"
    # L05+deconv runs faster in int8 with torch, where the CPU runs int8
    from pcground.runtime import cpu_info

    assert pick(device="cpu", model="L05+deconv") == ("torch" if cpu_info().fast_int8
                                                      else "onnxruntime")
    assert pick(device="cpu", model="L05+deconv", precision="fp32") == "onnxruntime"
    seg = pcground.make_segmenter("cnn", device="cpu", precision="int8")
    assert seg.engine_info == {"backend": "torch", "precision": "int8", "device": "cpu"}


def test_auto_backend_without_onnxruntime_is_torch(monkeypatch):
    from pcground.cnn import segmenter as sm

    monkeypatch.setattr(sm, "_onnxruntime_installed", lambda: False)
    assert sm.resolve_backend(sm.CNNConfig(device="cpu")) == (
        "torch", "onnxruntime is not installed (or does not import)")
    assert pcground.make_segmenter("cnn", device="cpu").backend == "torch"
    # an .onnx file still goes to onnxruntime, whose absence then names the package
    assert sm.resolve_backend(sm.CNNConfig(device="cpu", weights="m.onnx"))[0] == "onnxruntime"


def test_auto_backend_for_l05_follows_the_cpu(monkeypatch):
    from pcground import runtime
    from pcground.cnn import segmenter as sm

    cpu = runtime.cpu_info()
    monkeypatch.setattr(runtime, "cpu_info",
                        lambda: runtime.CpuInfo(cpu.model, True, False, False, False))
    assert sm.resolve_backend(sm.CNNConfig(device="cpu", model="L05+deconv"))[0] == "torch"
    monkeypatch.setattr(runtime, "cpu_info",
                        lambda: runtime.CpuInfo(cpu.model, False, False, False, False))
    assert sm.resolve_backend(sm.CNNConfig(device="cpu", model="L05+deconv"))[0] \
        == "onnxruntime"   # no int8 on a CPU without AVX2: the fast start


def test_a_broken_onnxruntime_counts_as_absent(monkeypatch):
    import builtins

    from pcground.cnn import segmenter as sm

    real = builtins.__import__

    def fake(name, *a, **kw):
        if name == "onnxruntime":
            raise OSError("libonnxruntime.so: cannot open shared object file")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", fake)
    assert sm._onnxruntime_installed() is False
    assert sm.resolve_backend(sm.CNNConfig(device="cpu"))[0] == "torch"


def test_auto_backend_on_a_machine_with_a_gpu_driver_is_torch(monkeypatch):
    from pcground.cnn import segmenter as sm

    monkeypatch.setattr(sm, "_cuda_possible", lambda: True)
    assert sm.resolve_backend(sm.CNNConfig())[0] == "torch"
    assert sm.resolve_backend(sm.CNNConfig(device="cpu"))[0] == "onnxruntime"


def test_onnx_and_torch_segment_alike(sim_cloud):
    pytest.importorskip("torch")
    a = pcground.make_segmenter("cnn", backend="onnxruntime").segment(sim_cloud)
    b = pcground.make_segmenter("cnn", device="cpu", precision="fp32",
                                backend="torch").segment(sim_cloud)
    assert a.params["engine"]["backend"] == "onnxruntime"
    assert b.params["engine"] == {"backend": "torch", "precision": "fp32", "device": "cpu"}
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
        pcground.make_segmenter("cnn", backend="torch", weights=str(shipped_onnx("L05+deconv")))
    with pytest.raises(ValueError, match="runs on the CPU"):
        pcground.make_segmenter("cnn", backend="onnxruntime", device="cuda")


def test_engines_record_their_thread_count(sim_cloud, monkeypatch):
    from pcground import runtime

    monkeypatch.setattr(runtime, "IDLE_GAP_S", float("inf"))   # no frame after an idle gap
    seg = pcground.make_segmenter("cnn", backend="onnxruntime", threads=1)
    seg.segment(sim_cloud)
    assert seg.engine.last_threads == 1
    auto = pcground.make_segmenter("cnn", backend="onnxruntime")
    auto.segment(sim_cloud)
    assert auto.engine.last_threads == runtime.available_cores()


def test_onnxruntime_takes_one_thread_after_an_idle_gap(sim_cloud, monkeypatch):
    """threads=None: every core within a run of frames, one thread in a frame after an idle
    gap (runtime.after_idle: the other cores asleep); a given count is kept either way. The
    scores are the same."""
    import time

    from pcground import runtime

    monkeypatch.setattr(runtime, "available_cores", lambda: 2)
    monkeypatch.setattr(runtime, "IDLE_GAP_S", 0.05)
    auto = pcground.make_segmenter("cnn", backend="onnxruntime")
    fixed = pcground.make_segmenter("cnn", backend="onnxruntime", threads=2)
    scores = {}
    for idle in (False, True):
        for name, seg in (("auto", auto), ("fixed", fixed)):
            seg.segment(sim_cloud)   # a frame just before: no gap
            if idle:
                time.sleep(0.08)     # a stream's gap, the process asleep
            r = seg.segment(sim_cloud)
            want = 1 if idle and name == "auto" else 2
            assert seg.engine.last_threads == want, (name, idle)
            scores[name, idle] = r.score
    for key, s in scores.items():
        np.testing.assert_array_equal(s, scores["auto", False], err_msg=str(key))


def test_onnxruntime_threads_do_not_spin_between_calls(sim_cloud, monkeypatch):
    """With a core free for every thread they spin within a call only
    (session.force_spinning_stop): after the call the process takes no CPU while the caller
    waits (with spinning left on, onnxruntime's threads keep a core busy for a while after
    every call). Beside a busy process they do not spin at all."""
    import time

    from pcground import runtime

    seg = pcground.make_segmenter("cnn", backend="onnxruntime", threads=2)
    monkeypatch.setattr(runtime, "cores_free_now", lambda: 2)
    for _ in range(5):
        seg.segment(sim_cloud)
    assert seg.engine.last_threads == 2 and seg.engine.last_spinning
    c0 = time.process_time()
    time.sleep(0.3)
    assert time.process_time() - c0 < 0.02
    monkeypatch.setattr(runtime, "cores_free_now", lambda: 1)   # a busy neighbour
    seg.segment(sim_cloud)
    assert seg.engine.last_threads == 2 and not seg.engine.last_spinning


def test_onnxruntime_keeps_every_core_beside_busy_processes(sim_cloud, monkeypatch):
    """onnxruntime's work-stealing pool is not sized down to the free cores (docs/speed.md:
    fewer threads were slower beside busy processes); torch's is."""
    from pcground import runtime

    monkeypatch.setattr(runtime, "IDLE_GAP_S", float("inf"))   # no frame after an idle gap
    monkeypatch.setattr(runtime, "available_cores", lambda: 4)
    monkeypatch.setattr(runtime, "free_cores", lambda cores=None: 1)
    ort_seg = pcground.make_segmenter("cnn", backend="onnxruntime")
    ort_seg.segment(sim_cloud)
    assert ort_seg.engine.last_threads == 4
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    try:
        torch_seg = pcground.make_segmenter("cnn", backend="torch", device="cpu")
        torch_seg.segment(sim_cloud)
        assert torch_seg.engine.last_threads == 1
    finally:
        torch.set_num_threads(before)   # the count is process-wide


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

    onnx = pytest.importorskip("onnx")
    # the taps of each last C -> 1 convolution (L05+deconv 4 x 4, L04-conv-dec 3 x 3)
    for name, taps in (("L05+deconv", 16), ("L04-conv-dec", 9), ("L03+deconv-inc", 0)):
        assert OnnxEngine.from_file(shipped_onnx(name), threads=1).log_odds, name
        # every size a constant of the trace (no Shape arithmetic: each node is 2-10 us of
        # onnxruntime's time); a tap one slice (not one per axis), crops besides
        ops = [n.op_type for n in onnx.load(str(shipped_onnx(name))).graph.node]
        assert "Shape" not in ops, (name, ops)
        assert taps <= ops.count("Slice") <= taps + 4, (name, ops)
    # a last transposed convolution: its padding the convolution's own, its phases one pixel
    # shuffle
    ops = [n.op_type for n in onnx.load(str(shipped_onnx("L03+deconv-inc"))).graph.node]
    assert ops.count("DepthToSpace") == 1 and not {"Transpose", "Pad", "Slice"} & set(ops)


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


def test_ground_probability_is_the_clipped_logistic_computed_in_place():
    from pcground.cnn.inference import _ground_probability

    d = np.concatenate([np.linspace(-80.0, 80.0, 4001, dtype=np.float32),
                        np.float32([0.0, -0.0, 60.0, -60.0, 1e-8])]).reshape(1, 1, -1)
    ref = (1.0 / (1.0 + np.exp(np.clip(d, -60.0, 60.0)))).astype(np.float32)
    buf = d.copy()
    got = _ground_probability(buf)
    assert got.dtype == np.float32 and got.shape == d.shape
    assert got is buf                      # computed in the array it was given
    np.testing.assert_array_equal(got, ref)
    # clipped at +-60: -80 as -60, +80 as +60
    assert got[0, 0, 0] == got[0, 0, -2] and got[0, 0, 4000] == got[0, 0, -3] > 0.0
    # a float64 difference (a torch / numpy caller's) gives float32 probabilities too
    np.testing.assert_array_equal(_ground_probability(d.astype(np.float64)), ref)
