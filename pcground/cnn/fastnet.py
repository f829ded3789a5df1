"""A CPU inference form of the paper's nets: the same function, computed with faster kernels.

:func:`inference_net` rewrites a :class:`~pcground.cnn.models.GroundNet` into an equivalent
module that returns the **ground log-odds** ``l0 - l1`` (so ``p(ground) = sigmoid(out)``, the
two-class softmax of the original logits). Three rewrites, each exact up to float rounding:

* **Transposed convolutions become polyphase convolutions.** A stride-``s`` transposed
  convolution is ``s x s`` ordinary convolutions over the input, one per output phase,
  interleaved. They run as one convolution with ``s^2`` times the output channels (taps a
  phase does not use are zero) followed by an interleave of whole pixels (channels-last).
  oneDNN runs ordinary convolutions faster than transposed ones: L05+deconv's 48 -> 24
  deconvolution took 6.2 ms and the polyphase form 5.6 ms on two AVX2 cores, although it
  multiplies 44 % more (zero) taps.
* **The last layer computes one channel, the log-odds.** Its two output channels are only ever
  used through their difference, so the difference of the two filters is applied instead.
* **A last convolution with one output channel runs as a matrix product and shifted adds.**
  ``k x k`` taps of a ``C -> 1`` convolution are one ``(H W, C) @ (C, k^2)`` product, whose
  ``k^2`` columns are summed at their offsets. oneDNN's kernels for so few output channels are
  slow (L05+deconv's 4 x 4 64 -> 2 conv: 5.2 ms; this form 1.4-1.7 ms).

In all, L05+deconv's network went from 28-34 ms to 23 ms on two AVX2 cores (docs/speed.md).

ReLUs run in place. ``tests/cnn/test_fastnet.py`` checks the rewritten net against the
original for every topology and several input sizes (and, where the CPU runs bf16, its bf16
probabilities against fp32).
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["inference_net", "InferenceNet"]


def _phase_conv(dec: nn.ConvTranspose2d, sign: torch.Tensor | None = None):
    """(conv weight, bias, pads, stride) of the polyphase form of ``dec``.

    ``sign``, a (out,) vector, first contracts the output channels (the log-odds of a last
    layer: ``[1, -1]``)."""
    if dec.groups != 1 or tuple(dec.dilation) != (1, 1) or tuple(dec.output_padding) != (0, 0):
        raise ValueError(f"unsupported transposed convolution {dec}")
    w = dec.weight.detach()                      # (in, out, kh, kw)
    b = dec.bias.detach() if dec.bias is not None else torch.zeros(w.shape[1])
    if sign is not None:
        w = torch.einsum("iokl,o->ikl", w, sign)[:, None]
        b = (b * sign).sum()[None]
    cin, cout, kh, kw = w.shape
    (sh, sw), (ph, pw) = dec.stride, dec.padding
    if sh != sw:
        raise ValueError(f"unsupported transposed convolution {dec} (unequal strides)")
    s = int(sh)
    taps = []
    for k, p in ((kh, ph), (kw, pw)):
        # output o = s*m + r takes input m + j through kernel tap r + p - s*j
        lo = min(-((-(r + p - k + 1)) // s) for r in range(s))
        hi = max((r + p) // s for r in range(s))
        taps.append((lo, hi))
    (ylo, yhi), (xlo, xhi) = taps
    ty, tx = yhi - ylo + 1, xhi - xlo + 1
    cw = torch.zeros(cout, s, s, cin, ty, tx, dtype=w.dtype)
    for ry in range(s):
        for t in range(ty):
            ky = ry + ph - s * (ylo + t)
            if not 0 <= ky < kh:
                continue
            for rx in range(s):
                for u in range(tx):
                    kx = rx + pw - s * (xlo + u)
                    if 0 <= kx < kw:
                        cw[:, ry, rx, :, t, u] = w[:, :, ky, kx].T
    # output channels ordered (ry, rx, c): the channels-last interleave then moves whole
    # pixels (see _PhaseDeconv.forward)
    cw = cw.permute(1, 2, 0, 3, 4, 5).reshape(s * s * cout, cin, ty, tx)
    cb = b.repeat(s * s)
    return cw, cb, (ylo, yhi, xlo, xhi), s, (kh, kw, ph, pw)


class _PhaseDeconv(nn.Module):
    """A transposed convolution as one ordinary convolution + ``pixel_shuffle``."""

    def __init__(self, dec: nn.ConvTranspose2d, sign: torch.Tensor | None = None) -> None:
        super().__init__()
        cw, cb, taps, s, geom = _phase_conv(dec, sign)
        self.weight = nn.Parameter(cw, requires_grad=False)
        self.bias = nn.Parameter(cb, requires_grad=False)
        self.taps, self.s, self.geom = taps, s, geom

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.channels_last(x).permute(0, 3, 1, 2)         # channels-last memory

    def channels_last(self, x: torch.Tensor) -> torch.Tensor:
        """The output as a (B, OH, OW, c) contiguous tensor.

        The sizes are Python integers (``int`` of the input's shape) and the batch size is
        never read: an ONNX export then traces every size as a constant, the batch axis
        staying dynamic (before, the size arithmetic was some 45 small nodes of onnxruntime's
        graph, 0.12 of L03+deconv-inc's 0.47 ms; docs/speed.md)."""
        ylo, yhi, xlo, xhi = self.taps
        s, (kh, kw, ph, pw) = self.s, self.geom
        h, w = int(x.shape[-2]), int(x.shape[-1])
        oh, ow = (h - 1) * s + kh - 2 * ph, (w - 1) * s + kw - 2 * pw
        mh, mw = (oh + s - 1) // s, (ow + s - 1) // s
        # rows m + ylo .. m + yhi for m in [0, mh): pad (or crop) the input to fit exactly;
        # a zero padding alike on both sides is the convolution's own (onnxruntime then keeps
        # its blocked layout through, instead of a Pad node between two reorders)
        pads = (-xlo, mw - w + xhi, -ylo, mh - h + yhi)
        if pads[0] == pads[1] >= 0 and pads[2] == pads[3] >= 0:
            y = F.conv2d(x, self.weight, self.bias, padding=(pads[2], pads[0]))
        else:
            y = F.conv2d(F.pad(x, pads), self.weight, self.bias)     # (B, s s c, mh, mw)
        c = int(y.shape[1]) // (s * s)
        if c == 1:
            # one channel (a last layer's log-odds): the phases' interleave is a
            # pixel shuffle (onnxruntime's DepthToSpace, one node for three)
            y = F.pixel_shuffle(y, s).reshape(-1, mh * s, mw * s, 1)
        else:
            # (B, mh, mw, ry, rx, c) -> (B, mh, ry, mw, rx, c): output pixel (s m + ry, s n + rx)
            y = y.permute(0, 2, 3, 1).reshape(-1, mh, mw, s, s, c).permute(0, 1, 3, 2, 4, 5)
            y = y.reshape(-1, mh * s, mw * s, c)
        if oh != mh * s or ow != mw * s:   # (sizes are constants of a trace)
            y = y[:, :oh, :ow]
        return y.contiguous()


class _ShiftAddConv(nn.Module):
    """A ``C -> 1`` convolution (stride 1) as ``(H W, C) @ (C, k^2)`` and shifted adds."""

    def __init__(self, conv: nn.Conv2d, sign: torch.Tensor) -> None:
        super().__init__()
        if conv.groups != 1 or tuple(conv.stride) != (1, 1) or tuple(conv.dilation) != (1, 1):
            raise ValueError(f"unsupported convolution {conv}")
        w = torch.einsum("oikl,o->ikl", conv.weight.detach(), sign)     # (C, kh, kw)
        b = (conv.bias.detach() * sign).sum() if conv.bias is not None else torch.zeros(())
        c, kh, kw = w.shape
        self.weight = nn.Parameter(w.reshape(c, kh * kw).contiguous(), requires_grad=False)
        self.bias = nn.Parameter(b.reshape(()), requires_grad=False)
        self.k = (kh, kw)
        self.pad = tuple(int(p) for p in conv.padding)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # sizes as Python integers, the batch never read: constants of an ONNX trace
        c, h, w = int(x.shape[1]), int(x.shape[2]), int(x.shape[3])
        kh, kw = self.k
        ph, pw = self.pad
        xm = x.permute(0, 2, 3, 1).reshape(-1, h * w, c)   # a view in channels-last
        # the k^2 partial sums are added in float32 whatever the product's precision
        y = torch.matmul(xm, self.weight.to(xm.dtype)).float().reshape(-1, h, w, kh * kw)
        # (B, k^2, hp, wp), zero-padded, one row more below: tap t's window of every output
        # row, read over the padded image's whole width, is then one run of the flattened
        # taps, t * hp * wp + dy * wp + dx onwards (one slice per tap, not one per axis); the
        # columns past the output's wrap into the next row and are cropped at the end
        hp, wp = h + 2 * ph + 1, w + 2 * pw
        flat = F.pad(y.permute(0, 3, 1, 2), (pw, pw, ph, ph + 1)).reshape(-1, kh * kw * hp * wp)
        oh, ow = h + 2 * ph - kh + 1, w + 2 * pw - kw + 1
        n = oh * wp
        out = flat[:, 0:n] + self.bias
        for t in range(1, kh * kw):
            dy, dx = divmod(t, kw)
            o = t * hp * wp + dy * wp + dx
            out = out + flat[:, o:o + n]      # the taps in the same order as before
        # contiguous, as the adds of 2-D windows were: torch's sigmoid over a strided map
        # takes another path, with values 1 ulp apart
        return out.reshape(-1, 1, oh, wp)[..., :ow].contiguous()


class _LogOddsConv(nn.Module):
    """A last ``Conv2d`` contracted to its log-odds channel (a plain one-channel conv)."""

    def __init__(self, conv: nn.Conv2d, sign: torch.Tensor) -> None:
        super().__init__()
        self.conv = nn.Conv2d(conv.in_channels, 1, conv.kernel_size, conv.stride, conv.padding,
                              conv.dilation, conv.groups)
        with torch.no_grad():
            self.conv.weight.copy_(torch.einsum("oikl,o->ikl", conv.weight, sign)[None])
            self.conv.bias.copy_((conv.bias * sign).sum()[None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class InferenceNet(nn.Module):
    """A :class:`~pcground.cnn.models.GroundNet` rewritten for CPU inference.

    ``forward`` takes a (B, K, R, C) float tensor (channels-last works best) and returns the
    (B, R, C) ground log-odds ``l0 - l1``, cropped or padded to the input's size as
    ``GroundNet.forward`` does.
    """

    def __init__(self, net) -> None:
        super().__init__()
        layers = list(net.body)
        sign = torch.tensor([1.0, -1.0])
        out: list[nn.Module] = []
        self._relu_after: list[bool] = []
        last = max(i for i, m in enumerate(layers) if isinstance(m, (nn.Conv2d,
                                                                     nn.ConvTranspose2d)))
        if len(layers) != last + 1:
            raise ValueError("the last layer of a GroundNet must be a convolution")
        if getattr(layers[last], "out_channels", None) != 2:
            raise ValueError("the last layer must give the two class logits")
        for i, m in enumerate(layers):
            if isinstance(m, nn.ReLU):
                if not out:
                    raise ValueError("a ReLU before any layer")
                self._relu_after[-1] = True
                continue
            if isinstance(m, nn.ConvTranspose2d):
                out.append(_PhaseDeconv(m, sign if i == last else None))
            elif isinstance(m, nn.Conv2d) and i == last:
                simple = m.groups == 1 and tuple(m.stride) == (1, 1) \
                    and tuple(m.dilation) == (1, 1)
                out.append(_ShiftAddConv(m, sign) if simple else _LogOddsConv(m, sign))
            else:
                out.append(copy.deepcopy(m))   # Conv2d, Scale: as they are (a copy: the
                # source net may go on training)
            self._relu_after.append(False)
        self.layers = nn.ModuleList(out)
        self.name = getattr(net, "name", "")
        self.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows, cols = int(x.shape[-2]), int(x.shape[-1])   # constants in an ONNX export
        y = x
        last = len(self.layers) - 1
        for i, (m, relu) in enumerate(zip(self.layers, self._relu_after)):
            if i == last and isinstance(m, _PhaseDeconv) and not relu:
                # the one log-odds channel, channels-last: (B, OH, OW, 1) -> (B, OH, OW)
                # without the transposes of the NCHW view
                y = m.channels_last(y)
                return fit_size(y.reshape(-1, int(y.shape[1]), int(y.shape[2])), rows, cols)
            y = m(y)
            if relu:
                y = torch.relu_(y)
        return fit_size(y[:, 0], rows, cols)


def fit_size(y: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """A (B, R, C) map cropped, or padded by replication, to (B, rows, cols), as
    ``GroundNet.forward`` does with its logits."""
    dr, dc = rows - y.shape[-2], cols - y.shape[-1]
    if dr < 0 or dc < 0:
        y = y[..., :rows, :cols]
    if dr > 0 or dc > 0:
        y = F.pad(y[:, None], (0, max(dc, 0), 0, max(dr, 0)), mode="replicate")[:, 0]
    return y


def inference_net(net) -> InferenceNet:
    """The CPU inference form of ``net`` (a GroundNet, eval mode); see the module docstring."""
    return InferenceNet(net).eval()
