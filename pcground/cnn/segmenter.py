"""``method="cnn"``: encode -> network -> back-project (the paper's pipeline, run by
:mod:`pcground.cnn.inference`).

The score of a point is the network's ground probability (softmax) of its bin; points without
a bin (invalid, or ring ids the weights do not cover) score 0. ``mask = score >= threshold``.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..methods import SCORES_IN_RANGE, GroundSegmenter, MethodConfig
from . import MODEL_NAMES
from .inference import (
    Engine,
    choose_precision,
    encode_frame,
    ground_bins,
    ground_scores,
    refine_bins,
    resolve_precision,
)

__all__ = ["CNNConfig", "CNNSegmenter", "network_cloud", "calibrate_weights", "resolve_backend",
           "INT8_FIRST", "HEIGHT_ENVELOPE", "TILT_ENVELOPE"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CNNConfig(MethodConfig):
    """Configuration of :class:`CNNSegmenter`.

    Attributes
    ----------
    model : str
        One of :data:`pcground.cnn.MODEL_NAMES` (default ``"L04-conv-dec"``: the
        cross-validation recipe's choice, docs/cnn.md).
    weights : str or None
        Weights file; None takes the weights shipped for ``model``. A ``.pt`` file of
        ``pcground train``; an ``.onnx`` file of ``pcground export-onnx`` (with
        ``backend="onnxruntime"``, run without torch); or one of the authors' ``.caffemodel``
        files (converted on load, :mod:`pcground.cnn.caffe`; reference only).
    device : {"auto", "cpu", "cuda"}
        ``auto`` uses CUDA when available.
    threshold : float or None
        Ground-probability threshold; None takes the one stored with the weights (0.5).
    sensor : str or None
        Sensor profile, or ``"auto"`` / None (default): detected from the scan
        (:func:`pcground.autodetect.detect_setup`). A cloud the weights do not cover -- another
        beam count than the weights' rows, another 64-beam fan than theirs, or no ring
        structure at all -- goes to ``fallback``.
    sensor_height, roll_deg, pitch_deg : float or None
        The mounting (metres, degrees); None (default) fits it to the near ground. When it lies
        outside what training covered (height within 0.15 m of the weights' sensor's mount
        height, tilt within 2 deg), the points are levelled and shifted to the training mount
        height before encoding.
    fallback : str or None
        Method for the clouds the weights do not cover (default ``"polar_grid"``, the
        strongest classical baseline in CV), run with the detected sensor and mounting; the
        result's ``params["fallback_used"]`` names it and why, and the first such frame logs a
        warning. None raises a ``ValueError`` instead.
    anybeam : str or None
        Weights for the sensors the main weights do not cover, trained on every beam count
        (16 to 128 rings, without intensity; ``benchmarks/train_anybeam.py``): ``"shipped"``
        (the ones shipped for ``model``, else the shipped ``L05+deconv-anybeam.pt``, which
        then runs as L05+deconv), a ``.pt`` path, or None
        (default: straight to ``fallback``). Opt-in because on the one labelled real frame of
        another sensor (RELLIS-3D OS1-64) they score F1 0.938 against ``polar_grid``'s 0.950,
        although they beat it on simulated scans of every profile (docs/sensors.md). The
        result's ``params["weights_used"]`` says when they ran.
    threads : int or None
        CPU threads per inference. None (default): with torch, before every call, the cores
        free at that moment (:class:`pcground.runtime.ThreadPolicy`; all usable cores on an
        idle machine, fewer beside busy processes, so threads never share a core: torch's
        OpenMP threads collapse when they do); with onnxruntime every usable core, whose
        work-stealing pool runs faster with them beside busy processes too
        (:class:`pcground.cnn.inference.OnnxEngine`). An int fixes the count; torch's count is
        process-wide (``torch.set_num_threads``).
    backend : {"auto", "torch", "onnxruntime"}
        Inference engine. ``onnxruntime`` runs the weights' ONNX form on the CPU (the shipped
        ``.onnx`` file, an ``.onnx`` weights file, or ``.pt`` weights exported in memory) in
        fp32; with an ONNX file torch is never imported. ``torch`` runs them with torch
        (``inference_mode``; CPU or CUDA; fp32, bf16 or int8). ``auto`` (default): onnxruntime
        where it is installed and the weights come as an ONNX file (the shipped weights, an
        ``.onnx`` path) and nothing asks for torch (``device="cuda"``, or ``"auto"`` on a
        machine with an NVIDIA driver; ``precision="int8"`` or ``"bf16"``; a model of
        :data:`INT8_FIRST` where ``precision="auto"`` runs int8), else torch. The reason is
        the first call: ``import torch`` alone takes 1.1-1.9 s, onnxruntime 0.1 s, and per
        frame the small nets run as fast in either (docs/speed.md).
        :attr:`CNNSegmenter.backend` is the one in force.
    precision : {"auto", "fp32", "bf16", "int8"}
        Arithmetic of the torch backend (onnxruntime runs fp32; ``auto`` with it is fp32).
        ``int8`` (CPU) runs the calibrated static quantisation of :mod:`pcground.cnn.quant`
        (the first and last layers in fp32, the others in int8 with oneDNN); it needs the
        calibration file beside the weights
        (``<stem>.int8.json``, ``pcground calibrate-int8``; shipped for the shipped weights).
        Its cross-validated F1 equals fp32's to 1e-4 (docs/cnn.md). ``bf16`` runs the
        convolutions in bfloat16 (torch autocast, channels-last; fast where the CPU has AMX or
        AVX512-BF16, e.g. Sapphire Rapids, or on a GPU); measured on a real KITTI frame with
        the shipped L05+deconv: ground probabilities within 0.024 of fp32, masks equal on
        99.9 % of the points. ``auto`` picks int8 on a CPU with AVX2 or more where the weights
        have a calibration, else bf16 where the hardware has it, else fp32.
    refine_height : float or None
        Per-point refinement after back-projection, metres: a point more than this above the
        ground plane fitted locally to the network's ground points is not ground, whatever its
        bin says (:func:`pcground.cnn.inference.refine_scores`). None takes the value stored
        with the weights (``meta["refine_height"]``; off when absent), 0 switches it off.
    steep_deg : float or None
        Vertical-surface veto, degrees: a range-image bin whose nearest measured bins above and
        below in its column both differ from it in height by more than ``steep_step`` at a
        slope steeper than this (the foot of a wall, a fence, a vehicle's side) scores 0 before
        the refinement (:func:`pcground.cnn.inference.steep_bins`). None takes the value stored
        with the weights (``meta["steep_deg"]``; off when absent), 0 switches it off.
    steep_step : float or None
        The veto's smallest height difference, metres; None takes the weights'
        (``meta["steep_step"]``), else 0.04.
    far_gain : float or None
        Far-range calibration, log-odds per 10 m: the ground log-odds of a bin rise by this
        much per 10 m of its range beyond 20 m, before the veto, the refinement and the
        threshold (:func:`pcground.cnn.inference.far_boost`; the networks are under-confident
        far out). None takes the value stored with the weights (``meta["far_gain"]``; off when
        absent), 0 switches it off.
    ensemble : sequence of str or None
        More networks whose ground probabilities are averaged with this one's before the
        refinement and the threshold: ``"MODEL"`` (its shipped weights) or ``"MODEL=PATH"``.
        They run on the same range image, with the same backend, device and precision, and
        must take the same sensor, rings, columns and fill. None takes the weights' value
        (``meta["ensemble"]``; the shipped weights run alone), ``()`` runs this network
        alone, e.g. ``("L03+deconv-inc",)`` averages the default with the shipped L03.
    """

    model: str = "L04-conv-dec"
    weights: str | None = None
    device: str = "auto"
    threshold: float | None = None
    sensor: str | None = None
    threads: int | None = None
    backend: str = "auto"
    precision: str = "auto"
    refine_height: float | None = None
    steep_deg: float | None = None
    steep_step: float | None = None
    far_gain: float | None = None
    ensemble: tuple[str, ...] | None = None
    sensor_height: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
    fallback: str | None = "polar_grid"
    anybeam: str | None = None

    def __post_init__(self) -> None:
        if self.sensor is not None and str(self.sensor).lower() != "auto":
            from ..sensors import get_sensor

            get_sensor(self.sensor)
        if self.sensor_height is not None:
            self._check_positive("sensor_height")
        for name in ("roll_deg", "pitch_deg"):
            if getattr(self, name) is not None:
                self._check_finite(name)
                self._check(name, abs(getattr(self, name)) < 45, "must be within +-45 degrees")
        if self.fallback is not None:
            from ..registry import list_methods

            self._check("fallback", self.fallback in list_methods() and self.fallback != "cnn",
                        "must be None or a registered method other than 'cnn'")
        if self.ensemble is not None:
            if isinstance(self.ensemble, str) or not all(isinstance(e, str)
                                                         for e in self.ensemble):
                raise ValueError("CNNConfig.ensemble must be None or a sequence of 'MODEL' / "
                                 f"'MODEL=PATH' strings, got {self.ensemble!r}")
            object.__setattr__(self, "ensemble", tuple(self.ensemble))
        self._check("precision", self.precision in ("auto", "fp32", "bf16", "int8"),
                    "must be 'auto', 'fp32', 'bf16' or 'int8'")
        self._check("backend", self.backend in ("auto", "torch", "onnxruntime"),
                    "must be 'auto', 'torch' or 'onnxruntime'")
        if self.precision == "int8":
            self._check("precision", self.backend != "onnxruntime" and self.device != "cuda",
                        "'int8' runs with backend='torch' on the CPU")
        self._check("backend", not (self.backend == "onnxruntime" and self.device == "cuda"),
                    "'onnxruntime' runs on the CPU: use device='cpu' or backend='torch'")
        self._check("model", self.model in MODEL_NAMES, f"must be one of {MODEL_NAMES}")
        self._check("device", self.device in ("auto", "cpu", "cuda"),
                    "must be 'auto', 'cpu' or 'cuda'")
        if self.threshold is not None:
            self._check("threshold", 0.0 < self.threshold < 1.0, "must be in (0, 1)")
        for name, hi, what in (
                ("refine_height", 10.0, "0 (off) or a height in (0, 10) metres"),
                ("steep_deg", 90.0, "0 (off) or an angle in (0, 90) degrees"),
                ("steep_step", 10.0, "a height in [0, 10) metres"),
                ("far_gain", 10.0, "0 (off) or log-odds per 10 m in (0, 10)")):
            v = getattr(self, name)
            if v is not None:
                self._check(name, isinstance(v, (int, float)) and not isinstance(v, bool)
                            and 0.0 <= float(v) < hi, f"must be None (the weights' value) or "
                            f"{what}")
        if self.threads is not None:
            self._check("threads", isinstance(self.threads, int) and self.threads > 0,
                        "must be a positive integer")


#: Mounting the training augmentation covered: height offset (m) and tilt (deg).
HEIGHT_ENVELOPE = 0.15
TILT_ENVELOPE = 2.0


def network_cloud(cloud, setup, train_height: float, ignore_intensity: bool = False):
    """The cloud as a network trained at ``train_height`` sees it: rings from ``setup``
    (top-down), the optical centre at the origin, and -- when the mounting lies outside what
    training covered (:data:`HEIGHT_ENVELOPE`, :data:`TILT_ENVELOPE`) -- levelled and shifted so
    that the ground lies ``train_height`` below the sensor. ``ignore_intensity`` zeroes the
    intensity (weights trained without it: ``meta["ignore_intensity"]``)."""
    from ..cloud import Cloud

    xyz = cloud.xyz
    outside = (abs(setup.height - train_height) > HEIGHT_ENVELOPE
               or max(abs(setup.roll_deg), abs(setup.pitch_deg)) > TILT_ENVELOPE)
    if outside:
        xyz = setup.levelled_xyz(xyz, ground_below=train_height)
    elif setup.origin_z or setup.origin_xy != (0.0, 0.0):
        xyz = setup.sensor_xyz(xyz)
    attrs = {**cloud.attrs, "ring": setup.rings}
    if ignore_intensity:
        attrs["intensity"] = np.zeros(len(cloud), np.float32)
    meta = {k: v for k, v in cloud.meta.items() if k != "_setup"}
    meta["ring_numbering"] = "top_down"
    return Cloud(xyz, attrs, cloud.valid, meta)


def _cuda_possible() -> bool:
    """Whether torch might see a CUDA device, answered without importing torch: torch's own
    answer where it is imported already, else whether an NVIDIA driver is installed."""
    import sys

    torch = sys.modules.get("torch")
    if torch is not None:
        return bool(torch.cuda.is_available())
    if sys.platform.startswith("linux"):
        return os.path.exists("/proc/driver/nvidia/version") or os.path.exists("/dev/nvidiactl")
    if sys.platform == "win32":
        import ctypes.util

        return ctypes.util.find_library("nvcuda") is not None
    return False


def _onnxruntime_installed() -> bool:
    """Whether onnxruntime imports (a broken install, e.g. a missing system library, counts as
    not installed: ``backend="auto"`` then runs torch)."""
    try:
        import onnxruntime  # noqa: F401
    except Exception as err:  # noqa: BLE001 - any failure to import means: not usable here
        log.debug("onnxruntime does not import: %s: %s", type(err).__name__, err)
        return False
    return True


#: Topologies whose calibrated int8 torch engine runs a frame clearly faster than
#: onnxruntime's fp32 (``backend="auto"`` takes torch for them where ``precision="auto"``
#: would run int8): L05+deconv's network is large enough for int8 to pay, 17.2 against 22.2 ms
#: per KITTI frame (0.87x against 1.12x Patchwork++, alternating, 2-core AVX2 EPYC,
#: docs/speed.md); for L04-conv-dec and L03+deconv-inc the two were within 2-4 %.
INT8_FIRST = ("L05+deconv",)


def _onnx_file(cfg: CNNConfig) -> Path | None:
    """The ONNX file ``cfg``'s weights come as: an ``.onnx`` weights path, or for the shipped
    weights the ``.onnx`` shipped beside them; None where there is none."""
    from .weights_io import shipped_onnx

    if cfg.weights is not None:
        return Path(cfg.weights) if str(cfg.weights).lower().endswith(".onnx") else None
    path = shipped_onnx(cfg.model)
    return path if path.is_file() else None


def resolve_backend(cfg: CNNConfig) -> tuple[str, str]:
    """The backend ``cfg`` runs (``"torch"`` or ``"onnxruntime"``) and why, for
    ``backend="auto"`` (see :class:`CNNConfig`); a named backend is taken as it is."""
    from ..runtime import cpu_info
    from .weights_io import calibration_path, shipped_weights

    if cfg.backend != "auto":
        return cfg.backend, "given"
    if cfg.device == "cuda":
        return "torch", "device='cuda'"
    if cfg.precision in ("int8", "bf16"):
        return "torch", f"precision={cfg.precision!r}"
    if _onnx_file(cfg) is None:
        return "torch", f"no ONNX form of {cfg.weights or f'the shipped {cfg.model}'}"
    if cfg.weights is not None:
        # an .onnx file runs only under onnxruntime (OnnxEngine says what to install)
        return "onnxruntime", "an .onnx weights file"
    if cfg.device == "auto" and _cuda_possible():
        return "torch", "device='auto' on a machine with an NVIDIA driver"
    if (cfg.model in INT8_FIRST and cfg.precision == "auto" and cpu_info().fast_int8
            and calibration_path(shipped_weights(cfg.model)).is_file()):
        return "torch", f"int8 with torch runs {cfg.model} faster than onnxruntime's fp32"
    if not _onnxruntime_installed():   # last: it imports onnxruntime (about 0.1 s)
        return "torch", "onnxruntime is not installed (or does not import)"
    return "onnxruntime", "the ONNX form on the CPU (no torch import)"


#: Deprecated alias of :func:`pcground.cnn.inference.resolve_precision`.
_resolve_precision = resolve_precision


class CNNSegmenter(GroundSegmenter):
    """The paper's CNN ground segmentation; weights are loaded once, at construction."""

    name = "cnn"
    Config = CNNConfig
    uses_intensity = True
    detects_sensor = True
    needs_rings = True

    def __init__(self, config=None, **params) -> None:
        super().__init__(config, **params)
        from .weights_io import shipped_weights

        cfg: CNNConfig = self.config
        self.backend, why = resolve_backend(cfg)
        if cfg.backend == "auto":
            log.info("backend='auto' -> %s (%s)", self.backend, why)
        onnx_path = _onnx_file(cfg)
        if self.backend != "onnxruntime":
            if cfg.weights is not None and onnx_path is not None:
                raise ValueError(f"{cfg.weights} is an ONNX file: run it with "
                                 "backend='onnxruntime' (device 'cpu')")
            onnx_path = None
        if onnx_path is not None:
            self._init_onnx(onnx_path)
        else:
            self._init_torch(cfg.weights or shipped_weights(cfg.model))
        self._init_ensemble()

    @property
    def ensemble(self) -> tuple[str, ...]:
        """The extra members in force ("MODEL" or "MODEL=PATH"; empty: none)."""
        e = self.config.ensemble
        if e is None:
            e = self.meta.get("ensemble") or ()
        return tuple(str(x) for x in e)

    def _init_ensemble(self) -> None:
        from .inference import EnsembleEngine

        members = self.ensemble
        if not members:
            return
        cfg: CNNConfig = self.config
        engines = [self.engine]
        for spec in members:
            model, _, path = spec.partition("=")
            if model not in MODEL_NAMES:
                raise ValueError(f"ensemble member {spec!r}: unknown model {model!r}; valid: "
                                 f"{', '.join(MODEL_NAMES)}")
            sub = CNNSegmenter(model=model, weights=path or None, device=cfg.device,
                               backend=self.backend, precision=cfg.precision,
                               threads=cfg.threads, ensemble=(), refine_height=0)
            for key in ("n_rings", "columns", "sensor", "height_norm", "in_channels", "fill",
                        "extra_channels"):
                mine, theirs = self.meta.get(key), sub.meta.get(key)
                if key == "fill":
                    mine, theirs = mine or "ring", theirs or "ring"
                if key == "extra_channels":
                    mine, theirs = list(mine or ()), list(theirs or ())
                if mine != theirs:
                    raise ValueError(f"ensemble member {spec!r} takes {key} = {theirs!r}, "
                                     f"the {cfg.model} weights {mine!r}")
            engines.append(sub.engine)
        self.engine = EnsembleEngine(engines)

    def _adopt_meta(self, path, model: str, meta: dict) -> None:
        from ..sensors import get_sensor

        cfg: CNNConfig = self.config
        if model != cfg.model:
            raise ValueError(f"{path} holds weights of {model!r}, not {cfg.model!r}")
        self.meta = meta
        trained_for = get_sensor(meta["sensor"])
        self.sensor = trained_for
        self._warned_fallback = False
        self.columns = int(meta["columns"])
        self.n_rings = int(meta["n_rings"])
        self.threshold = float(self._setting("threshold", 0.5))
        self.weights_path = str(path)

    def _init_onnx(self, path: Path) -> None:
        """onnxruntime on an ONNX file that carries pcground metadata: torch is not imported."""
        from .inference import OnnxEngine
        from .weights_io import FORMAT, check_meta

        engine = OnnxEngine.from_file(path, threads=self.config.threads)
        info = engine.info
        if info.get("format") != FORMAT or not isinstance(info.get("meta"), dict):
            raise ValueError(f"{path} carries no pcground CNN metadata (format {FORMAT!r}); "
                             "write it with `pcground export-onnx`")
        meta = info["meta"]
        check_meta(path, meta)
        self._adopt_meta(path, str(info.get("model")), meta)
        self.engine = engine
        self.device, self.precision, self.net = "cpu", "fp32", None

    def _init_torch(self, path) -> None:
        import torch

        from .models import build_model
        from .weights_io import load_weights

        cfg: CNNConfig = self.config
        if str(path).lower().endswith(".caffemodel"):
            from .caffe import load_caffemodel

            blob = load_caffemodel(path, cfg.model)
        else:
            blob = load_weights(path)
        self._adopt_meta(path, blob["model"], blob["meta"])
        meta = self.meta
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
        if self.backend == "onnxruntime":
            dev = "cpu"
        precision, cal = (choose_precision(cfg.precision, dev, path) if self.backend == "torch"
                          else ("fp32", None))
        shape = (int(meta["in_channels"]), self.n_rings, self.columns)
        try:
            self.engine = Engine(net, device=dev, precision=precision, backend=self.backend,
                                 threads=cfg.threads, shape=shape, int8_calibration=cal)
        except (RuntimeError, NotImplementedError, AttributeError) as err:
            if not (precision == "int8" and cfg.precision == "auto"):
                raise
            # a torch build without oneDNN's quantised engine (or without the quantised
            # tensor functions): 'auto' goes on without int8
            precision = resolve_precision("auto", dev)
            log.warning("precision='auto': int8 unavailable in this torch build (%s: %s); "
                        "running %s", type(err).__name__, err, precision)
            self.engine = Engine(net, device=dev, precision=precision, backend=self.backend,
                                 threads=cfg.threads, shape=shape)
        self.device, self.precision, self.net = self.engine.device, self.engine.precision, \
            self.engine.net

    #: The fields :meth:`with_params` may change: they act after the network.
    POST_NETWORK = ("threshold", "refine_height", "steep_deg", "steep_step", "far_gain")

    def with_params(self, **changes) -> CNNSegmenter:
        """A segmenter with other post-network settings (:data:`POST_NETWORK`: threshold,
        refinement, veto, far-range calibration) that shares this one's loaded networks, e.g.
        to sweep a threshold without loading the weights again.

        Raises
        ------
        ValueError
            A field that is not in :data:`POST_NETWORK` (it would need the weights loaded
            again: make a new segmenter), or an invalid value (the config's own checks).
        """
        import dataclasses

        bad = sorted(set(changes) - set(self.POST_NETWORK))
        if bad:
            raise ValueError(f"with_params changes only {', '.join(self.POST_NETWORK)}; "
                             f"{', '.join(bad)} needs a new segmenter (make_segmenter)")
        other = object.__new__(type(self))   # not copy.copy: __reduce__ rebuilds from config
        other.__dict__.update(self.__dict__)
        other.config = dataclasses.replace(self.config, **changes)
        other.threshold = float(other._setting("threshold", 0.5))
        for k in ("_setup_tracker", "_anybeam_seg", "_fallback_seg"):
            other.__dict__.pop(k, None)   # per-segmenter state: built again on first use
        other._warned_fallback = False
        return other

    def _infer(self, batch: np.ndarray) -> np.ndarray:
        """(B, C, R, W) range images -> (B, R, W) ground probabilities."""
        return self.engine(batch)

    def _encoding(self, sensor=None) -> dict:
        """The encoding arguments of this segmenter's weights (:func:`encode_frame`); with
        ``sensor`` (a profile, any-beam weights only) its rows."""
        anybeam = sensor is not None and self.meta.get("any_beams")
        return dict(columns=self.columns,
                    n_rings=sensor.n_beams if anybeam else self.n_rings,
                    sensor=sensor if anybeam else self.sensor,
                    height_norm=float(self.meta.get("height_norm", 3.0)),
                    what=f"the {self.config.model} {'any-beam ' if anybeam else ''}weights",
                    fill=str(self.meta.get("fill", "ring")),
                    extra=tuple(self.meta.get("extra_channels", ())))

    def network_input(self, cloud):
        """The range image this segmenter's network sees for ``cloud`` (its valid points, the
        detected setup, the weights' encoding), or None where the main weights do not cover
        the scan (another sensor, too few points)."""
        from ..cloud import as_cloud

        c = as_cloud(cloud)
        _, net_cloud, _, which = self._prepare(c.subset(c.valid))
        if net_cloud is None or which != "main":
            return None
        return encode_frame(net_cloud, **self._encoding())

    def _setting(self, name: str, default=None):
        """A post-network setting in force: the config's value, or where that is None the
        weights' (``meta[name]``), else ``default``."""
        v = getattr(self.config, name)
        if v is None:
            v = self.meta.get(name)
        return default if v is None else v

    @property
    def far_gain(self) -> float:
        """The far-range calibration in force, log-odds per 10 m beyond 20 m (0: off)."""
        return float(self._setting("far_gain") or 0.0)

    @property
    def steep(self) -> tuple[float, float] | None:
        """The vertical-surface veto in force: (angle in degrees, step in metres), or None
        (off)."""
        a = self._setting("steep_deg")
        if not a:
            return None
        return float(a), float(self._setting("steep_step", 0.04))

    @property
    def refine_height(self) -> float | None:
        """The refinement height in force (None: off)."""
        h = self._setting("refine_height")
        return float(h) if h else None

    def _refined(self, clouds, timings=None, sensor=None) -> list[np.ndarray]:
        """Ground probabilities of valid-only clouds; ``sensor`` (a profile, any-beam weights
        only) sets the rows. Where the refinement is on, each cloud's bin probabilities are
        back-projected inside the refinement's kernel
        (:func:`pcground.cnn.inference.refine_bins`: the same scores as ``refine_scores`` of
        :func:`~pcground.cnn.inference.ground_scores`' scores, with fewer Python steps), and
        ``timings["refine"]`` (ms, waiting for the cells included) takes in the
        back-projection (no ``"backproject"``)."""
        net = dict(timings=timings, steep=self.steep, far_gain=self.far_gain,
                   **self._encoding(sensor))
        h = self.refine_height
        if h is None:
            return ground_scores(self.engine, clouds, **net)
        cells = [self._cells_beside(c) for c in clouds]   # on a helper, beside the network
        probs, imgs = ground_bins(self.engine, clouds, **net)
        t0 = time.perf_counter()
        out = [refine_bins(c.xyz, p, im.index, self.threshold, float(h),
                           cells=cc.result() if cc is not None else None)
               for c, p, im, cc in zip(clouds, probs, imgs, cells)]
        if timings is not None:
            timings["refine"] = (time.perf_counter() - t0) * 1e3
        return out

    def _cells_beside(self, cloud):
        """The refinement's cells of ``cloud`` started on a helper thread (beside the encoding
        and the network) where a core is free; None without refinement. The cells started
        during the detection (:meth:`_beside_detection`) where they are of this cloud's
        points."""
        if self.refine_height is None:
            return None
        early = cloud.meta.get("_cells")
        if early is not None and early[0] is cloud.xyz:
            return early[1]
        from ..runtime import queue_late
        from .inference import refine_cells

        return queue_late(len(cloud), refine_cells, cloud.xyz)

    def _beside_detection(self, sub):
        """The encoding's azimuth positions (:data:`pcground.encoding.AZIMUTH_AHEAD`) and the
        refinement's cells of the valid points, queued in this order on the helper thread
        behind the detection's ground-plane fit: they are computed while the detection
        recovers the rings. Taken where the network sees these points as they are (no
        levelling or shift: ``_cells_beside``, :func:`pcground.encoding.encode`)."""
        from .._kernels import kernel_or_form
        from ..encoding import AZIMUTH_AHEAD
        from ..runtime import queue_beside, queue_late

        # the encoding's azimuth positions first (the encoding needs them before the
        # refinement needs its cells)
        out = {AZIMUTH_AHEAD: (sub.xyz, self.columns, queue_beside(
            len(sub), kernel_or_form("encoding", "azimuth_positions"), sub.xyz,
            self.columns))}
        if self.refine_height is not None:
            from .inference import refine_cells

            # needed last: on the helper also after an idle gap (runtime.queue_late)
            out["_cells"] = (sub.xyz, queue_late(len(sub), refine_cells, sub.xyz))
        return out

    def _coverage(self, setup) -> str | None:
        """Why the main weights do not cover the detected sensor (None: they do); the answer
        for the last profile object is kept (a tracked sensor gives the same one each
        frame)."""
        prof = setup.sensor
        last = self.__dict__.get("_last_coverage")
        if last is not None and last[0] is prof:
            return last[1]
        why = self._coverage_of(prof)
        self.__dict__["_last_coverage"] = (prof, why)
        return why

    def _coverage_of(self, prof) -> str | None:
        if prof.n_beams != self.n_rings:
            return (f"a {prof.n_beams}-beam sensor ({prof.name}); the {self.config.model} "
                    f"weights take {self.n_rings} rings ({self.sensor.name})")
        fan = float(np.median(np.abs(np.asarray(prof.elevation_deg)
                                     - np.asarray(self.sensor.elevation_deg))))
        if fan > 1.0:
            return (f"its beams ({prof.name}, {prof.elevation_deg[0]:+.1f} to "
                    f"{prof.elevation_deg[-1]:+.1f} deg) differ from the weights' "
                    f"{self.sensor.name} fan by {fan:.1f} deg (median)")
        return None

    def _prepare(self, cloud, timings=None):
        """(setup, network cloud, why, which): the detected setup; the cloud as the network
        sees it (None when no network covers the sensor, ``why`` says why); ``which`` is
        ``"main"`` or ``"anybeam"`` (the any-beam-count weights, for other sensors)."""
        from ..autodetect import detect_setup

        cfg: CNNConfig = self.config
        setup = detect_setup(cloud, cfg.sensor, sensor_height=cfg.sensor_height,
                             roll_deg=cfg.roll_deg, pitch_deg=cfg.pitch_deg)
        src = setup.sources.get("sensor", "")
        if src.startswith("default("):
            return setup, None, f"too few valid points to detect the sensor ({src[8:-1]})", ""
        if src == "custom(elevation_histogram)":
            return setup, None, ("no ring structure and beam angles that match no built-in "
                                 f"profile ({setup.sensor.n_beams} elevation peaks)"), ""
        why = self._coverage(setup)
        if why is None:
            return setup, network_cloud(cloud, setup, self.sensor.mount_height,
                                        bool(self.meta.get("ignore_intensity"))), None, "main"
        anybeam = self._anybeam()
        if anybeam is None:
            return setup, None, why, ""
        return setup, network_cloud(cloud, setup, anybeam.sensor.mount_height,
                                    bool(anybeam.meta.get("ignore_intensity"))), None, "anybeam"

    def _anybeam(self):
        """The segmenter of the any-beam-count weights (loaded on first use), or None."""
        cfg: CNNConfig = self.config
        if cfg.anybeam is None:
            return None
        if getattr(self, "_anybeam_seg", None) is None:
            from .weights_io import ANYBEAM_MODEL, load_weights, shipped_anybeam

            model = cfg.model
            if cfg.anybeam == "shipped":
                if not shipped_anybeam(model).is_file():
                    model = ANYBEAM_MODEL   # the one topology with any-beam weights shipped
                path = shipped_anybeam(model)
            else:
                path = Path(cfg.anybeam)
            if not path.is_file():
                if cfg.anybeam != "shipped":
                    raise FileNotFoundError(f"anybeam weights {path}: no such file")
                self._anybeam_seg = False
                return None
            if cfg.anybeam != "shipped":
                # a file of any topology: the file names its own (the main weights may be
                # another net, e.g. the default L04-conv-dec beside L05+deconv any-beam weights)
                model = str(load_weights(path)["model"])
            backend = "torch"  # the any-beam net runs on every row count: torch only
            self._anybeam_seg = CNNSegmenter(model=model, weights=str(path),
                                             device=cfg.device, backend=backend,
                                             precision=cfg.precision, threads=cfg.threads,
                                             ensemble=(), anybeam=None, fallback=None,
                                             refine_height=cfg.refine_height,
                                             steep_deg=cfg.steep_deg,
                                             steep_step=cfg.steep_step,
                                             far_gain=cfg.far_gain,
                                             threshold=cfg.threshold)
            if not self._anybeam_seg.meta.get("any_beams"):
                raise ValueError(f"{path} holds weights for {self._anybeam_seg.n_rings} rings "
                                 "only, not any-beam-count weights (meta['any_beams'])")
        return self._anybeam_seg or None

    def _fallback(self, cloud, setup, why, timings):
        from ..registry import get_method

        cfg: CNNConfig = self.config
        if cfg.fallback is None:
            raise ValueError(f"the {cfg.model} weights do not cover this cloud: {why}; use a "
                             "classical method (e.g. method='polar_grid') or fallback=...")
        if not self._warned_fallback:
            log.warning("cnn: %s; segmenting with %s instead (CNNConfig.fallback)", why,
                        cfg.fallback)
            self._warned_fallback = True
        if getattr(self, "_fallback_seg", None) is None:
            # the detected setup travels in cloud.meta["_setup"]: the fallback uses it as is
            self._fallback_seg = get_method(cfg.fallback)()
        res = self._fallback_seg._segment(cloud, timings)
        return res[0], res[1], {"detected": setup.to_dict(),
                                "fallback_used": {"method": cfg.fallback, "reason": why}}

    def _segment(self, cloud, timings):
        setup, net_cloud, why, which = self._prepare(cloud, timings)
        if net_cloud is None:
            return self._fallback(cloud, setup, why, timings)
        if which == "anybeam":
            net = self._anybeam()
            score = net._refined([net_cloud], timings, sensor=setup.sensor)[0]
            return score, score >= net.threshold, {
                "detected": setup.to_dict(), "engine": net.engine_info,
                "weights_used": {"anybeam": net.weights_path, "reason": self._coverage(setup)},
                SCORES_IN_RANGE: True}
        score = self._refined([net_cloud], timings)[0]
        # ground_scores' bins in [0, 1], and the refinement's gate in [0, 1]
        return score, score >= self.threshold, {"detected": setup.to_dict(),
                                                "engine": self.engine_info,
                                                SCORES_IN_RANGE: True}

    @property
    def engine_info(self) -> dict[str, str]:
        """What runs the network: ``{"backend", "precision", "device"}`` (the choices of
        ``backend="auto"`` and ``precision="auto"`` made); results carry it as
        ``params["engine"]``."""
        return {"backend": self.backend, "precision": str(self.precision),
                "device": str(self.device)}

    def segment_batch(self, clouds) -> list:
        """Segment several frames in one network pass (the paper's batch of 4). Frames the
        weights do not cover, and frames with too few valid points, are segmented one by one
        (:meth:`segment`)."""
        from .. import runtime

        runtime.frame_begins()
        try:
            return self._segment_batch(clouds)
        finally:
            runtime.frame_ends()

    def _segment_batch(self, clouds) -> list:
        from ..cloud import as_cloud
        from ..methods import GroundResult

        t0 = time.perf_counter()
        cs = [as_cloud(c) for c in clouds]
        if not cs:
            return []
        out: list = [None] * len(cs)
        batch = []
        for i, c in enumerate(cs):
            if int(c.valid.sum()) < 1:
                out[i] = self.segment(c)
                continue
            sub = c if c.all_valid else c.subset(c.valid)
            sub = self._with_setup(c, sub, c.valid, int(c.valid.sum()), {})
            setup, net_cloud, _, which = self._prepare(sub)
            if net_cloud is None or which != "main":
                out[i] = self.segment(c)
            else:
                batch.append((i, c, net_cloud, setup))
        if batch:
            # (the refinement's cells started during the detection)
            scores = self._refined([b[2] for b in batch])
            total = (time.perf_counter() - t0) * 1e3
            for (i, c, _, setup), sub_score in zip(batch, scores):
                s = np.zeros(len(c), np.float32)
                s[c.valid] = sub_score
                out[i] = GroundResult(s >= self.threshold, s, np.array(c.valid), self.name,
                                      {**self.params, "detected": setup.to_dict(),
                                       "engine": self.engine_info},
                                      {"total": total / len(batch)})
        return out


def calibrate_weights(weights: str | os.PathLike, frames, *, model: str | None = None,
                      progress: bool = False, total: int | None = None) -> Path:
    """Calibrate the int8 form of a weights file on scans and write :func:`calibration_path`.

    Parameters
    ----------
    weights : path
        A pcground ``.pt`` weights file (``.caffemodel`` files are not calibrated here).
    frames : iterable of (name, cloud)
        Scans of the sensor the weights take, never the labelled frames that will test the
        weights; scans the network does not cover are skipped (logged). Consumed one at a
        time (only the range images are kept).
    model : str, optional
        The topology; default: the one the file names.
    progress : bool
        A tqdm bar over the frames.
    total : int, optional
        The number of frames, for the bar.

    Returns
    -------
    Path
        The calibration written (:func:`pcground.cnn.quant.calibration_path`, atomically; the
        weights file is not touched).
    """
    from .quant import calibrate, write_calibration
    from .weights_io import load_weights

    weights = Path(weights)
    if weights.suffix.lower() != ".pt":
        raise ValueError(f"{weights}: int8 calibration takes pcground .pt weights files")
    seg = CNNSegmenter(model=model or load_weights(weights)["model"], weights=str(weights),
                       precision="fp32",
                       device="cpu", ensemble=(), refine_height=0, fallback=None)
    images, names = [], []
    items = frames
    if progress:
        from tqdm import tqdm

        items = tqdm(frames, desc="calibrate", unit="frame", total=total)
    for name, cloud in items:
        img = seg.network_input(cloud)
        if img is None:
            log.info("calibrate-int8: %s skipped (the network does not cover it)", name)
            continue
        images.append(img.data[None])
        names.append(str(name))
    if not images:
        raise ValueError("int8 calibration: none of the frames is a scan these weights cover")
    cal = calibrate(seg.engine._fast, images, frames=names)
    return write_calibration(weights, cal, seg.config.model)
