"""``method="cnn"``: encode -> network -> back-project (the paper's pipeline).

The score of a point is the network's ground probability (softmax) of its bin; points without
a bin (invalid, or ring ids the weights do not cover) score 0. ``mask = score >= threshold``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..methods import GroundSegmenter, MethodConfig
from . import MODEL_NAMES

__all__ = ["CNNConfig", "CNNSegmenter"]


@dataclass(frozen=True)
class CNNConfig(MethodConfig):
    """Configuration of :class:`CNNSegmenter`.

    Attributes
    ----------
    model : str
        One of :data:`pcground.cnn.MODEL_NAMES` (default ``"L05+deconv"``).
    weights : str or None
        Weights file; None takes the weights shipped for ``model``.
    device : {"auto", "cpu", "cuda"}
        ``auto`` uses CUDA when available.
    threshold : float or None
        Ground-probability threshold; None takes the one stored with the weights (0.5).
    sensor : str or None
        Sensor profile; None takes the one the weights were trained for. A different sensor
        is refused.
    threads : int or None
        CPU threads of the backend (None: its default).
    backend : {"torch", "onnxruntime"}
        Inference engine on the CPU: torch (``inference_mode``), or the network exported to
        ONNX in memory and run by onnxruntime (``pip install pcground[onnx]``).
    precision : {"auto", "fp32", "bf16"}
        Arithmetic of the torch backend. ``bf16`` runs the convolutions in bfloat16 (torch
        autocast, channels-last; fast where the CPU has AMX or AVX512-BF16, e.g. Sapphire
        Rapids, or on a GPU). Measured on a real KITTI frame with the shipped L05+deconv:
        ground probabilities within 0.024 of fp32, masks equal on 99.9 % of the points.
        ``auto`` picks bf16 where the hardware has it and fp32 elsewhere.
    """

    model: str = "L05+deconv"
    weights: str | None = None
    device: str = "auto"
    threshold: float | None = None
    sensor: str | None = None
    threads: int | None = None
    backend: str = "torch"
    precision: str = "auto"

    def __post_init__(self) -> None:
        self._check("precision", self.precision in ("auto", "fp32", "bf16"),
                    "must be 'auto', 'fp32' or 'bf16'")
        self._check("backend", self.backend in ("torch", "onnxruntime"),
                    "must be 'torch' or 'onnxruntime'")
        self._check("model", self.model in MODEL_NAMES, f"must be one of {MODEL_NAMES}")
        self._check("device", self.device in ("auto", "cpu", "cuda"),
                    "must be 'auto', 'cpu' or 'cuda'")
        if self.threshold is not None:
            self._check("threshold", 0.0 < self.threshold < 1.0, "must be in (0, 1)")
        if self.threads is not None:
            self._check("threads", isinstance(self.threads, int) and self.threads > 0,
                        "must be a positive integer")


def _resolve_precision(precision: str, device: str) -> str:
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


class CNNSegmenter(GroundSegmenter):
    """The paper's CNN ground segmentation; weights are loaded once, at construction."""

    name = "cnn"
    Config = CNNConfig
    uses_intensity = True

    def __init__(self, config=None, **params) -> None:
        super().__init__(config, **params)
        import torch

        from ..sensors import get_sensor
        from .models import build_model
        from .weights_io import load_weights, shipped_weights

        cfg: CNNConfig = self.config
        path = cfg.weights or shipped_weights(cfg.model)
        blob = load_weights(path)
        if blob["model"] != cfg.model:
            raise ValueError(f"{path} holds weights of {blob['model']!r}, not {cfg.model!r}")
        meta = blob["meta"]
        self.meta = meta
        trained_for = get_sensor(meta["sensor"])
        if cfg.sensor is not None and get_sensor(cfg.sensor).name != trained_for.name:
            raise ValueError(f"the {cfg.model} weights in {path} were trained for "
                             f"{trained_for.name}, not {get_sensor(cfg.sensor).name}")
        self.sensor = trained_for
        self.columns = int(meta["columns"])
        self.n_rings = int(meta["n_rings"])
        self.threshold = float(cfg.threshold if cfg.threshold is not None
                               else meta.get("threshold", 0.5))
        net = build_model(cfg.model, int(meta["in_channels"]))
        try:
            net.load_state_dict(blob["state_dict"])
        except RuntimeError as err:
            raise ValueError(f"{path}: weights do not fit {cfg.model}: {err}") from None
        if cfg.device == "auto":
            dev = "cuda" if torch.cuda.is_available() else "cpu"
        else:
            dev = cfg.device
            if dev == "cuda" and not torch.cuda.is_available():
                raise ValueError("device='cuda' but torch sees no CUDA device")
        if cfg.threads is not None:
            torch.set_num_threads(int(cfg.threads))
        self.device = torch.device(dev)
        self.precision = _resolve_precision(cfg.precision, dev) if cfg.backend == "torch" \
            else "fp32"
        self.net = net.to(self.device).eval()
        if self.precision == "bf16":
            self.net = self.net.to(memory_format=torch.channels_last)
        self.weights_path = str(path)
        self._ort = None
        if cfg.backend == "onnxruntime":
            if dev != "cpu":
                raise ValueError("backend='onnxruntime' runs on the CPU: use device='cpu'")
            self._ort = self._onnx_session(int(meta["in_channels"]))

    def _onnx_session(self, in_channels: int):
        import io

        import torch

        try:
            import onnxruntime as ort
        except ImportError:
            raise ValueError("backend='onnxruntime' needs onnxruntime: "
                             "pip install 'pcground[onnx]'") from None
        import warnings

        buf = io.BytesIO()
        x = torch.zeros(1, in_channels, self.n_rings, self.columns)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer notes on the output crop's size checks
            torch.onnx.export(self.net, x, buf, input_names=["x"], output_names=["logits"],
                              opset_version=17, dynamo=False,
                              dynamic_axes={"x": {0: "batch"}, "logits": {0: "batch"}})
        so = ort.SessionOptions()
        if self.config.threads:
            so.intra_op_num_threads = int(self.config.threads)
        return ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])

    def _encode(self, cloud):
        from ..encoding import encode

        if cloud.ring is not None and len(cloud):
            n_own = int(cloud.ring.max()) + 1
            if abs(n_own - self.n_rings) > 2:
                raise ValueError(
                    f"the cloud has {n_own} rings but the {self.config.model} weights were "
                    f"trained for {self.sensor.name} ({self.n_rings} rings); use a classical "
                    "method (e.g. method='polar_grid', sensor=...) or weights for this sensor")
        img = encode(cloud, self.columns, sensor=self.sensor, n_rings=self.n_rings,
                     height_norm=float(self.meta.get("height_norm", 3.0)))
        if img.rings.size and int(img.rings.max()) >= self.n_rings:
            raise ValueError(f"cloud has ring ids up to {int(img.rings.max())} but the weights "
                             f"take {self.n_rings} rings ({self.sensor.name})")
        return img

    def _infer(self, batch: np.ndarray) -> np.ndarray:
        if self._ort is not None:
            logits = self._ort.run(None, {"x": np.ascontiguousarray(batch, np.float32)})[0]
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

    def _segment(self, cloud, timings):
        from ..encoding import backproject

        t0 = time.perf_counter()
        img = self._encode(cloud)
        t1 = time.perf_counter()
        prob = self._infer(img.data[None])[0]
        t2 = time.perf_counter()
        score = backproject(prob, img, fill=0.0)
        timings.update(encode=(t1 - t0) * 1e3, infer=(t2 - t1) * 1e3,
                       backproject=(time.perf_counter() - t2) * 1e3)
        return score, score >= self.threshold

    def segment_batch(self, clouds) -> list:
        """Segment several frames in one network pass (the paper's batch of 4)."""
        from ..cloud import as_cloud
        from ..encoding import backproject
        from ..methods import GroundResult

        t0 = time.perf_counter()
        cs = [as_cloud(c) for c in clouds]
        subs = [c if c.all_valid else c.subset(c.valid) for c in cs]
        imgs = [self._encode(c) for c in subs]
        if not imgs:
            return []
        probs = self._infer(np.stack([im.data for im in imgs]))
        total = (time.perf_counter() - t0) * 1e3
        out = []
        for c, im, p in zip(cs, imgs, probs):
            s = np.zeros(len(c), np.float32)
            s[c.valid] = backproject(p, im, fill=0.0)
            out.append(GroundResult(s >= self.threshold, s, np.array(c.valid), self.name,
                                    self.params, {"total": total / len(cs)}))
        return out
