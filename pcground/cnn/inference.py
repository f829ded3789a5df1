"""The one CNN inference path: encode -> network -> back-project.

:class:`Engine` runs a network on a batch of range images (torch in fp32 or bf16 on any
device, or onnxruntime on the CPU) and returns per-bin ground probabilities;
:func:`encode_frame` encodes a cloud the way the weights expect; :func:`ground_scores` does
the whole pipeline for a list of clouds in one network pass. The ``cnn`` segmenter, its batch
segmentation and training-time evaluation all use these; :func:`export_onnx` is the one ONNX
export (input ``range_image``, output ``logits``, dynamic batch axis).
"""

from __future__ import annotations

import io as _io
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..encoding import RangeImage, backproject, encode
from ..sensors import SensorProfile

__all__ = ["Engine", "encode_frame", "ground_scores", "export_onnx", "resolve_precision",
           "ONNX_INPUT", "ONNX_OUTPUT"]

ONNX_INPUT, ONNX_OUTPUT = "range_image", "logits"


def resolve_precision(precision: str, device: str) -> str:
    """``auto`` -> bf16 on CPUs with AMX / AVX512-BF16 and on bf16-capable GPUs, else fp32."""
    import torch

    if precision != "auto":
        return precision
    if device == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    cpu = getattr(torch, "cpu", None)
    fast = False
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(cpu, probe, None)
        try:
            fast = fast or bool(fn and fn())
        except RuntimeError:  # pragma: no cover - probe unavailable on this build
            pass
    return "bf16" if fast else "fp32"


def export_onnx(net, f: str | os.PathLike | _io.BytesIO, *, in_channels: int, n_rings: int,
                columns: int, batch: int = 1) -> None:
    """Export ``net`` to ONNX (opset 17) into a path or a binary buffer.

    The input is ``range_image`` (B, in_channels, n_rings, columns) float32, the output
    ``logits`` (B, 2, n_rings, columns); the batch axis is dynamic.
    """
    import torch

    x = torch.zeros(int(batch), int(in_channels), int(n_rings), int(columns))
    target = f if isinstance(f, _io.BytesIO) else str(Path(f))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer notes
        torch.onnx.export(net, x, target, input_names=[ONNX_INPUT], output_names=[ONNX_OUTPUT],
                          opset_version=17, dynamo=False,
                          dynamic_axes={ONNX_INPUT: {0: "batch"}, ONNX_OUTPUT: {0: "batch"}})


class Engine:
    """A network ready for inference.

    Parameters
    ----------
    net : torch.nn.Module
        The network (any of :func:`pcground.cnn.models.build_model`); put in eval mode.
    device : str or torch.device
        Where the torch backend runs.
    precision : {"fp32", "bf16"}
        Arithmetic of the torch backend (bf16: autocast, channels-last).
    backend : {"torch", "onnxruntime"}
    threads : int, optional
        onnxruntime intra-op threads (torch's are process-wide: ``torch.set_num_threads``).
    shape : (in_channels, n_rings, columns)
        Input shape, for the ONNX export.

    Calling the engine with a float32 (B, C, R, W) batch returns float32 (B, R, W) ground
    probabilities (softmax of the two logits).
    """

    def __init__(self, net, *, device="cpu", precision: str = "fp32", backend: str = "torch",
                 threads: int | None = None, shape: tuple[int, int, int] | None = None) -> None:
        import torch

        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        if backend not in ("torch", "onnxruntime"):
            raise ValueError(f"backend must be 'torch' or 'onnxruntime', got {backend!r}")
        self.device = torch.device(device)
        self.precision = precision if backend == "torch" else "fp32"
        self.backend = backend
        self.net = net.to(self.device).eval()
        if self.precision == "bf16":
            self.net = self.net.to(memory_format=torch.channels_last)
        self._ort = None
        if backend == "onnxruntime":
            if self.device.type != "cpu":
                raise ValueError("backend='onnxruntime' runs on the CPU: use device='cpu'")
            if shape is None:
                raise ValueError("the onnxruntime backend needs the input shape")
            self._ort = self._onnx_session(shape, threads)

    def _onnx_session(self, shape, threads):
        try:
            import onnxruntime as ort
        except ImportError:
            raise ValueError("backend='onnxruntime' needs onnxruntime: "
                             "pip install 'pcground[onnx]'") from None
        buf = _io.BytesIO()
        c, r, w = shape
        export_onnx(self.net, buf, in_channels=c, n_rings=r, columns=w)
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = int(threads)
        return ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        if self._ort is not None:
            logits = self._ort.run(None, {ONNX_INPUT: batch})[0]
            # two-class softmax: p(ground) = 1 / (1 + exp(l1 - l0))
            d = np.clip(logits[:, 1] - logits[:, 0], -60.0, 60.0)
            return (1.0 / (1.0 + np.exp(d))).astype(np.float32)
        import torch

        with torch.inference_mode():
            x = torch.from_numpy(batch).to(self.device)
            if self.precision == "bf16":
                x = x.contiguous(memory_format=torch.channels_last)
                with torch.autocast(self.device.type, dtype=torch.bfloat16):
                    logits = self.net(x)
            else:
                logits = self.net(x)
            prob = torch.softmax(logits.float(), dim=1)[:, 0]
            return prob.cpu().numpy()


def encode_frame(cloud, *, columns: int, n_rings: int, sensor: str | SensorProfile,
                 height_norm: float = 3.0, what: str = "the weights") -> RangeImage:
    """Encode a cloud for a network taking ``n_rings`` x ``columns`` images.

    Raises
    ------
    ValueError
        The cloud's own ring field counts a different number of rings (more than two off), or
        its ring ids reach beyond ``n_rings``.
    """
    from ..sensors import get_sensor

    prof = get_sensor(sensor)
    if cloud.ring is not None and len(cloud):
        n_own = int(cloud.ring.max()) + 1
        if abs(n_own - n_rings) > 2:
            raise ValueError(
                f"the cloud has {n_own} rings but {what} were trained for {prof.name} "
                f"({n_rings} rings); use a classical method (e.g. method='polar_grid', "
                "sensor=...) or weights for this sensor")
    img = encode(cloud, columns, sensor=prof, n_rings=n_rings, height_norm=height_norm)
    if img.rings.size and int(img.rings.max()) >= n_rings:
        raise ValueError(f"cloud has ring ids up to {int(img.rings.max())} but {what} take "
                         f"{n_rings} rings ({prof.name})")
    return img


def ground_scores(engine, clouds: Sequence, *, columns: int, n_rings: int,
                  sensor: str | SensorProfile, height_norm: float = 3.0,
                  what: str = "the weights", timings: dict | None = None) -> list[np.ndarray]:
    """Per-point ground probability of each cloud (valid points only): encode each, run the
    network once on the batch, back-project (points without a bin score 0).

    Parameters
    ----------
    engine : callable
        (B, C, R, W) float32 -> (B, R, W) probabilities, e.g. an :class:`Engine`.
    clouds : sequence of Cloud
        All points valid (callers pass ``cloud.subset(cloud.valid)``).
    timings : dict, optional
        Receives ``encode`` / ``infer`` / ``backproject`` milliseconds.
    """
    import time

    if not len(clouds):
        return []
    t0 = time.perf_counter()
    imgs = [encode_frame(c, columns=columns, n_rings=n_rings, sensor=sensor,
                         height_norm=height_norm, what=what) for c in clouds]
    t1 = time.perf_counter()
    probs = engine(np.stack([im.data for im in imgs]))
    t2 = time.perf_counter()
    out = [backproject(p, im, fill=0.0) for p, im in zip(probs, imgs)]
    if timings is not None:
        timings.update(encode=(t1 - t0) * 1e3, infer=(t2 - t1) * 1e3,
                       backproject=(time.perf_counter() - t2) * 1e3)
    return out
