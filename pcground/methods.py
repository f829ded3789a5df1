"""The segmenter base class, the result type and the top-level API.

``segment_ground(cloud, method, **params)`` is ``make_segmenter(method, **params).segment(
cloud)``, with the segmenters it builds kept in a small cache (keyed by method and
parameters, thread-safe), so a loop of ``segment_ground`` calls loads the CNN's weights once.
Keep the segmenter yourself when you process a stream of frames (weights, compiled kernels
and adaptive state live in it). The method table is :mod:`pcground.registry`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from . import runtime
from .cloud import Cloud, as_cloud, input_kind
from .registry import (
    DEFAULT_METHOD_PREFERENCE,
    ENTRY_POINT_GROUP,
    default_method,
    get_method,
    list_methods,
    register_method,
)

__all__ = [
    "GroundResult", "GroundSegmenter", "MethodConfig", "segment_ground", "make_segmenter",
    "list_methods", "register_method", "get_method", "DEFAULT_METHOD_PREFERENCE",
    "default_method", "ENTRY_POINT_GROUP", "clear_segmenter_cache", "SEGMENTER_CACHE_SIZE",
]

log = logging.getLogger(__name__)

#: The key of a method's ``info`` (:meth:`GroundSegmenter._segment`) that says its scores are
#: numbers in [0, 1] already; popped, never in a result's params.
SCORES_IN_RANGE = "_scores_in_range"

#: Segmenters ``segment_ground`` keeps (least recently used dropped first).
SEGMENTER_CACHE_SIZE = 8


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    """The field names of the dataclass ``cls``, in order (``dataclasses.fields`` builds its
    tuple on every call: a result's params are read once per frame)."""
    return tuple(f.name for f in dataclasses.fields(cls))


@dataclass(frozen=True)
class MethodConfig:
    """Base of every method's frozen configuration dataclass.

    Subclasses declare their fields with defaults and units in the docstring, and validate in
    ``__post_init__`` (call :meth:`_check_positive` and friends).
    """

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict view (JSON-friendly): a new dict (and new lists for tuples) each call."""
        out = {}
        for name in _field_names(type(self)):
            v = getattr(self, name)
            out[name] = list(v) if isinstance(v, tuple) else v
        return out

    def _check(self, name: str, ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"{type(self).__name__}.{name} = {getattr(self, name)!r}: {what}")

    def _check_positive(self, *names: str, allow_zero: bool = False) -> None:
        for n in names:
            v = getattr(self, n)
            good = isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
            good = good and (v >= 0 if allow_zero else v > 0)
            self._check(n, good, "must be a finite number " + (">= 0" if allow_zero else "> 0"))

    def _check_finite(self, *names: str) -> None:
        for n in names:
            v = getattr(self, n)
            good = isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
            self._check(n, good, "must be a finite number")


@dataclass
class GroundResult:
    """Per-point ground segmentation of one cloud, in the caller's point order.

    Attributes
    ----------
    mask : ndarray, bool, (N,)
        True for ground points.
    score : ndarray, float32, (N,)
        Ground confidence in [0, 1]; ``mask`` is the method's decision on it (see each method's
        notes for what the score is). Invalid points have score 0.
    valid : ndarray, bool, (N,)
        Points that were finite and could be processed; invalid points are never ground.
    method : str
        Registered method name.
    params : dict
        Effective configuration; methods that detect the sensor add ``"detected"``: what was
        used for this frame (profile, optical centre, sensor height, roll, pitch, intensity
        scale) and where each came from (``"given"`` or how it was detected).
    timings : dict of str to float
        Milliseconds per stage; ``"total"`` always present (the whole call, the input's
        reading and conversion included). Methods add their own stages, e.g. ``"input"``
        (:func:`pcground.as_cloud`, and reading a file given as a path), ``"detect"`` (the
        sensor detection) and, for ``cnn``, ``"encode"``, ``"infer"``, ``"calibrate"`` (the
        far-range calibration and the vertical-surface veto on the bins), ``"backproject"``
        and ``"refine"`` (the per-point refinement); where the refinement is on, the points'
        back-projection runs in its kernel and ``"refine"`` includes it (no
        ``"backproject"`` stage).
    """

    mask: np.ndarray
    score: np.ndarray
    valid: np.ndarray
    method: str
    params: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.mask.shape[0])

    @property
    def ground_indices(self) -> np.ndarray:
        """int64 indices of ground points, ascending."""
        return np.flatnonzero(self.mask).astype(np.int64)

    @property
    def nonground_indices(self) -> np.ndarray:
        """int64 indices of non-ground points (invalid ones included), ascending."""
        return np.flatnonzero(~self.mask).astype(np.int64)

    @property
    def n_ground(self) -> int:
        """Number of ground points."""
        return int(self.mask.sum())

    def select(self, cloud: Any, invert: bool = False) -> Any:
        """Return the ground (or, with ``invert``, the non-ground) points of ``cloud``.

        The result has the caller's type: numpy arrays (plain or structured) give rows,
        ``open3d.geometry.PointCloud`` and ``open3d.t.geometry.PointCloud`` give the same kind
        of point cloud, a :class:`~pcground.Cloud` gives a Cloud, an array of another library
        (a torch tensor) its own rows.
        """
        keep = ~self.mask if invert else self.mask
        kind = input_kind(cloud)
        n = len(self)
        if kind == "cloud":
            self._check_len(len(cloud), n)
            return cloud.subset(keep)
        if kind in ("numpy", "structured"):
            self._check_len(cloud.shape[0], n)
            return cloud[keep]
        if kind == "array_like":  # a torch tensor, a JAX array: its own boolean indexing
            self._check_len(int(cloud.shape[0]), n)
            return cloud[keep]
        if kind == "o3d_legacy":
            self._check_len(len(cloud.points), n)
            return cloud.select_by_index(np.flatnonzero(keep).tolist())
        if kind == "o3d_tensor":
            import open3d as o3d

            self._check_len(cloud.point.positions.shape[0], n)
            return cloud.select_by_mask(o3d.core.Tensor(keep))
        raise TypeError(f"cannot select from a {type(cloud).__name__}")

    @staticmethod
    def _check_len(got: int, n: int) -> None:
        if got != n:
            raise ValueError(f"cloud has {got} points but the result has {n}")

    def summary(self) -> str:
        """One line: method, points, ground share, time."""
        share = self.n_ground / max(1, len(self))
        return (f"{self.method}: {len(self)} points, {self.n_ground} ground ({share:.1%}), "
                f"{self.timings.get('total', float('nan')):.1f} ms")


class GroundSegmenter:
    """Base class of every method.

    Subclasses set ``name`` and ``Config`` (a frozen :class:`MethodConfig` dataclass) and
    implement :meth:`_segment`, which receives a cloud of **valid points only** (in input
    order) and returns the per-point score in [0, 1] and the ground mask. The base class does
    input conversion, invalid points, empty clouds, timing and result assembly.
    """

    name: ClassVar[str] = ""
    Config: ClassVar[type[MethodConfig]] = MethodConfig
    #: Whether the method reads intensity (otherwise (N, 3) and (N, 4) input give one mask).
    uses_intensity: ClassVar[bool] = False
    #: Whether two runs on the same input give the same result bit for bit (False only for
    #: wrapped peers with a known race; their notes say why).
    deterministic: ClassVar[bool] = True
    #: Whether :meth:`segment` resolves the sensor (:func:`pcground.autodetect.detect_setup`,
    #: on the whole cloud so scan / firing order and organised rows are kept) before
    #: ``_segment``; the result reaches ``_segment`` as ``cloud.meta["_setup"]``.
    detects_sensor: ClassVar[bool] = False
    #: Whether the detected setup must carry rings for every point.
    needs_rings: ClassVar[bool] = False
    #: Whether the sensor found on one frame is kept for the next ones, verified on each
    #: (:class:`pcground.autodetect.SetupTracker`; set False on an instance to detect every
    #: frame in full).
    track_setup: bool = True

    def __init__(self, config: MethodConfig | None = None, **params: Any) -> None:
        if config is not None and params:
            raise ValueError("pass either a config object or keyword parameters, not both")
        self.config = config if config is not None else make_config(self.Config, params, self.name)
        from .runtime import tune_malloc

        tune_malloc()  # once per process: reuse freed blocks (pcground.runtime.tune_malloc)

    @property
    def params(self) -> dict[str, Any]:
        """Effective configuration as a dict."""
        return self.config.to_dict()

    def segment(self, cloud: Any) -> GroundResult:
        """Segment one cloud.

        Parameters
        ----------
        cloud : anything :func:`pcground.as_cloud` accepts, or a file path
            A path is read with :func:`pcground.io.read_cloud` (any supported format).

        Returns
        -------
        GroundResult
        """
        # whether the frame comes after an idle gap (a stream's): where the other cores are
        # asleep, its steps needed soon stay on this thread (runtime.frame_begins)
        runtime.frame_begins()
        try:
            return self._segment_frame(cloud)
        finally:
            runtime.frame_ends()

    def _segment_frame(self, cloud: Any) -> GroundResult:
        t0 = time.perf_counter()
        if isinstance(cloud, (str, os.PathLike)):  # a file: read it (any format of pcground.io)
            from .io import read_cloud

            cloud = read_cloud(cloud)
        # a raw KITTI-style array: the detection's ground-plane fit starts on a helper thread
        # now, beside the input's copy (autodetect.start_plane_fit)
        plane = self._early_plane(cloud)
        c = as_cloud(cloud)
        timings: dict[str, float] = {"input": (time.perf_counter() - t0) * 1e3}
        n = len(c)
        valid = c.valid
        n_valid = c.n_valid
        info: dict[str, Any] = {}
        if n_valid < n or not n:   # the invalid points: score 0, not ground
            mask = np.zeros(n, dtype=bool)
            score = np.zeros(n, dtype=np.float32)
        if n_valid:
            sub = c if n_valid == n else c.subset(valid)
            if self.detects_sensor:
                sub = self._with_setup(c, sub, valid, n_valid, timings, plane)
            out = self._segment(sub, timings)
            if len(out) == 3:
                s, m, info = out
            else:
                s, m = out
            # a method that computed its scores from values it checked itself says so
            # (SCORES_IN_RANGE), e.g. the CNN from its bins' probabilities: no pass here
            in_range = SCORES_IN_RANGE in info and bool(info.pop(SCORES_IN_RANGE))
            s = np.asarray(s, dtype=np.float32)
            m = np.asarray(m, dtype=bool)
            if s.shape != (n_valid,) or m.shape != (n_valid,):
                raise RuntimeError(f"method {self.name!r} returned outputs of the wrong shape")
            if not (in_range or (s.min() >= 0.0 and s.max() <= 1.0)):  # also catches NaN
                s = np.clip(np.nan_to_num(s, nan=0.0), 0.0, 1.0)
            if n_valid == n:
                score, mask = s, m
            else:
                score[valid] = s
                mask[valid] = m
        valid = np.array(valid, dtype=bool)
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return GroundResult(mask, score, valid, self.name, {**self.params, **info}, timings)

    def _detect_kwargs(self) -> dict[str, Any]:
        """The given sensor fields of the config (``sensor``, ``sensor_height``, ``roll_deg``,
        ``pitch_deg``) for :func:`pcground.autodetect.detect_setup`."""
        return {k: getattr(self.config, k, None)
                for k in ("sensor", "sensor_height", "roll_deg", "pitch_deg")}

    def _early_plane(self, cloud: Any) -> Any:
        """The detection's ground-plane fit started from the raw array ``cloud``
        (:func:`pcground.autodetect.start_plane_fit`) where this method detects the mounting
        (not every one of sensor_height, roll_deg and pitch_deg given), from this
        segmenter's second frame on (a first call compiles no kernel for it); else None."""
        if not (self.detects_sensor and isinstance(cloud, np.ndarray)):
            return None
        if not self.__dict__.get("_segmented"):
            self.__dict__["_segmented"] = True
            return None
        from .autodetect import _needs_plane, start_plane_fit

        kw = self._detect_kwargs()
        if not _needs_plane(kw["sensor_height"], kw["roll_deg"], kw["pitch_deg"]):
            return None
        return start_plane_fit(cloud)

    def _with_setup(self, c: Cloud, sub: Cloud, valid: np.ndarray, n_valid: int,
                    timings: dict[str, float], plane: Any = None) -> Cloud:
        from .autodetect import detect_setup

        t0 = time.perf_counter()
        beside: dict[str, Any] = {}
        started = False

        def start() -> None:
            nonlocal started
            if not started:
                started = True
                beside.update(self._beside_detection(sub))

        kw = self._detect_kwargs()
        setup = detect_setup(c, kw.pop("sensor", None), need_rings=self.needs_rings,
                             tracker=self.setup_tracker, then=start, plane=plane, **kw)
        start()   # where the detection had nothing to detect
        if n_valid != len(c):
            setup = setup.subset(valid)
        timings["detect"] = (time.perf_counter() - t0) * 1e3
        return Cloud(sub.xyz, sub.attrs, sub.valid, {**sub.meta, **beside, "_setup": setup})

    def _beside_detection(self, sub: Cloud) -> dict[str, Any]:
        """Work on the valid points ``sub`` alone that a method starts on a helper thread
        during the sensor detection, behind its ground-plane fit
        (:func:`pcground.runtime.queue_beside` jobs), as private ``meta`` entries of the
        cloud that :meth:`_segment` receives; none by default."""
        return {}

    @property
    def setup_tracker(self):
        """The :class:`pcground.autodetect.SetupTracker` of this segmenter's frames (None when
        ``track_setup`` is False)."""
        if not self.track_setup:
            return None
        tr = self.__dict__.get("_setup_tracker")
        if tr is None:
            from .autodetect import SetupTracker

            tr = self.__dict__.setdefault("_setup_tracker", SetupTracker())
        return tr

    def _segment(self, cloud: Cloud, timings: dict[str, float]) -> tuple:
        """(score, mask) or (score, mask, info) for a cloud of valid points; ``info`` (e.g.
        ``{"detected": ...}``, what was detected for this frame) joins the result's params,
        except the private key :data:`SCORES_IN_RANGE`: True where every score is known to
        be a number in [0, 1] (else :meth:`segment` checks them and brings NaN to 0 and the
        rest into [0, 1])."""
        raise NotImplementedError

    @property
    def cacheable(self) -> bool:
        """Whether ``segment_ground`` may keep this segmenter for later calls: True unless it
        carries state from frame to frame (e.g. Patchwork++ with ``sequence=True``)."""
        return True

    def __reduce__(self):
        # Pickle the configuration, not the loaded state (weights, sessions, compiled
        # kernels): a worker process rebuilds the segmenter from it.
        return (_rebuild_segmenter, (type(self), self.config))

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{type(self).__name__}({args})"


def _rebuild_segmenter(cls: type[GroundSegmenter], config: MethodConfig) -> GroundSegmenter:
    return cls(config)


def make_config(cls: type[MethodConfig], params: dict[str, Any], method: str = "") -> MethodConfig:
    """Build a method config, rejecting unknown parameters with the list of valid ones."""
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {', '.join(unknown)} for method {method or cls.__name__!r}; "
            f"valid parameters: {', '.join(names) or 'none'}"
        )
    return cls(**params)


def make_segmenter(method: str | None = None, **params: Any) -> GroundSegmenter:
    """Create a segmenter.

    Parameters
    ----------
    method : str, optional
        Registered method name (see :func:`list_methods`); default :func:`default_method`.
    **params
        The method's configuration fields.

    Raises
    ------
    ValueError
        Unknown method or parameter, or an invalid parameter value.
    """
    name = method or default_method()
    cls = get_method(name)
    # with neither compiled-ahead kernels nor numba's cache, a helper process compiles the
    # method's kernels from the far end of its path while this one compiles from the front
    from ._kernels.prewarm import start

    start(name)
    return cls(**params)




class _SegmenterCache:
    """A bounded LRU of segmenters keyed by method and parameters, safe across threads.

    A segmenter in use by one thread is never handed to another at the same time: a second
    thread asking for the same key meanwhile gets a fresh, uncached segmenter.
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[str, tuple[GroundSegmenter, threading.Lock]] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    @staticmethod
    def key(method: str, params: dict[str, Any]) -> str | None:
        try:
            return json.dumps([method, params], sort_keys=True, allow_nan=True)
        except (TypeError, ValueError):
            return None  # parameters that are not plain values: do not cache

    def segment(self, method: str, params: dict[str, Any], cloud: Any) -> GroundResult:
        key = self.key(method, params)
        if key is None or self.size <= 0:
            return make_segmenter(method, **params).segment(cloud)
        with self._lock:
            entry = self._items.get(key)
            if entry is not None:
                self._items.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
        if entry is None:
            seg = make_segmenter(method, **params)
            if not seg.cacheable:
                return seg.segment(cloud)
            entry = (seg, threading.Lock())
            with self._lock:
                entry = self._items.setdefault(key, entry)
                self._items.move_to_end(key)
                while len(self._items) > self.size:
                    self._items.popitem(last=False)
        seg, busy = entry
        if not busy.acquire(blocking=False):  # in use by another thread right now
            return make_segmenter(method, **params).segment(cloud)
        try:
            return seg.segment(cloud)
        finally:
            busy.release()

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self.hits = self.misses = 0


_cache = _SegmenterCache(SEGMENTER_CACHE_SIZE)


def clear_segmenter_cache() -> None:
    """Forget the segmenters :func:`segment_ground` keeps (e.g. after replacing a weights
    file on disk)."""
    _cache.clear()


def segment_ground(cloud: Any, method: str | None = None, **params: Any) -> GroundResult:
    """Label every point of ``cloud`` ground / not ground.

    Parameters
    ----------
    cloud : array_like, structured array, open3d PointCloud (legacy or tensor) or Cloud
        See :func:`pcground.as_cloud`.
    method : str, optional
        Registered method; default :func:`default_method` (the CNN).
    **params
        Method configuration, e.g. ``sensor_height=1.73``.

    Returns
    -------
    GroundResult
        ``mask``/``score``/``valid`` in input order.

    Notes
    -----
    The same as ``make_segmenter(method, **params).segment(cloud)``, except that the
    segmenter is kept for the next call with the same method and parameters (at most
    :data:`SEGMENTER_CACHE_SIZE` of them; :func:`clear_segmenter_cache` forgets them).
    Segmenters with frame-to-frame state (``cacheable`` False) are never kept.
    """
    return _cache.segment(method or default_method(), params, cloud)
