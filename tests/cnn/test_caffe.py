"""The authors' caffemodels: the wire-format reader, the conversion, and OpenCV's own Caffe
importer as the independent reference."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import pcground  # noqa: E402
from pcground.cnn.caffe import (  # noqa: E402
    CAFFE_NAMES,
    _fields,
    _varint,
    load_caffemodel,
    read_caffemodel,
)

from conftest import data_path  # noqa: E402

RUNS = ("run01-true-ann-only", "run02-fake-ann-only", "run03-fake-pretrained")


def _caffemodel(net: str, run: str = "run03-fake-pretrained"):
    return data_path("paper_weights", f"{net}_{run}.caffemodel")


def _deploy(prototxt: str) -> str:
    """The training prototxt as a deploy net: an Input layer instead of the HDF5 layers, no
    loss / accuracy layers (brace-matched top-level ``layer { }`` blocks)."""
    blocks, depth, start, i = [], 0, None, 0
    text = prototxt
    while i < len(text):
        if text.startswith("layer", i) and depth == 0 and start is None:
            start = i
        ch = text[i]
        if ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0 and start is not None:
                blocks.append(text[start:i + 1])
                start = None
        i += 1
    keep = [b for b in blocks if not any(f'type: "{t}"' in b for t in
                                         ("HDF5Data", "SoftmaxWithLoss", "Accuracy"))]
    head = ('name: "deploy"\nlayer { name: "data" type: "Input" top: "data" '
            'input_param { shape { dim: 1 dim: 3 dim: 64 dim: 360 } } }\n')
    return head + "\n".join(keep)


def test_varint_and_field_reader():
    assert _varint(bytes([0x96, 0x01]), 0) == (150, 2)
    msg = bytes([0x08, 0x96, 0x01, 0x12, 0x03]) + b"abc" + bytes([0x1D]) + b"\x00\x00\x80\x3f"
    got = list(_fields(msg))
    assert got[0] == (1, 0, 150) and got[1] == (2, 2, b"abc") and got[2][:2] == (3, 5)
    for bad in (bytes([0x08, 0x96]), bytes([0x12, 0x05]) + b"ab", bytes([0x0B, 0x00])):
        with pytest.raises(ValueError):
            list(_fields(bad))


def test_malformed_caffemodels_are_refused(tmp_path):
    for name, blob in (("empty.caffemodel", b""), ("cut.caffemodel", bytes([0xA2, 0x06, 0x7F]))):
        p = tmp_path / name
        p.write_bytes(blob)
        with pytest.raises(ValueError, match=name):
            load_caffemodel(p, "L05+deconv")
    with pytest.raises(FileNotFoundError):
        load_caffemodel(tmp_path / "none.caffemodel", "L05+deconv")
    with pytest.raises(ValueError, match="topology"):
        load_caffemodel(tmp_path / "cut.caffemodel")


@pytest.mark.parametrize("net", sorted(CAFFE_NAMES))
def test_caffemodels_convert_with_every_layer_checked(net):
    layers = read_caffemodel(_caffemodel(net).read_bytes())
    convs = [ly for ly in layers if ly.type in ("Convolution", "Deconvolution")]
    assert convs and all(ly.num_output and ly.blobs for ly in convs)
    for run in RUNS:
        blob = load_caffemodel(_caffemodel(net, run))
        assert blob["model"] == CAFFE_NAMES[net] and blob["meta"]["fill"] == "column"
    with pytest.raises(ValueError, match="has|expects"):
        other = next(m for m in CAFFE_NAMES.values() if m != CAFFE_NAMES[net])
        load_caffemodel(_caffemodel(net), other)


@pytest.mark.parametrize("net", sorted(CAFFE_NAMES))
def test_conversion_matches_opencv_caffe_importer(net):
    cv2 = pytest.importorskip("cv2")
    from pcground.cnn.models import build_model

    proto = data_path("paper_weights", f"{net}.prototxt").read_text()
    ref = cv2.dnn.readNetFromCaffe(bytearray(_deploy(proto).encode()),
                                   bytearray(_caffemodel(net).read_bytes()))
    rng = np.random.default_rng(0)
    theirs = np.stack([rng.uniform(0.5, 2.0, (64, 360)), rng.normal(0.3, 0.2, (64, 360)),
                       rng.uniform(0, 1, (64, 360))]).astype(np.float32)[None]
    ref.setInput(theirs)
    want = ref.forward()[:, :, :64, :360]
    # the same image in this library's convention: [z/3, ln d, intensity], z = 3 * -(their z)
    ours = np.stack([-theirs[0, 1], theirs[0, 0] * math.log(10.0), theirs[0, 2]])[None]
    blob = load_caffemodel(_caffemodel(net))
    model = build_model(blob["model"]).eval()
    model.load_state_dict(blob["state_dict"])
    with torch.inference_mode():
        got = model(torch.from_numpy(np.ascontiguousarray(ours))).numpy()
    assert got.shape == (1, 2, 64, 360)
    np.testing.assert_allclose(got[:, ::-1], want, atol=1e-4, rtol=1e-4)


def test_authors_l05_runs_as_a_segmenter():
    from pcground import io
    from pcground.evaluation import evaluate, semantickitti_gt

    seg = pcground.make_segmenter("cnn", model="L05+deconv",
                                  weights=str(_caffemodel("L05-deconv")), precision="fp32")
    p = data_path("semantickitti", "ssc_000720.bin")
    pts = io.read_kitti_bin(p)
    gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(pts)))
    m = evaluate(seg.segment(pts), gt)
    assert m.f1 > 0.97 and m.ap > 0.99
    assert seg.meta["fill"] == "column" and seg.meta["source"].startswith("caffe:")


def test_column_fill():
    from pcground._kernels.encoding import fill_columns

    data = np.full((1, 5, 2), 9.0, np.float32)
    valid = np.zeros((5, 2), bool)
    data[0, 1, 0], data[0, 3, 0] = 1.0, 3.0
    valid[1, 0] = valid[3, 0] = True
    fill_columns(data, valid)
    np.testing.assert_array_equal(data[0, :, 0], [0, 1, 2, 3, 0])
    np.testing.assert_array_equal(data[0, :, 1], 0)
