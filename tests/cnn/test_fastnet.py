"""The CPU inference form of the nets (pcground.cnn.fastnet) computes the same function."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pcground.cnn import MODEL_NAMES  # noqa: E402
from pcground.cnn.fastnet import _PhaseDeconv, inference_net  # noqa: E402
from pcground.cnn.inference import Engine  # noqa: E402
from pcground.cnn.models import build_model  # noqa: E402


def _net(name, seed=0, in_channels=3):
    torch.manual_seed(seed)
    net = build_model(name, in_channels).eval()
    for m in net.modules():  # non-zero biases, so that a bias mistake shows
        if getattr(m, "bias", None) is not None:
            torch.nn.init.normal_(m.bias, 0.0, 0.1)
    return net


def _log_odds(net, x):
    with torch.inference_mode():
        logits = net(x)
    return (logits[:, 0] - logits[:, 1]).numpy()


@pytest.mark.parametrize("name", MODEL_NAMES)
@pytest.mark.parametrize("shape", [(1, 3, 64, 360), (2, 3, 32, 512), (1, 3, 17, 101),
                                   (1, 3, 5, 9)])
def test_inference_form_equals_the_net(name, shape):
    net = _net(name)
    fast = inference_net(net)
    x = torch.randn(*shape)
    ref = _log_odds(net, x)
    for xx in (x, x.contiguous(memory_format=torch.channels_last)):
        with torch.inference_mode():
            got = fast(xx).numpy()
        assert got.shape == ref.shape == (shape[0],) + shape[2:]
        np.testing.assert_allclose(got, ref, rtol=0, atol=2e-5 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("k,s,p", [(5, 2, 2), (10, 4, 3), (4, 2, 1), (3, 1, 1), (6, 3, 0),
                                   (2, 2, 0), (7, 2, 5)])
def test_polyphase_deconvolution_any_geometry(k, s, p):
    """Every stride / kernel / padding gives ConvTranspose2d's output, size included."""
    torch.manual_seed(k * 100 + s * 10 + p)
    dec = torch.nn.ConvTranspose2d(6, 4, k, s, p).eval()
    x = torch.randn(2, 6, 9, 13)
    with torch.inference_mode():
        ref = dec(x)
        got = _PhaseDeconv(dec)(x)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-5)


@pytest.mark.parametrize("k,s,p", [(5, 2, 2), (10, 4, 3), (4, 2, 1), (3, 1, 1), (6, 3, 0),
                                   (2, 2, 0), (7, 2, 5)])
def test_polyphase_deconvolution_to_one_channel(k, s, p):
    """The one-channel form (a last layer's log-odds: a pixel shuffle of the phases) gives
    ConvTranspose2d's output too, with the padding the convolution's own where it is alike on
    both sides and a pad or crop before it where not, contiguous."""
    torch.manual_seed(k * 100 + s * 10 + p + 1)
    dec = torch.nn.ConvTranspose2d(6, 1, k, s, p).eval()
    for x in (torch.randn(2, 6, 9, 13), torch.randn(1, 6, 16, 90)):
        with torch.inference_mode():
            ref = dec(x)
            got = _PhaseDeconv(dec)(x)
            last = _PhaseDeconv(dec).channels_last(x)
        assert got.shape == ref.shape and last.shape == ref.shape[:1] + ref.shape[2:] + (1,)
        assert last.is_contiguous()
        np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-5)
        np.testing.assert_array_equal(last[..., 0].numpy(), got[:, 0].numpy())


@pytest.mark.parametrize("k,pad", [(3, 1), (4, 2), (5, 2), (4, 0), (1, 0), (2, 1)])
def test_shift_add_convolution_is_the_log_odds_convolution(k, pad):
    """The C -> 1 last convolution as a product and shifted adds (one run of the flattened,
    padded taps per tap) equals the two-channel convolution's log-odds, any kernel size and
    padding, and its output is contiguous (torch's sigmoid of a strided map differs by an
    ulp)."""
    from pcground.cnn.fastnet import _ShiftAddConv

    torch.manual_seed(k * 10 + pad)
    conv = torch.nn.Conv2d(5, 2, k, 1, pad).eval()
    sign = torch.tensor([1.0, -1.0])
    for x in (torch.randn(2, 5, 7, 11), torch.randn(1, 5, 64, 36)):
        with torch.inference_mode():
            y = conv(x)
            ref = (y[:, 0] - y[:, 1])[:, None]
            got = _ShiftAddConv(conv, sign)(x)
        assert got.shape == ref.shape and got.is_contiguous()
        np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-5)


def test_unsupported_layers_are_refused():
    with pytest.raises(ValueError, match="unsupported transposed"):
        _PhaseDeconv(torch.nn.ConvTranspose2d(4, 4, 3, 2, 1, output_padding=1))
    net = _net("L04-conv-dec")
    net.body = torch.nn.Sequential(*list(net.body)[:-2])  # ends on a 32-channel conv
    with pytest.raises(ValueError, match="two class logits"):
        inference_net(net)


def test_the_source_net_still_trains():
    """Building the inference form (as the training's evaluation does) leaves the net's
    parameters trainable and unshared."""
    net = _net("L04-conv-dec")
    fast = inference_net(net)
    assert all(p.requires_grad for p in net.parameters())
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    x = torch.randn(1, 3, 16, 32)
    assert not np.allclose(_log_odds(net, x), fast(x).detach().numpy())


@pytest.mark.parametrize("name", ["L05+deconv", "L03+deconv-inc"])
def test_engine_uses_it_and_gives_the_softmax(name):
    net = _net(name, seed=3)
    x = np.random.default_rng(0).normal(size=(2, 3, 64, 360)).astype(np.float32)
    with torch.inference_mode():
        ref = torch.softmax(net(torch.from_numpy(x)), dim=1)[:, 0].numpy()
    fast = Engine(_net(name, seed=3), threads=1)
    plain = Engine(_net(name, seed=3), threads=1, fast=False)
    assert fast._fast is not None and plain._fast is None
    np.testing.assert_allclose(fast(x), ref, atol=2e-6)
    np.testing.assert_allclose(plain(x), ref, atol=2e-6)


def test_engine_bf16_matches_fp32_closely():
    from pcground.runtime import cpu_info

    if not cpu_info().fast_bf16:
        pytest.skip("bf16 only where the CPU runs it natively (AMX / AVX512-BF16)")
    net = _net("L05+deconv", seed=5)
    x = np.random.default_rng(1).normal(size=(1, 3, 64, 360)).astype(np.float32)
    p32 = Engine(_net("L05+deconv", seed=5), threads=1)(x)
    p16 = Engine(net, threads=1, precision="bf16")(x)
    assert np.abs(p16 - p32).max() < 0.03


def test_a_net_ending_in_relu_is_refused():
    net = _net("L04-conv-dec")
    net.body = torch.nn.Sequential(*list(net.body)[:-1])
    with pytest.raises(ValueError, match="must be a convolution"):
        inference_net(net)
