"""int8 inference of the paper's nets on the CPU: static quantisation, calibrated ahead.

:func:`calibrate` runs a net's inference form (:mod:`pcground.cnn.fastnet`) in fp32 on range
images of real scans and records, with torch's histogram observer, the quantisation of the
input of every layer after the first (a scale and a zero point: the range that minimises the
quantisation error of the values seen). :class:`QuantizedNet` is the int8 form:

* the first convolution runs in fp32 on the unquantised input (8-bit input cost accuracy:
  docs/cnn.md), and its output is quantised to uint8;
* every later convolution but the last runs in int8 with oneDNN: per-output-channel symmetric
  int8 weights, uint8 activations, int32 accumulation, a fused ReLU where the net has one. A
  transposed convolution runs as its polyphase convolution (:mod:`pcground.cnn.fastnet`) in
  int8, then the interleave of whole pixels;
* the last layer (the log-odds) runs in fp32 on the dequantised activations, so the scores'
  resolution is not int8's.

The calibration is data: a JSON file beside the weights (``<stem>.int8.json``, written by
:func:`pcground.cnn.segmenter.calibrate_weights` / ``pcground calibrate-int8``; the weights
file is not touched), bound to them by their sha-256, and it names the frames that made it.

oneDNN picks its int8 kernels per CPU (AMX, AVX-512 VNNI, AVX2). On this project's AMX machine,
``ONEDNN_MAX_CPU_ISA=AVX2`` gave the same probabilities on the six labelled KITTI frames as
AMX to a mean absolute difference of 7e-8 (largest 8e-4) and the same masks, so the AVX2
kernels' int16 intermediate sums did not saturate and the weights keep all 8 bits
(``reduce_range=False``). Accuracy and speed on both CPU classes: docs/cnn.md, docs/speed.md.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import logging
import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .fastnet import InferenceNet, _PhaseDeconv, fit_size
from .weights_io import calibration_path

__all__ = ["calibrate", "quantized_net", "QuantizedNet", "CALIBRATION_FORMAT",
           "check_calibration", "calibration_path", "load_calibration", "write_calibration"]

log = logging.getLogger(__name__)

# torch 2.13 marks its quantised tensor creation functions as deprecated (UserWarning on first
# use); this module needs them and the project pins torch, so that one warning is silenced
# (a narrow filter: that message only)
warnings.filterwarnings("ignore", category=UserWarning,
                        message=r"torch\.quantize_per_tensor, torch\.quantize_per_channel")

#: ``format`` of the calibrations (``<stem>.int8.json``) this module writes and reads.
CALIBRATION_FORMAT = "pcground-int8/1"


def _supported_engines() -> list[str]:
    return list(torch.backends.quantized.supported_engines)


@contextlib.contextmanager
def _engine(name: str = "onednn"):
    """torch's quantised engine set to ``name`` while weights are packed, then restored (the
    packed weights keep their engine; the process-wide setting is the user's)."""
    old = torch.backends.quantized.engine
    if name not in _supported_engines():
        raise RuntimeError(f"this torch build has no {name!r} quantised engine "
                           f"(has: {', '.join(_supported_engines()) or 'none'})")
    torch.backends.quantized.engine = name
    try:
        yield
    finally:
        torch.backends.quantized.engine = old


def _layers(net: InferenceNet) -> list[nn.Module]:
    if not isinstance(net, InferenceNet):
        raise TypeError(f"expected a pcground.cnn.fastnet.InferenceNet, got {type(net).__name__}")
    return list(net.layers)


def _split(layers: list[nn.Module]) -> tuple[int, int]:
    """(index of the first convolution, index of the last layer)."""
    first = next(i for i, m in enumerate(layers) if not _is_scale(m))
    if not isinstance(layers[first], nn.Conv2d):
        raise ValueError("int8 needs a Conv2d as the first convolution")
    if len(layers) - 1 - first < 2:
        raise ValueError("int8 needs at least one layer between the first convolution and "
                         "the last")
    return first, len(layers) - 1


def calibrate(net: InferenceNet, batches: Iterable[np.ndarray], *,
              frames: list[str] | None = None) -> dict[str, Any]:
    """Quantisation parameters of the activations of ``net``, from fp32 runs on ``batches``:
    the input of every layer after the first convolution, by torch's ``HistogramObserver``
    (the per-tensor uint8 range with the least quantisation error).

    Parameters
    ----------
    net : InferenceNet
        :func:`pcground.cnn.fastnet.inference_net` of the trained net.
    batches : iterable of float32 (B, C, R, W)
        Encoded range images of scans like the ones the net will see (never labelled test
        frames: the calibration is a choice).
    frames : list of str, optional
        Names of the scans, recorded in the result.

    Returns
    -------
    dict
        JSON-serialisable: ``format``, ``activations`` ([scale, zero point] of the input of
        each layer after the first convolution), ``images``, ``frames``, ``agreement`` (the
        mean absolute ground-probability difference of the int8 net to fp32 on these same
        images), ``observer``.
    """
    from torch.ao.quantization.observer import HistogramObserver

    layers = _layers(net)
    first, last = _split(layers)
    xs = [torch.from_numpy(np.ascontiguousarray(b, dtype=np.float32)) for b in batches]
    for b in xs:
        if b.ndim != 4 or b.shape[1] != layers[first].in_channels:
            raise ValueError(f"calibration batches must be (B, {layers[first].in_channels}, R, "
                             f"W), got {tuple(b.shape)}")
    n = sum(int(b.shape[0]) for b in xs)
    if not n:
        raise ValueError("calibration needs at least one range image")
    obs = [HistogramObserver(dtype=torch.quint8, qscheme=torch.per_tensor_affine)
           for _ in range(first + 1, last + 1)]
    refs = []
    with torch.inference_mode():
        for x in xs:
            y = x.contiguous(memory_format=torch.channels_last)
            for i, (m, relu) in enumerate(zip(layers, net._relu_after)):
                if i > first:
                    obs[i - first - 1](y.float())
                y = m(y)
                if relu:
                    y = torch.relu(y)
            refs.append(torch.sigmoid(y))
    acts = []
    for o in obs:
        sc, zp = o.calculate_qparams()
        acts.append([float(sc.reshape(-1)[0]), int(zp.reshape(-1)[0])])
    cal = {"format": CALIBRATION_FORMAT, "activations": acts}
    qnet = QuantizedNet(net, cal)
    with torch.inference_mode():
        err = float(np.mean([float((torch.sigmoid(qnet(x)) - r).abs().mean())
                             for x, r in zip(xs, refs)]))
    cal.update(images=n, frames=list(frames or []), agreement=round(err, 7),
               observer="HistogramObserver(quint8, per tensor)")
    return cal


def check_calibration(cal: Any, layers: list[nn.Module], where: str = "the weights") -> None:
    """Refuse a calibration that does not fit the net of ``layers``; the message names
    ``where``."""
    if not isinstance(cal, dict) or cal.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"{where}: meta['int8'] is not a {CALIBRATION_FORMAT} calibration")
    first, last = _split(layers)
    pts = cal.get("activations")
    if not isinstance(pts, list) or len(pts) != last - first:
        raise ValueError(f"{where}: the int8 calibration has "
                         f"{len(pts) if isinstance(pts, list) else 'no'} activation points for "
                         f"a net of {last - first} quantised layers")
    for i, p in enumerate(pts):
        ok = (isinstance(p, (list, tuple)) and len(p) == 2 and np.isfinite(p[0]) and p[0] > 0
              and float(p[1]).is_integer() and 0 <= p[1] <= 255)
        if not ok:
            raise ValueError(f"{where}: int8 activation point {i} is {p!r}, not "
                             "[scale > 0, zero point in 0..255]")


def _qconv(conv: nn.Conv2d | _PhaseDeconv, relu: bool, out_q: tuple[float, int],
           reduce_range: bool) -> nn.Module:
    """The int8 module of one convolution (its output quantised with ``out_q``)."""
    from torch.ao.nn import quantized as nnq
    from torch.ao.nn.intrinsic import quantized as nniq

    if isinstance(conv, _PhaseDeconv):
        w, b = conv.weight.detach(), conv.bias.detach()
        ylo, yhi, xlo, xhi = conv.taps
        pad = (-ylo, -xlo)
        if yhi != -ylo or xhi != -xlo:
            raise ValueError("int8 needs symmetric polyphase taps")
        float_conv = nn.Conv2d(w.shape[1], w.shape[0], tuple(w.shape[2:]), 1, pad)
        with torch.no_grad():
            float_conv.weight.copy_(w)
            float_conv.bias.copy_(b)
    else:
        float_conv = conv
    wmax = float_conv.weight.detach().abs().amax(dim=(1, 2, 3)).clamp_min(1e-12)
    qmax = 63.0 if reduce_range else 127.0
    scales = (wmax / qmax).double()
    qw = torch.quantize_per_channel(float_conv.weight.detach().float(), scales,
                                    torch.zeros_like(scales, dtype=torch.int64), 0, torch.qint8)
    cls = nniq.ConvReLU2d if relu else nnq.Conv2d
    q = cls(float_conv.in_channels, float_conv.out_channels, float_conv.kernel_size,
            stride=float_conv.stride, padding=float_conv.padding,
            dilation=float_conv.dilation, groups=float_conv.groups, bias=True)
    q.set_weight_bias(qw, float_conv.bias.detach().float())
    q.scale, q.zero_point = float(out_q[0]), int(out_q[1])
    return q


class _QPhase(nn.Module):
    """An int8 polyphase deconvolution: the int8 convolution, then the pixel interleave."""

    def __init__(self, deconv: _PhaseDeconv, qconv: nn.Module) -> None:
        super().__init__()
        self.qconv = qconv
        self.s = deconv.s
        self.geom = deconv.geom

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s, (kh, kw, ph, pw) = self.s, self.geom
        h, w = x.shape[-2:]
        oh, ow = (h - 1) * s + kh - 2 * ph, (w - 1) * s + kw - 2 * pw
        y = self.qconv(x)                                  # (B, s s c, mh, mw), channels-last
        bsz, c, mh, mw = y.shape[0], y.shape[1] // (s * s), y.shape[2], y.shape[3]
        y = y.permute(0, 2, 3, 1).reshape(bsz, mh, mw, s, s, c).permute(0, 1, 3, 2, 4, 5)
        y = y.reshape(bsz, mh * s, mw * s, c)[:, :oh, :ow]
        return y.contiguous().permute(0, 3, 1, 2)


class QuantizedNet(nn.Module):
    """The int8 form of an :class:`~pcground.cnn.fastnet.InferenceNet` with the calibration
    ``cal`` (:func:`calibrate`); the same interface ((B, K, R, C) float in, (B, R, C) log-odds
    out).

    The first convolution (with L04-conv-dec's ``input x 0.2`` before it) runs in fp32 and its
    output is quantised; the layers after it run in int8 up to the last, which runs in fp32
    on the dequantised activations. The input (z, ln d, intensity) is not quantised: 8 bits of
    it (about 0.04 m steps in z over its calibrated range) moved the cross-validated far
    recall by -0.009 (docs/cnn.md), the first convolution in fp32 by nothing.
    """

    def __init__(self, net: InferenceNet, cal: dict[str, Any], *,
                 reduce_range: bool = False) -> None:
        super().__init__()
        layers = _layers(net)
        check_calibration(cal, layers)
        first, last = _split(layers)
        acts = [(float(p[0]), int(p[1])) for p in cal["activations"]]
        self.head = nn.ModuleList(copy.deepcopy(m) for m in layers[:first + 1])
        self.head_relu = net._relu_after[first]
        self.q0 = acts[0]
        q = []
        with _engine("onednn"):
            for i in range(first + 1, last):
                m, relu = layers[i], net._relu_after[i]
                if not isinstance(m, (nn.Conv2d, _PhaseDeconv)):
                    raise ValueError(f"int8: unsupported layer {type(m).__name__}")
                qc = _qconv(m, relu, acts[i - first], reduce_range)
                q.append(_QPhase(m, qc) if isinstance(m, _PhaseDeconv) else qc)
        self.body = nn.ModuleList(q)
        self.last = copy.deepcopy(layers[last])
        self.last_relu = net._relu_after[last]
        self.name = net.name
        self.reduce_range = reduce_range
        self.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows, cols = x.shape[-2:]
        x = x.contiguous(memory_format=torch.channels_last)
        for m in self.head:
            x = m(x)
        if self.head_relu:
            x = torch.relu_(x)
        y = torch.quantize_per_tensor(x, self.q0[0], self.q0[1], torch.quint8)
        for m in self.body:
            y = m(y)
        y = self.last(y.dequantize().contiguous(memory_format=torch.channels_last))
        if self.last_relu:
            y = torch.relu_(y)
        return fit_size(y[:, 0], rows, cols)


def _is_scale(m: nn.Module) -> bool:
    return type(m).__name__ == "Scale"


def quantized_net(net: InferenceNet, cal: dict[str, Any], *,
                  reduce_range: bool = False) -> QuantizedNet:
    """The int8 form of ``net`` with the calibration ``cal`` (:func:`calibrate`);
    ``reduce_range`` limits the weights to 7 bits."""
    return QuantizedNet(net, cal, reduce_range=bool(reduce_range)).eval()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_calibration(weights: str | os.PathLike) -> dict[str, Any]:
    """The int8 calibration of a weights file (:func:`calibration_path`).

    Raises
    ------
    FileNotFoundError
        No calibration beside the weights; the message says how to make one.
    ValueError
        Unreadable, of another format, or made for other weights (sha-256 of the file).
    """
    weights = Path(weights)
    path = calibration_path(weights)
    if not path.is_file():
        raise FileNotFoundError(
            f"precision='int8': no int8 calibration {path.name} beside {weights}; make one "
            f"with `pcground calibrate-int8 --weights {weights} --frames <scans>` or use "
            "precision='fp32'")
    try:
        cal = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable int8 calibration ({err})") from None
    if not isinstance(cal, dict) or cal.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"{path} is not a {CALIBRATION_FORMAT} calibration")
    if cal.get("weights_sha256") != _sha256(weights):
        raise ValueError(f"{path} was calibrated for other weights than {weights} (sha-256 "
                         "differs): calibrate again")
    return cal


def write_calibration(weights: str | os.PathLike, cal: dict[str, Any], model: str) -> Path:
    """Bind ``cal`` to the weights file (its name and sha-256) and write it atomically to
    :func:`calibration_path` (never over the weights)."""
    from ..io._atomic import atomic_write_text

    weights = Path(weights)
    cal = {**cal, "weights": weights.name, "weights_sha256": _sha256(weights), "model": model}
    out = calibration_path(weights)
    atomic_write_text(out, json.dumps(cal, indent=1) + "\n", protect=(weights,))
    return out
