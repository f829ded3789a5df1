import pytest

torch = pytest.importorskip("torch")

from pcground.cnn import MODEL_NAMES  # noqa: E402
from pcground.cnn.models import build_model, count_parameters  # noqa: E402

# hand-computed from the tabulated layers: sum of k*k*cin/groups*cout + cout per layer
EXPECTED_PARAMS = {
    "L05+deconv": 8736 + 14448 + 10416 + 28824 + 13888 + 2050,
    "L04-conv-dec": 1184 + 3216 + 4640 + 578,
    "L03+deconv-inc": 224 + 3216 + 25120 + 6402,
    "L03+deconv-inc-multich": 2240 + 320160 + 2509120 + 64002,
}


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_parameter_counts_and_output_shape(name):
    net = build_model(name).eval()
    assert count_parameters(net) == EXPECTED_PARAMS[name]
    with torch.inference_mode():
        y = net(torch.zeros(2, 3, 64, 360))
        raw = net.body(torch.zeros(1, 3, 64, 360))
    assert tuple(y.shape) == (2, 2, 64, 360)
    assert tuple(raw.shape) == (1, 2, 64, 360)  # the tabulated layers give 64 x 360 exactly


def test_layer_details():
    l05 = build_model("L05+deconv").body
    convs = [m for m in l05 if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    spec = [(m.kernel_size[0], m.out_channels, m.stride[0], m.padding[0], m.groups)
            for m in convs]
    assert spec == [(11, 24, 1, 5, 1), (5, 48, 2, 2, 2), (3, 48, 1, 1, 2), (5, 24, 2, 2, 1),
                    (3, 64, 1, 1, 1), (4, 2, 1, 2, 1)]
    assert isinstance(convs[3], torch.nn.ConvTranspose2d)
    relus = sum(isinstance(m, torch.nn.ReLU) for m in l05)
    assert relus == len(convs) - 1  # ReLU after every layer but the last
    l04 = build_model("L04-conv-dec").body
    assert l04[0].factor == pytest.approx(0.2)
    multich = build_model("L03+deconv-inc-multich").body
    assert [m.out_channels for m in multich if isinstance(m, torch.nn.Conv2d)] == [80, 160, 320]
    for m in convs:
        assert torch.all(m.bias == 0)  # zero biases at init


@pytest.mark.parametrize("name", MODEL_NAMES)
@pytest.mark.parametrize("shape", [(32, 360), (64, 1024), (128, 2048), (30, 500)])
def test_other_sizes(name, shape):
    net = build_model(name).eval()
    with torch.inference_mode():
        y = net(torch.zeros(1, 3, *shape))
    assert tuple(y.shape) == (1, 2, *shape)


def test_unknown_model():
    with pytest.raises(ValueError, match="L05"):
        build_model("L99")
