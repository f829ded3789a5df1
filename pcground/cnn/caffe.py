"""The authors' Caffe networks (``.caffemodel``) as :class:`~pcground.cnn.models.GroundNet`.

The paper's authors published their trained networks as Caffe ``NetParameter`` protobuf files
(not redistributable: their repository states no licence, so this project uses them as a
reference only and never ships or trains from them). This module reads them with a small
protobuf wire-format reader written here (no generated code, no protobuf dependency), checks
every layer against :func:`~pcground.cnn.models.build_model`'s topology (kernel, stride, pad,
groups, output channels, weight shapes), and folds the authors' input and output conventions
(DESIGN.md §11) into the first and last layers, so that the converted net runs on this
library's range images unchanged:

* their channels are ``[log10(d), -z / 3, intensity]``, ours ``[z / H, ln(d), intensity]``
  with H = 3 m: the first layer's weights for their channel 0 apply to ours 1 scaled by
  1 / ln(10), and those for their channel 1 to ours 0 with the sign flipped (exact: a
  convolution is linear in its input and zero padding maps to zero);
* their output channel 1 is ground, ours 0: the last layer's two outputs are swapped;
* their empty bins are filled per column across rings only (leading and trailing gaps stay 0),
  ours along the ring first: the converted weights record ``fill = "column"`` and the ``cnn``
  segmenter fills that way for them.

``make_segmenter("cnn", model="L05+deconv", weights=".../L05-deconv_run03-fake-pretrained
.caffemodel")`` runs the authors' network; :func:`load_caffemodel` returns the weights blob
(same layout as :func:`pcground.cnn.weights_io.load_weights`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import MODEL_NAMES

__all__ = ["CaffeLayer", "read_caffemodel", "load_caffemodel", "CAFFE_NAMES",
           "ProtobufError"]

#: The authors' file-name stems of each topology.
CAFFE_NAMES = {"L05-deconv": "L05+deconv", "L04-conv-inc": "L04-conv-dec",
               "L03-deconv-inc": "L03+deconv-inc"}


class ProtobufError(ValueError):
    """The bytes are not a well-formed protobuf message."""


# --------------------------------------------------------------------------------------------
# protobuf wire format (https://protobuf.dev/programming-guides/encoding/)


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ProtobufError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ProtobufError("varint longer than 10 bytes")


def _fields(buf: bytes):
    """Yield (field number, wire type, value) of a message; value is an int for varint /
    fixed fields and a bytes slice for length-delimited ones."""
    pos, n = 0, len(buf)
    while pos < n:
        key, pos = _varint(buf, pos)
        num, wt = key >> 3, key & 7
        if num == 0:
            raise ProtobufError("field number 0")
        if wt == 0:
            val, pos = _varint(buf, pos)
        elif wt == 1:
            if pos + 8 > n:
                raise ProtobufError("truncated 64-bit field")
            val = buf[pos:pos + 8]
            pos += 8
        elif wt == 2:
            ln, pos = _varint(buf, pos)
            if pos + ln > n:
                raise ProtobufError(f"field {num}: length {ln} runs past the end")
            val = buf[pos:pos + ln]
            pos += ln
        elif wt == 5:
            if pos + 4 > n:
                raise ProtobufError("truncated 32-bit field")
            val = buf[pos:pos + 4]
            pos += 4
        else:
            raise ProtobufError(f"field {num}: unsupported wire type {wt}")
        yield num, wt, val


def _ints(wt: int, val) -> list[int]:
    """A repeated integer field: one varint, or a packed run of them."""
    if wt == 0:
        return [val]
    if wt != 2:
        raise ProtobufError(f"integer field with wire type {wt}")
    out, pos = [], 0
    while pos < len(val):
        v, pos = _varint(val, pos)
        out.append(v)
    return out


def _floats(wt: int, val) -> np.ndarray:
    """A repeated float field: one fixed32, or a packed run of them (little endian)."""
    if wt == 5:
        return np.frombuffer(val, "<f4").copy()
    if wt != 2 or len(val) % 4:
        raise ProtobufError("malformed float array")
    return np.frombuffer(val, "<f4").copy()


def _doubles(wt: int, val) -> np.ndarray:
    if wt == 1:
        return np.frombuffer(val, "<f8").astype(np.float32)
    if wt != 2 or len(val) % 8:
        raise ProtobufError("malformed double array")
    return np.frombuffer(val, "<f8").astype(np.float32)


# --------------------------------------------------------------------------------------------
# caffe.proto messages used here (field numbers from Caffe's public schema)


@dataclass
class CaffeLayer:
    """One layer of a ``NetParameter``: name, type, (de)convolution settings, blobs."""

    name: str
    type: str
    blobs: list[np.ndarray] = field(default_factory=list)
    num_output: int | None = None
    kernel: tuple[int, ...] = ()
    stride: tuple[int, ...] = ()
    pad: tuple[int, ...] = ()
    group: int = 1


def _blob(buf: bytes) -> np.ndarray:
    """BlobProto: shape (7: BlobShape.dim = 1), data (5), double_data (8), legacy num /
    channels / height / width (1-4)."""
    legacy = [0, 0, 0, 0]
    shape: list[int] | None = None
    data = None
    for num, wt, val in _fields(buf):
        if num == 7 and wt == 2:
            dims: list[int] = []
            for n2, w2, v2 in _fields(val):
                if n2 == 1:
                    dims += _ints(w2, v2)
            shape = dims
        elif num == 5:
            part = _floats(wt, val)
            data = part if data is None else np.concatenate([data, part])
        elif num == 8:
            part = _doubles(wt, val)
            data = part if data is None else np.concatenate([data, part])
        elif num in (1, 2, 3, 4) and wt == 0:
            legacy[num - 1] = val
    if shape is None:
        shape = [d for d in legacy if d] or [0]
    data = np.zeros(0, np.float32) if data is None else data
    if int(np.prod(shape)) != data.size:
        raise ProtobufError(f"blob of shape {tuple(shape)} holds {data.size} values")
    return data.reshape(shape)


def _conv_param(layer: CaffeLayer, buf: bytes) -> None:
    """ConvolutionParameter: num_output 1, pad 3, kernel_size 4, group 5, stride 6,
    kernel_h/w 11/12, stride_h/w 13/14, pad_h/w 9/10."""
    kernel, stride, pad, hw = [], [], [], {}
    for num, wt, val in _fields(buf):
        if num == 1:
            layer.num_output = int(val)
        elif num == 3:
            pad += _ints(wt, val)
        elif num == 4:
            kernel += _ints(wt, val)
        elif num == 5:
            layer.group = int(val)
        elif num == 6:
            stride += _ints(wt, val)
        elif num in (9, 10, 11, 12, 13, 14) and wt == 0:
            hw[num] = int(val)
    if 11 in hw:
        kernel = [hw[11], hw.get(12, hw[11])]
    if 13 in hw:
        stride = [hw[13], hw.get(14, hw[13])]
    if 9 in hw:
        pad = [hw[9], hw.get(10, hw[9])]
    layer.kernel, layer.stride, layer.pad = tuple(kernel), tuple(stride or [1]), \
        tuple(pad or [0])


_V1_TYPES = {4: "Convolution", 39: "Deconvolution", 18: "ReLU", 26: "Power"}


def read_caffemodel(data: bytes, source: str = "the caffemodel") -> list[CaffeLayer]:
    """Parse a Caffe ``NetParameter`` (binary protobuf) into its layers, in file order.

    Reads the current ``layer`` field (100: LayerParameter) and the legacy ``layers`` field
    (2: V1LayerParameter).

    Raises
    ------
    ValueError
        Malformed protobuf or a message that is not a Caffe net; the message names ``source``.
    """
    layers: list[CaffeLayer] = []
    try:
        for num, wt, val in _fields(data):
            if wt != 2 or num not in (100, 2):
                continue
            new = num == 100
            lay = CaffeLayer(name="", type="")
            for n2, w2, v2 in _fields(val):
                if n2 == (1 if new else 4) and w2 == 2:
                    lay.name = bytes(v2).decode("utf-8", "replace")
                elif new and n2 == 2 and w2 == 2:
                    lay.type = bytes(v2).decode("utf-8", "replace")
                elif not new and n2 == 5 and w2 == 0:
                    lay.type = _V1_TYPES.get(v2, f"V1-{v2}")
                elif n2 == (7 if new else 6) and w2 == 2:
                    lay.blobs.append(_blob(v2))
                elif n2 == (106 if new else 10) and w2 == 2:
                    _conv_param(lay, v2)
            layers.append(lay)
    except ProtobufError as err:
        raise ValueError(f"{source} is not a readable Caffe model: {err}") from None
    if not layers:
        raise ValueError(f"{source} holds no Caffe layers (not a .caffemodel?)")
    return layers


def _expected(model: str) -> list[tuple[str, Any]]:
    from torch import nn

    from .models import build_model

    net = build_model(model)
    return [(name, m) for name, m in net.body.named_children()
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]


def _square(v: tuple[int, ...], n: int = 2) -> tuple[int, ...]:
    return tuple(v) * n if len(v) == 1 else tuple(v)


def load_caffemodel(path: str | os.PathLike, model: str | None = None) -> dict[str, Any]:
    """Convert the authors' ``.caffemodel`` into a pcground weights blob.

    Parameters
    ----------
    path : path
        ``<net>_<run>.caffemodel`` (``net`` one of :data:`CAFFE_NAMES`).
    model : str, optional
        The topology (:data:`pcground.cnn.MODEL_NAMES`); default from the file name.

    Returns
    -------
    dict
        ``{"format", "model", "state_dict", "meta"}`` as :func:`~pcground.cnn.weights_io.
        load_weights` returns; ``meta["fill"] == "column"`` and ``meta["source"]`` names the
        file.

    Raises
    ------
    FileNotFoundError, ValueError
        Missing file, malformed protobuf, or layers that do not match the topology (the
        message names the layer and what differs).
    """
    import torch

    from .weights_io import FORMAT

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no caffemodel at {path}")
    if model is None:
        stem = path.name.split("_")[0]
        if stem not in CAFFE_NAMES:
            raise ValueError(f"cannot tell the topology of {path.name}: pass model= (one of "
                             f"{', '.join(MODEL_NAMES[:3])})")
        model = CAFFE_NAMES[stem]
    if model not in MODEL_NAMES:
        raise ValueError(f"unknown model {model!r}; valid: {', '.join(MODEL_NAMES)}")
    layers = [ly for ly in read_caffemodel(path.read_bytes(), str(path)) if ly.blobs]
    expected = _expected(model)
    if len(layers) != len(expected):
        raise ValueError(f"{path.name} has {len(layers)} layers with weights, {model} has "
                         f"{len(expected)}")
    state: dict[str, torch.Tensor] = {}
    for (name, mod), ly in zip(expected, layers):
        deconv = isinstance(mod, torch.nn.ConvTranspose2d)
        want_type = "Deconvolution" if deconv else "Convolution"
        if ly.type != want_type:
            raise ValueError(f"{path.name}: layer {ly.name!r} is {ly.type}, {model} expects "
                             f"{want_type}")
        if ly.num_output is not None:
            checks = (("num_output", ly.num_output, mod.out_channels),
                      ("kernel", _square(ly.kernel), tuple(mod.kernel_size)),
                      ("stride", _square(ly.stride), tuple(mod.stride)),
                      ("pad", _square(ly.pad), tuple(mod.padding)),
                      ("group", ly.group, mod.groups))
            for what, got, want in checks:
                if got != want:
                    raise ValueError(f"{path.name}: layer {ly.name!r} {what} {got}, {model} "
                                     f"expects {want}")
        w = ly.blobs[0]
        if tuple(w.shape) != tuple(mod.weight.shape):
            raise ValueError(f"{path.name}: layer {ly.name!r} weights {tuple(w.shape)}, "
                             f"{model} expects {tuple(mod.weight.shape)}")
        b = ly.blobs[1].reshape(-1) if len(ly.blobs) > 1 else np.zeros(mod.weight.shape[
            1 if deconv else 0] * (mod.groups if deconv else 1), np.float32)
        if b.shape != tuple(mod.bias.shape):
            raise ValueError(f"{path.name}: layer {ly.name!r} bias {b.shape}, {model} expects "
                             f"{tuple(mod.bias.shape)}")
        state[f"body.{name}.weight"] = torch.from_numpy(np.array(w, np.float32))
        state[f"body.{name}.bias"] = torch.from_numpy(np.array(b, np.float32))
    first, last = expected[0][0], expected[-1][0]
    # their input [log10 d, -z/3, i] from ours [z/3, ln d, i]: fold into the first layer
    w0 = state[f"body.{first}.weight"].clone()
    ours = w0.clone()
    ours[:, 0] = -w0[:, 1]
    ours[:, 1] = w0[:, 0] / math.log(10.0)
    state[f"body.{first}.weight"] = ours
    # their ground channel is 1, ours 0
    lw, lb = state[f"body.{last}.weight"], state[f"body.{last}.bias"]
    if isinstance(expected[-1][1], torch.nn.ConvTranspose2d):
        state[f"body.{last}.weight"] = lw[:, [1, 0]].contiguous()
    else:
        state[f"body.{last}.weight"] = lw[[1, 0]].contiguous()
    state[f"body.{last}.bias"] = lb[[1, 0]].contiguous()
    meta = {"in_channels": 3, "n_rings": 64, "columns": 360, "sensor": "HDL-64E",
            "height_norm": 3.0, "threshold": 0.5, "fill": "column",
            "source": f"caffe:{path.name}",
            "training": {"model": model, "note": "the authors' network (Velas et al.), "
                         "converted from their caffemodel; reference only"}}
    return {"format": FORMAT, "model": model, "state_dict": state, "meta": meta}
