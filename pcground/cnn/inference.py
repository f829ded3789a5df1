"""The one CNN inference path: encode -> network -> back-project.

:class:`Engine` runs a network on a batch of range images (torch in fp32 or bf16 on any
device, or onnxruntime on the CPU) and returns per-bin ground probabilities;
:func:`encode_frame` encodes a cloud the way the weights expect; :func:`ground_scores` does
the whole pipeline for a list of clouds in one network pass. The ``cnn`` segmenter, its batch
segmentation and training-time evaluation all use these; :func:`export_onnx` is the one ONNX
export (input ``range_image``; output ``log_odds`` of the nets' inference form, or ``logits``
of the module as it is; dynamic batch axis).
"""

from __future__ import annotations

import io as _io
import json
import logging
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..encoding import RangeImage, backproject, encode
from ..sensors import SensorProfile

__all__ = ["Engine", "OnnxEngine", "EnsembleEngine", "encode_frame", "ground_scores",
           "ground_bins", "export_onnx", "resolve_precision", "choose_precision", "refine_scores",
           "refine_bins", "steep_bins", "far_boost", "refine_cells", "RefineCells", "ONNX_INPUT",
           "ONNX_OUTPUT", "ONNX_LOG_ODDS", "ONNX_META_KEY"]

ONNX_INPUT, ONNX_OUTPUT = "range_image", "logits"
#: Output of an export of the nets' inference form: (B, R, C) ground log-odds ``l0 - l1``.
ONNX_LOG_ODDS = "log_odds"
#: How the empty bins of a range image are filled (:func:`encode_frame`, ``TrainConfig.fill``).
FILLS = ("ring", "column")
ONNX_META_KEY = "pcground"

log = logging.getLogger(__name__)


def resolve_precision(precision: str, device: str) -> str:
    """``auto`` -> bf16 where the convolutions run bf16 natively (AMX / AVX512-BF16 CPUs, not
    excluded by ``ONEDNN_MAX_CPU_ISA``; bf16-capable GPUs), else fp32. The choice is logged."""
    if precision != "auto":
        return precision
    if device == "cuda":
        import torch

        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    from ..runtime import cpu_info

    info = cpu_info()
    chosen = "bf16" if info.fast_bf16 else "fp32"
    log.info("precision='auto' -> %s (%s)", chosen, info.describe())
    return chosen


def choose_precision(precision: str, device: str, weights) -> tuple[str, dict | None]:
    """The precision a torch engine runs, and the int8 calibration when it is int8.

    ``"int8"`` needs the calibration beside ``weights`` (:func:`pcground.cnn.quant.
    load_calibration`; raises when it is missing or stale). ``"auto"`` on the CPU is int8 where
    the weights have a current calibration and oneDNN runs int8 with AVX2 or more, else
    :func:`resolve_precision` (bf16 where native, fp32); a calibration that does not load is
    logged and skipped. The choice is logged."""
    if precision not in ("auto", "int8"):
        return resolve_precision(precision, device), None
    from ..runtime import cpu_info
    from .quant import calibration_path, load_calibration

    caffe = str(weights).lower().endswith(".caffemodel")
    if precision == "int8":
        if device != "cpu":
            raise ValueError("precision='int8' runs on the CPU: use device='cpu'")
        if caffe:
            raise ValueError("precision='int8' runs pcground .pt weights with an int8 "
                             "calibration, not .caffemodel files")
        return "int8", load_calibration(weights)
    info = cpu_info() if device == "cpu" else None
    if info is None or caffe or not info.fast_int8 or not calibration_path(weights).is_file():
        return resolve_precision(precision, device), None
    try:
        cal = load_calibration(weights)
    except ValueError as err:
        log.warning("precision='auto': int8 calibration not used (%s)", err)
        return resolve_precision(precision, device), None
    log.info("precision='auto' -> int8 (calibrated; %s)", info.describe())
    return "int8", cal


def export_onnx(net, f: str | os.PathLike | _io.BytesIO, *, in_channels: int, n_rings: int,
                columns: int, batch: int = 1, model: str | None = None,
                meta: dict | None = None, form: str = "inference") -> None:
    """Export ``net`` to ONNX (opset 17) into a path or a binary buffer.

    The input is ``range_image`` (B, in_channels, n_rings, columns) float32; the batch axis is
    dynamic, the image size fixed. ``form="inference"`` (default) exports the net's inference
    form (:func:`pcground.cnn.fastnet.inference_net`: the same function, about 1.2x faster
    under onnxruntime for L05+deconv) with the output ``log_odds`` (B, n_rings, columns), the ground
    log-odds ``l0 - l1``; ``form="module"`` exports the module as it is, output ``logits``
    (B, 2, n_rings, columns). With ``model`` and ``meta`` (a weights file's metadata) the file
    also carries them (ONNX metadata ``pcground``, JSON), so that :class:`OnnxEngine` and
    ``make_segmenter("cnn", backend="onnxruntime", weights="m.onnx")`` run it without torch.
    """
    import torch

    if form not in ("inference", "module"):
        raise ValueError(f"form must be 'inference' or 'module', got {form!r}")
    out_name = ONNX_LOG_ODDS if form == "inference" else ONNX_OUTPUT
    if form == "inference":
        from .fastnet import inference_net

        net = inference_net(net)
    x = torch.zeros(int(batch), int(in_channels), int(n_rings), int(columns))
    buf = _io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer notes
        torch.onnx.export(net, x, buf, input_names=[ONNX_INPUT], output_names=[out_name],
                          opset_version=17, dynamo=False,
                          dynamic_axes={ONNX_INPUT: {0: "batch"}, out_name: {0: "batch"}})
    data = buf.getvalue()
    if model is not None or meta is not None:
        import onnx

        from .weights_io import FORMAT

        proto = onnx.load_from_string(data)
        info = {"format": FORMAT, "model": model, "meta": meta or {}}
        proto.metadata_props.add(key=ONNX_META_KEY, value=json.dumps(info, sort_keys=True))
        data = proto.SerializeToString()
    if isinstance(f, _io.BytesIO):
        f.write(data)
    else:
        from ..io import atomic_write_bytes

        atomic_write_bytes(Path(f), data)


class OnnxEngine:
    """An ONNX network run by onnxruntime on the CPU; never imports torch.

    Parameters
    ----------
    onnx : bytes
        The serialised model (input ``range_image``; output ``log_odds`` (B, R, C) or
        ``logits`` (B, 2, R, C), :func:`export_onnx`).
    threads : int, optional
        Intra-op threads per call; None: every usable core
        (:func:`pcground.runtime.available_cores`), also beside busy processes, but one in a
        frame that comes after an idle gap (:func:`pcground.runtime.after_idle`: the other
        cores asleep, a second thread starts late).
        onnxruntime's parallel loops are split into small tasks that idle threads take over,
        so a thread that shares a core with a busy process holds the others up little (unlike
        torch's OpenMP, whose engine sizes its threads to the free cores): measured on a 2-core
        AVX2 EPYC, L04-conv-dec took 9.6-10.9 / 11.5-11.8 / 15.4-17.3 ms per KITTI frame with
        2 threads beside 0 / 1 / 2 busy processes, against 12.4-13.2 / 13.5 / 21.7-23.6 ms
        with 1 thread (docs/speed.md). One session is kept per thread count; no session
        busy-waits between calls.
    source : str
        Names the model in error messages.

    Calling the engine with a float32 (B, C, R, W) batch returns float32 (B, R, W) ground
    probabilities. :attr:`meta` is the ``pcground`` metadata the file carries (``{}`` when
    none).
    """

    backend = "onnxruntime"
    precision = "fp32"
    device = "cpu"

    def __init__(self, onnx: bytes, *, threads: int | None = None,
                 source: str = "the ONNX model") -> None:
        from ..runtime import ThreadPolicy, available_cores

        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            raise ValueError("backend='onnxruntime' needs onnxruntime: "
                             "pip install 'pcground[onnx]'") from None
        self._onnx = bytes(onnx)
        self.source = source
        self.policy = ThreadPolicy(threads if threads is not None else available_cores())
        # threads=None: one thread after an idle gap (runtime.after_idle), else every core
        self.auto_threads = threads is None
        self.last_threads: int | None = None
        self._ort: dict[tuple[int, bool], object] = {}
        self.last_spinning: bool | None = None
        sess = self._session(self.policy.next(), False)
        raw = sess.get_modelmeta().custom_metadata_map.get(ONNX_META_KEY)
        try:
            self.info = json.loads(raw) if raw else {}
        except ValueError:
            raise ValueError(f"{source}: unreadable pcground metadata in the ONNX file") from None
        self.meta = dict(self.info.get("meta") or {})
        names = [i.name for i in sess.get_inputs()]
        if names != [ONNX_INPUT]:
            raise ValueError(f"{source}: ONNX input(s) {names}, expected [{ONNX_INPUT!r}]")
        outs = [o.name for o in sess.get_outputs()]
        if outs not in ([ONNX_LOG_ODDS], [ONNX_OUTPUT]):
            raise ValueError(f"{source}: ONNX output(s) {outs}, expected [{ONNX_LOG_ODDS!r}] "
                             f"or [{ONNX_OUTPUT!r}]")
        self.log_odds = outs == [ONNX_LOG_ODDS]

    @classmethod
    def from_file(cls, path: str | os.PathLike, *, threads: int | None = None) -> OnnxEngine:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no ONNX file at {path}")
        return cls(path.read_bytes(), threads=threads, source=str(path))

    def _session(self, threads: int, spin: bool):
        """The session of ``threads`` intra-op threads; with ``spin``, threads that spin
        between the parallel loops of a call and stop when it returns, else threads that
        sleep between them."""
        sess = self._ort.get((threads, spin))
        if sess is None:
            import onnxruntime as ort

            so = ort.SessionOptions()
            so.intra_op_num_threads = int(threads)
            so.inter_op_num_threads = 1
            # never busy-waiting between calls: spinning threads would take cores from the
            # caller's other work
            so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
            if spin:
                so.add_session_config_entry("session.force_spinning_stop", "1")
            try:
                sess = ort.InferenceSession(self._onnx, so, providers=["CPUExecutionProvider"])
            except Exception as err:  # onnxruntime raises its own exception types
                raise ValueError(f"{self.source} is not a loadable ONNX model: "
                                 f"{type(err).__name__}: {err}") from None
            self._ort[(threads, spin)] = sess
        return sess

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        from ..runtime import after_idle, cores_free_now

        batch = np.ascontiguousarray(batch, dtype=np.float32)
        threads = self.policy.next()
        if threads > 1 and self.auto_threads and after_idle():
            # the other cores asleep after an idle gap: a second thread would start late
            # (runtime.frame_begins)
            threads = 1
        # spinning within the call where every thread has a core of its own: a thread then
        # wakes no sleeping one at each of the net's parallel loops (L03+deconv-inc 0.37
        # against 0.44 ms per frame on the 2-core development machine, 2026-12-24); beside a
        # busy process a spinning thread holds its core's time slice, which that process
        # shares (the default's slowdown under load went from 1.2 to 1.9), so they sleep
        spin = threads > 1 and cores_free_now() >= threads
        self.last_threads, self.last_spinning = threads, spin
        out = self._session(threads, spin).run(None, {ONNX_INPUT: batch})[0]
        # two-class softmax: p(ground) = 1 / (1 + exp(l1 - l0))
        return _ground_probability(np.negative(out) if self.log_odds
                                   else np.subtract(out[:, 1], out[:, 0]))


def _ground_probability(d: np.ndarray) -> np.ndarray:
    """``1 / (1 + exp(d))`` of the logit differences ``d`` = l1 - l0 (clipped to +-60), float32,
    computed in ``d`` (a fresh array the caller gives up): the same ufuncs in float32, so the
    same values, as ``(1.0 / (1.0 + np.exp(np.clip(d, -60.0, 60.0)))).astype(np.float32)``
    without its five temporary images."""
    d = d.astype(np.float32, copy=False)
    np.clip(d, np.float32(-60.0), np.float32(60.0), out=d)
    np.exp(d, out=d)
    d += np.float32(1.0)
    return np.divide(np.float32(1.0), d, out=d)


class Engine:
    """A network ready for inference.

    Parameters
    ----------
    net : torch.nn.Module
        The network (any of :func:`pcground.cnn.models.build_model`); put in eval mode.
    device : str or torch.device
        Where the torch backend runs.
    precision : {"fp32", "bf16", "int8"}
        Arithmetic of the torch backend (bf16: autocast; int8: the calibrated static
        quantisation of :mod:`pcground.cnn.quant`, CPU only, needs ``int8_calibration``). On
        the CPU the network runs in channels-last memory layout (oneDNN's fastest
        convolutions: measured 1.5-1.9x faster than NCHW for L05+deconv in fp32,
        docs/speed.md).
    backend : {"torch", "onnxruntime"}
    threads : int, optional
        CPU threads per inference; None (torch) sizes them before every call to the cores
        free at that moment (:class:`pcground.runtime.ThreadPolicy`), so a busy neighbour
        process never shares a core with one of the network's threads; the count is set
        process-wide (``torch.set_num_threads``) before each call and changed only when it
        differs. onnxruntime: see :class:`OnnxEngine` (None: every usable core).
    shape : (in_channels, n_rings, columns)
        Input shape, for the ONNX export.
    fast : bool
        On the CPU (torch backend), run the net's inference form
        (:func:`pcground.cnn.fastnet.inference_net`: polyphase convolutions instead of
        transposed ones, a one-channel log-odds output; the same function up to float
        rounding, 1.2-1.5x faster for L05+deconv on AVX2). False runs the module as it is.
    int8_calibration : dict, optional
        The weights' int8 calibration (:func:`pcground.cnn.quant.load_calibration`), for
        ``precision="int8"``.

    Calling the engine with a float32 (B, C, R, W) batch returns float32 (B, R, W) ground
    probabilities (softmax of the two logits). :attr:`last_threads` is the thread count of the
    last call.
    """

    def __init__(self, net, *, device="cpu", precision: str = "fp32", backend: str = "torch",
                 threads: int | None = None, shape: tuple[int, int, int] | None = None,
                 fast: bool = True, int8_calibration: dict | None = None) -> None:
        import torch

        from ..runtime import ThreadPolicy

        if precision not in ("fp32", "bf16", "int8"):
            raise ValueError(f"precision must be 'fp32', 'bf16' or 'int8', got {precision!r}")
        if precision == "int8":
            if backend != "torch" or torch.device(device).type != "cpu" or not fast:
                raise ValueError("precision='int8' runs with backend='torch' on the CPU "
                                 "(device='cpu'), in the inference form")
            if int8_calibration is None:
                raise ValueError("precision='int8' needs an int8 calibration (the "
                                 "<stem>.int8.json beside the weights: `pcground "
                                 "calibrate-int8`)")
        if backend not in ("torch", "onnxruntime"):
            raise ValueError(f"backend must be 'torch' or 'onnxruntime', got {backend!r}")
        self.device = torch.device(device)
        self.precision = precision if backend == "torch" else "fp32"
        self.backend = backend
        self.net = net.to(self.device).eval()
        self._channels_last = self.device.type == "cpu" or self.precision == "bf16"
        if self._channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        # on the CPU the torch backend runs the net's inference form (pcground.cnn.fastnet:
        # the same function with faster kernels; it returns the ground log-odds)
        self._fast = None
        if self.device.type == "cpu" and backend == "torch" and fast:
            from .fastnet import inference_net

            self._fast = inference_net(self.net).to(memory_format=torch.channels_last)
            if self.precision == "int8":
                from .quant import quantized_net

                self._fast = quantized_net(self._fast, int8_calibration)
        self.policy = ThreadPolicy(threads)
        self.last_threads: int | None = None
        self._onnx: OnnxEngine | None = None
        if backend == "onnxruntime":
            if self.device.type != "cpu":
                raise ValueError("backend='onnxruntime' runs on the CPU: use device='cpu'")
            if shape is None:
                raise ValueError("the onnxruntime backend needs the input shape")
            buf = _io.BytesIO()
            c, r, w = shape
            export_onnx(self.net, buf, in_channels=c, n_rings=r, columns=w)
            self._onnx = OnnxEngine(buf.getvalue(), threads=threads)

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        if self._onnx is not None:
            out = self._onnx(batch)
            self.last_threads = self._onnx.last_threads
            return out
        threads = self.policy.next() if self.device.type == "cpu" else None
        self.last_threads = threads
        import torch

        if threads is not None and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        with torch.inference_mode():
            x = torch.from_numpy(batch).to(self.device)
            if self._channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            net = self._fast if self._fast is not None else self.net
            if self.precision == "bf16":
                with torch.autocast(self.device.type, dtype=torch.bfloat16):
                    out = net(x)
            else:
                out = net(x)
            if self._fast is not None:
                prob = torch.sigmoid(out.float())       # the log-odds l0 - l1
            else:
                prob = torch.sigmoid((out[:, 0] - out[:, 1]).float())
            return np.ascontiguousarray(prob.cpu().numpy())


class EnsembleEngine:
    """Several engines on the same batch; returns the mean of their ground probabilities.

    The first engine names the backend, precision and device; :attr:`last_threads` is its.
    """

    def __init__(self, engines) -> None:
        if not engines:
            raise ValueError("an ensemble needs at least one engine")
        self.engines = list(engines)
        first = self.engines[0]
        self.backend = getattr(first, "backend", "torch")
        self.precision = getattr(first, "precision", "fp32")
        self.device = getattr(first, "device", "cpu")
        self.net = getattr(first, "net", None)

    @property
    def last_threads(self):
        return getattr(self.engines[0], "last_threads", None)

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        out = self.engines[0](batch).astype(np.float32, copy=True)
        for e in self.engines[1:]:
            out += e(batch)
        out /= np.float32(len(self.engines))
        return out


def refill(img: RangeImage, fill: str) -> RangeImage:
    """``img`` (as :func:`pcground.encoding.encode` made it, empty bins filled along the ring)
    with its empty bins filled the ``fill`` way (:data:`FILLS`); in place, returned."""
    if fill == "column":
        from .._kernels import kernels

        kernels("encoding", "fill_columns")(img.data, np.ascontiguousarray(img.valid))
    return img


def encode_frame(cloud, *, columns: int, n_rings: int, sensor: str | SensorProfile,
                 height_norm: float = 3.0, what: str = "the weights",
                 fill: str = "ring", extra: Sequence[str] = ()) -> RangeImage:
    """Encode a cloud for a network taking ``n_rings`` x ``columns`` images.

    ``fill="ring"`` interpolates empty bins as :func:`pcground.encoding.encode` does (along the
    ring first); ``fill="column"`` re-fills them per column across rings only, leading and
    trailing gaps 0 (the authors' convention, for their converted networks). ``extra``: the
    input channels after the paper's three (:data:`pcground.encoding.EXTRA_CHANNELS`) that the
    weights take (``meta["extra_channels"]``).

    Raises
    ------
    ValueError
        The cloud's own ring field counts a different number of rings (more than two off), or
        its ring ids reach beyond ``n_rings``.
    """
    from ..sensors import get_sensor

    prof = get_sensor(sensor)
    top = None   # the largest ring id of the cloud's own ring field
    if cloud.ring is not None and len(cloud):
        top = int(cloud.ring.max())
        n_own = top + 1
        if abs(n_own - n_rings) > 2:
            raise ValueError(
                f"the cloud has {n_own} rings but {what} were trained for {prof.name} "
                f"({n_rings} rings); use a classical method (e.g. method='polar_grid', "
                "sensor=...) or weights for this sensor")
    if fill not in FILLS:
        raise ValueError(f"fill must be 'ring' or 'column', got {fill!r}")
    img = refill(encode(cloud, columns, sensor=prof, n_rings=n_rings, height_norm=height_norm,
                        extra=extra), fill)
    if img.rings.size:
        if top is None or not _same_data(img.rings, cloud.ring):
            top = int(img.rings.max())   # rings recovered or converted by the encoding
        if top >= n_rings:
            raise ValueError(f"cloud has ring ids up to {top} but {what} take {n_rings} rings "
                             f"({prof.name})")
    return img


def _same_data(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether ``a`` and ``b`` view the same elements (the same memory, dtype, shape and
    strides): e.g. the image's rings and the cloud's ring field they were taken from, so that
    their maximum is read once (a pass over every point's ring)."""
    return a is b or (a.shape == b.shape and a.dtype == b.dtype and a.strides == b.strides
                      and a.__array_interface__["data"][0] == b.__array_interface__["data"][0])


#: Radial cell edges (metres) and azimuth sectors of :func:`refine_scores`' local planes.
REFINE_R_EDGES = (0.0, 4.0, 8.0, 12.0, 16.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0, 80.0, 120.0)
REFINE_SECTORS = 36
REFINE_ITERATIONS = 4


class RefineCells(NamedTuple):
    """The refinement cells of a cloud's points (:func:`refine_cells`)."""

    #: int32 (N,): the cell of every point, -1 outside :data:`REFINE_R_EDGES`.
    cell: np.ndarray
    #: int64 (K + 1,): points in the cells before each of the K cells (``start[K]``: all).
    start: np.ndarray


def refine_cells(xyz: np.ndarray) -> RefineCells:
    """The refinement cell of every point and the cells' point counts: what
    :func:`refine_scores` needs of the points alone, so a caller may compute it beside the
    encoding and the network (:func:`pcground.runtime.run_beside`)."""
    from .._kernels import kernel_or_form

    # (numpy while a kernel helper compiles it: the first call of a cold cache)
    assign_cells = kernel_or_form("refine", "assign_cells")

    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    return RefineCells(*assign_cells(xyz, np.asarray(REFINE_R_EDGES, np.float64),
                                     REFINE_SECTORS))


def refine_scores(xyz: np.ndarray, score: np.ndarray, threshold: float, height: float,
                  band: float = 0.1, cells: RefineCells | None = None) -> np.ndarray:
    """Per-point refinement after back-projection: a point well above the locally fitted
    ground is not ground, whatever its bin says.

    A plane is fitted to the points scoring ground (``score >= threshold``) in each polar cell
    (:data:`REFINE_R_EDGES` x :data:`REFINE_SECTORS` azimuth sectors; least squares, then
    refitted :data:`REFINE_ITERATIONS` times to the points from 1 m below to 0.15 m above the
    last plane; cells with fewer than 30 such points get none). A point's score
    is multiplied by a gate that is 1 up to ``height - band / 2`` above its cell's plane,
    falls linearly to 0 at ``height + band / 2``, and is 1 where its cell has no plane.

    Parameters
    ----------
    xyz : float32 (N, 3)
    score : float32 (N,)
        Ground probabilities from the network.
    threshold : float
        The decision threshold that picks the fitting points.
    height : float
        Metres above the local ground beyond which a point is not ground.
    band : float
        Width of the gate's ramp, metres.
    cells : RefineCells, optional
        :func:`refine_cells` of ``xyz``, when the caller has it already.

    Returns
    -------
    float32 (N,)
    """
    from .._kernels import kernels

    score = np.ascontiguousarray(score, dtype=np.float32)
    xyz = _refine_points(xyz, len(score), height, band)
    if not len(score):
        return score
    cell, start = _refine_cells_of(xyz, cells, len(score))
    return kernels("refine", "gate_scores")(xyz, score, cell, start, np.float32(threshold),
                                           float(height), float(band), 30, 0.15,
                                           REFINE_ITERATIONS)


def refine_bins(xyz: np.ndarray, prob: np.ndarray, index: np.ndarray, threshold: float,
                height: float, band: float = 0.1, cells: RefineCells | None = None
                ) -> np.ndarray:
    """:func:`refine_scores` of the points' back-projected bin probabilities, in one kernel
    call: ``refine_scores(xyz, backproject(p, index, fill=0), ...)`` with ``p`` the bins'
    probabilities as numbers in [0, 1] (NaN: 0, the rest clipped, as :func:`ground_scores`
    makes them), bit for bit, without the Python steps of the back-projection and of the
    bins' range check.

    Parameters
    ----------
    xyz : float32 (N, 3)
    prob : float32 (R, C)
        The network's bin probabilities (after the far gain and the veto).
    index : int32 (N,)
        Every point's flat bin (``RangeImage.index``; -1: none, score 0).
    threshold, height, band, cells
        As :func:`refine_scores`.

    Returns
    -------
    float32 (N,)
    """
    from .._kernels import kernels

    index = np.ascontiguousarray(index, dtype=np.int32)
    if index.ndim != 1:
        raise ValueError(f"bin index must be 1-D, got shape {index.shape}")
    prob = np.asarray(prob)
    if prob.ndim != 2:
        raise ValueError(f"bin probabilities must be (R, C), got shape {prob.shape}")
    n = len(index)
    xyz = _refine_points(xyz, n, height, band)
    if not n:
        return np.zeros(0, dtype=np.float32)
    cell, start = _refine_cells_of(xyz, cells, n)
    return kernels("refine", "gate_bins")(
        xyz, np.ascontiguousarray(prob.reshape(-1), np.float32), index, cell, start,
        np.float32(threshold), float(height), float(band), 30, 0.15, REFINE_ITERATIONS)


def _refine_points(xyz, n: int, height: float, band: float) -> np.ndarray:
    """The refinement's points of ``n`` scores, float32 C-contiguous (n, 3), checked with its
    ``height`` and ``band``."""
    if not (np.isfinite(height) and height > 0) or not (np.isfinite(band) and band > 0):
        raise ValueError(f"refine height and band must be positive, got {height!r}, {band!r}")
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    if n and xyz.shape != (n, 3):
        raise ValueError(f"xyz must be ({n}, 3) for {n} scores, got {xyz.shape}")
    return xyz


def _refine_cells_of(xyz: np.ndarray, cells, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The checked (cell, start) of ``cells`` (:func:`refine_cells` of ``xyz`` where None)."""
    n_cells = (len(REFINE_R_EDGES) - 1) * REFINE_SECTORS
    if cells is None:
        cells = refine_cells(xyz)
    elif not isinstance(cells, RefineCells):
        raise ValueError(f"cells must be the RefineCells of refine_cells, got "
                         f"{type(cells).__name__}")
    cell, start = cells
    if cell.shape != (n,) or cell.dtype != np.int32:
        raise ValueError(f"cells must be int32 ({n},), got {cell.dtype} {cell.shape}")
    if start.shape != (n_cells + 1,) or start.dtype != np.int64 or start[-1] > n:
        raise ValueError(f"cells' start must be int64 ({n_cells + 1},) counting at most "
                         f"{n} points, got {start.dtype} {start.shape}")
    return np.ascontiguousarray(cell), np.ascontiguousarray(start)


def bin_ranges(img: RangeImage) -> np.ndarray:
    """Every bin's horizontal range, metres: float64 (R, C) ``exp`` of the image's log-range
    channel (empty bins: the interpolated range), what :func:`steep_bins` and
    :func:`far_boost` read."""
    return np.exp(img.data[1], dtype=np.float64)


#: Rows searched above and below a bin for a measured one (:func:`steep_bins`).
STEEP_REACH = 2


def steep_bins(img: RangeImage, angle_deg: float, step: float,
               dist: np.ndarray | None = None, veto: np.ndarray | None = None) -> np.ndarray:
    """The bins of ``img`` on a steep surface (bool (R, C)): a measured bin whose nearest
    measured bins above and below in its column (within :data:`STEEP_REACH` rows) both differ
    from it in height by more than ``step`` metres at a slope steeper than ``angle_deg``
    degrees from horizontal -- a wall, a fence, a vehicle's side, wherever it meets the
    ground. The CNN's vertical-surface veto (``CNNConfig.steep_deg``) scores them 0.
    ``dist``: the bins' ranges, :func:`bin_ranges` of ``img``, where the caller has them.
    ``veto``: bin probabilities (float32 (R, C), C-contiguous, writable) set to 0 at those
    bins in place, in the same kernel call.

    Raises
    ------
    ValueError
        ``angle_deg`` outside (0, 90) or ``step`` not a finite number >= 0; ``veto`` not a
        writable C-contiguous float32 array of the image's shape.
    """
    from .._kernels import kernel_or_form

    if not (np.isfinite(angle_deg) and 0.0 < angle_deg < 90.0):
        raise ValueError(f"steep angle must be in (0, 90) degrees, got {angle_deg!r}")
    if not (np.isfinite(step) and step >= 0.0):
        raise ValueError(f"steep step must be a finite number >= 0 metres, got {step!r}")
    if veto is not None and not (isinstance(veto, np.ndarray) and veto.dtype == np.float32
                                 and veto.ndim == 2 and veto.flags.c_contiguous
                                 and veto.flags.writeable):
        raise ValueError("steep veto: the probabilities must be a writable, C-contiguous "
                         f"float32 (R, C) array, got {type(veto).__name__} "
                         f"{getattr(veto, 'dtype', '')} {getattr(veto, 'shape', '')}")
    data = np.ascontiguousarray(img.data, dtype=np.float32)
    return kernel_or_form("refine", "steep_bins")(
        data, bin_ranges(img) if dist is None else dist,
        np.ascontiguousarray(img.valid, dtype=np.bool_), float(img.height_norm),
        float(np.tan(np.radians(angle_deg))), float(step), STEEP_REACH,
        _NO_PROBS if veto is None else veto)


#: :func:`steep_bins`' kernel without bin probabilities to veto.
_NO_PROBS = np.zeros((0, 0), np.float32)


#: Horizontal range (metres) beyond which :func:`far_boost` raises the ground odds.
FAR_FROM = 20.0


def far_boost(prob: np.ndarray, img: RangeImage, gain: float,
              dist: np.ndarray | None = None) -> np.ndarray:
    """Far-range calibration of bin probabilities: the ground log-odds of a bin rise by
    ``gain`` per 10 m of its mean horizontal range beyond :data:`FAR_FROM` (20 m), i.e.
    ``p' = p g / (p g + 1 - p)`` with ``g = exp(gain * max(0, d - 20) / 10)``; 0 and 1 stay.

    The networks are under-confident far out, where a ring's points are sparse: on the
    held-out folds of ``benchmarks/bench_cv.py`` most missed ground beyond 30 m scored 0.1-0.4
    (docs/cnn.md). ``CNNConfig.far_gain`` sets ``gain``.

    Parameters
    ----------
    prob : float32 (R, C)
        Ground probabilities of ``img``'s bins.
    img : RangeImage
        Its channel ``log_range`` gives each bin's range (empty bins: interpolated).
    gain : float
        Log-odds per 10 m, finite and >= 0 (0: ``prob`` unchanged).
    dist : float64 (R, C), optional
        :func:`bin_ranges` of ``img``, where the caller has them (else only the far bins'
        ranges are taken).

    Returns
    -------
    float32 (R, C)
    """
    if not (np.isfinite(gain) and gain >= 0.0):
        raise ValueError(f"far gain must be a finite number >= 0 (log-odds per 10 m), "
                         f"got {gain!r}")
    p = np.asarray(prob, dtype=np.float32)
    if p.shape != img.shape:
        raise ValueError(f"probabilities of shape {p.shape} for a range image of {img.shape}")
    if dist is not None and dist.shape != img.shape:
        raise ValueError(f"ranges of shape {dist.shape} for a range image of {img.shape}")
    if gain == 0.0:
        return p
    far = img.data[1] > np.float32(np.log(FAR_FROM))   # log range: only the far bins' exp
    out = p.copy()
    beyond = (np.exp(img.data[1][far].astype(np.float64)) if dist is None
              else dist[far]) - FAR_FROM
    pg = p[far] * np.exp(np.minimum(gain * beyond / 10.0, 60.0))
    out[far] = pg / (pg + (1.0 - p[far]))
    return out


def _vetoed(p: np.ndarray, img: RangeImage, angle_deg: float, step: float,
            dist: np.ndarray) -> np.ndarray:
    """``p`` (float32 (R, C), the engine's fresh output: written in place) with the bins of
    :func:`steep_bins` at 0: the kernel sets the steep bins itself, so the veto makes no pass
    of its own."""
    if not (p.dtype == np.float32 and p.flags.c_contiguous and p.flags.writeable):
        p = np.array(p, dtype=np.float32)   # a copy of its own to write
    steep_bins(img, angle_deg, step, dist=dist, veto=p)
    return p


def _in_unit_range(p: np.ndarray) -> np.ndarray:
    """``p`` where it holds numbers in [0, 1] only, else a copy with NaN as 0 and the rest
    clipped into [0, 1]."""
    if p.size and p.min() >= 0.0 and p.max() <= 1.0:   # (False with a NaN)
        return p
    return np.clip(np.nan_to_num(np.asarray(p, dtype=np.float32), nan=0.0), 0.0, 1.0)


def ground_scores(engine, clouds: Sequence, *, columns: int, n_rings: int,
                  sensor: str | SensorProfile, height_norm: float = 3.0,
                  what: str = "the weights", timings: dict | None = None,
                  fill: str = "ring", steep: tuple[float, float] | None = None,
                  far_gain: float = 0.0, extra: Sequence[str] = ()) -> list[np.ndarray]:
    """Per-point ground probability of each cloud (valid points only): encode each, run the
    network once on the batch, back-project (points without a bin score 0); with ``steep``
    (angle in degrees, step in metres), the bins of :func:`steep_bins` score 0; with
    ``far_gain`` > 0, far bins are raised first (:func:`far_boost`). Every score is a number
    in [0, 1]: a bin the engine gave NaN scores 0, one outside [0, 1] is clipped.

    Parameters
    ----------
    engine : callable
        (B, C, R, W) float32 -> (B, R, W) probabilities, e.g. an :class:`Engine`. Its output
        is taken as a fresh array: with ``steep`` the veto writes its zeros into it (a
        read-only output is copied first).
    clouds : sequence of Cloud
        All points valid (callers pass ``cloud.subset(cloud.valid)``).
    timings : dict, optional
        Receives ``encode`` / ``infer`` / ``calibrate`` (the far gain and the veto) /
        ``backproject`` milliseconds.
    """
    import time

    probs, imgs = ground_bins(engine, clouds, columns=columns, n_rings=n_rings, sensor=sensor,
                              height_norm=height_norm, what=what, timings=timings, fill=fill,
                              steep=steep, far_gain=far_gain, extra=extra)
    t0 = time.perf_counter()
    # numbers in [0, 1] (NaN: 0), checked on the bins, so the points' scores need no check
    out = [backproject(_in_unit_range(p), im, fill=0.0) for p, im in zip(probs, imgs)]
    if timings is not None:
        timings["backproject"] = (time.perf_counter() - t0) * 1e3
    return out


def ground_bins(engine, clouds: Sequence, *, columns: int, n_rings: int,
                sensor: str | SensorProfile, height_norm: float = 3.0,
                what: str = "the weights", timings: dict | None = None,
                fill: str = "ring", steep: tuple[float, float] | None = None,
                far_gain: float = 0.0, extra: Sequence[str] = ()
                ) -> tuple[list[np.ndarray], list[RangeImage]]:
    """What :func:`ground_scores` back-projects: each cloud's bin probabilities (float32
    (R, C), with the far gain and the veto; not yet checked to lie in [0, 1]: a NaN or a
    value outside may remain, which :func:`refine_bins` and :func:`ground_scores` make 0 or
    clip) and its range image. The parameters are :func:`ground_scores`'; ``timings``
    receives ``encode`` / ``infer`` / ``calibrate``."""
    import time

    if not len(clouds):
        return [], []
    t0 = time.perf_counter()
    imgs = [encode_frame(c, columns=columns, n_rings=n_rings, sensor=sensor,
                         height_norm=height_norm, what=what, fill=fill, extra=extra)
            for c in clouds]
    t1 = time.perf_counter()
    # one frame: its image as a batch of one (a view, not a copy)
    probs = engine(imgs[0].data[None] if len(imgs) == 1 else np.stack([im.data for im in imgs]))
    t2 = time.perf_counter()
    # the veto reads every bin's range: taken once, for the far gain too
    dists = [bin_ranges(im) if steep is not None else None for im in imgs]
    if far_gain:
        probs = [far_boost(p, im, far_gain, d) for p, im, d in zip(probs, imgs, dists)]
    if steep is not None:   # the veto written into the bins by the steep bins' kernel
        probs = [_vetoed(p, im, *steep, d) for p, im, d in zip(probs, imgs, dists)]
    else:
        probs = list(probs)
    if timings is not None:
        timings.update(encode=(t1 - t0) * 1e3, infer=(t2 - t1) * 1e3,
                       calibrate=(time.perf_counter() - t2) * 1e3)
    return probs, imgs
