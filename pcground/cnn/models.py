"""The four topologies of the paper, from the authors' published Caffe configurations.

All fully convolutional: ReLU after every layer but the last, 2 output channels (ground /
not ground logits; softmax gives the probabilities), Xavier (Glorot uniform) weights and zero
biases. For a 3 x 64 x 360 input every net outputs 2 x 64 x 360. Caffe's deconvolution output
size ``(in - 1) * stride + kernel - 2 * pad`` is what ``torch.nn.ConvTranspose2d`` computes.

=======================  ===========================================================================
net                      layers (kernel / out channels / stride / pad [/ groups])
=======================  ===========================================================================
L05+deconv               conv 11/24/1/5 - conv 5/48/2/2/g2 - conv 3/48/1/1/g2 - deconv 5/24/2/2 -
                         conv 3/64/1/1 - conv 4/2/1/2
L04-conv-dec             input x 0.2 - conv 7/8/1/3 - conv 5/16/1/2 - conv 3/32/1/1 - conv 3/2/1/1
L03+deconv-inc           conv 3/8/2/1 - conv 5/16/2/2 - conv 7/32/1/3 - deconv 10/2/4/3
L03+deconv-inc-multich   as L03+deconv-inc with 80 / 160 / 320 channels
=======================  ===========================================================================

Other sizes: the nets are fully convolutional, so any rows x columns work; the strided nets
need both divisible by 4 (L05+deconv: by 2) to return the input size exactly, and
:class:`GroundNet` crops or pads the output to the input's size in every case. The 4 x 4 last
conv of L05+deconv with pad 2 yields one extra row and column, cropped as Caffe's crop layer
would.
"""

from __future__ import annotations

import torch
from torch import nn

from . import MODEL_NAMES

__all__ = ["build_model", "GroundNet", "MODEL_NAMES", "count_parameters"]


class Scale(nn.Module):
    """Multiply the input by a constant (L04-conv-dec's ``input x 0.2``)."""

    def __init__(self, factor: float) -> None:
        super().__init__()
        self.factor = float(factor)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.factor

    def extra_repr(self) -> str:
        return f"factor={self.factor}"


def _conv(cin, cout, k, s, p, g=1):
    return nn.Conv2d(cin, cout, k, stride=s, padding=p, groups=g)


def _layers(name: str, cin: int) -> list[nn.Module]:
    relu = nn.ReLU
    if name == "L05+deconv":
        return [_conv(cin, 24, 11, 1, 5), relu(), _conv(24, 48, 5, 2, 2, 2), relu(),
                _conv(48, 48, 3, 1, 1, 2), relu(), nn.ConvTranspose2d(48, 24, 5, 2, 2), relu(),
                _conv(24, 64, 3, 1, 1), relu(), _conv(64, 2, 4, 1, 2)]
    if name == "L04-conv-dec":
        return [Scale(0.2), _conv(cin, 8, 7, 1, 3), relu(), _conv(8, 16, 5, 1, 2), relu(),
                _conv(16, 32, 3, 1, 1), relu(), _conv(32, 2, 3, 1, 1)]
    if name in ("L03+deconv-inc", "L03+deconv-inc-multich"):
        c1, c2, c3 = (8, 16, 32) if name == "L03+deconv-inc" else (80, 160, 320)
        return [_conv(cin, c1, 3, 2, 1), relu(), _conv(c1, c2, 5, 2, 2), relu(),
                _conv(c2, c3, 7, 1, 3), relu(), nn.ConvTranspose2d(c3, 2, 10, 4, 3)]
    raise ValueError(f"unknown model {name!r}; valid: {', '.join(MODEL_NAMES)}")


class GroundNet(nn.Module):
    """One of the paper's nets; ``forward`` returns (B, 2, R, C) logits for (B, K, R, C).

    Channel 0 of the output is "ground" (softmax[:, 0] is the ground probability).
    """

    def __init__(self, name: str, in_channels: int = 3) -> None:
        super().__init__()
        self.name = name
        self.in_channels = int(in_channels)
        self.body = nn.Sequential(*_layers(name, self.in_channels))
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows, cols = x.shape[-2:]
        y = self.body(x)
        dr, dc = rows - y.shape[-2], cols - y.shape[-1]
        if dr < 0 or dc < 0:
            y = y[..., :rows, :cols]
        if dr > 0 or dc > 0:
            y = nn.functional.pad(y, (0, max(dc, 0), 0, max(dr, 0)), mode="replicate")
        return y


def build_model(name: str, in_channels: int = 3) -> GroundNet:
    """Build a net by its paper name (:data:`MODEL_NAMES`)."""
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}; valid: {', '.join(MODEL_NAMES)}")
    return GroundNet(name, in_channels)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
