"""The method registry, the segmenter base class, the result type and the top-level API.

Methods are registered under the ``pcground.methods`` entry-point group (see ``setup.cfg``);
an entry point names a :class:`GroundSegmenter` subclass. Third-party packages plug in the same
way. :func:`register_method` adds one at run time (e.g. in a test or a notebook).

``segment_ground(cloud, method, **params)`` is exactly
``make_segmenter(method, **params).segment(cloud)``; keep the segmenter when you process a
stream of frames (weights, compiled kernels and adaptive state live in it).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, ClassVar

import numpy as np

from .cloud import Cloud, as_cloud, input_kind

__all__ = [
    "GroundResult", "GroundSegmenter", "MethodConfig", "segment_ground", "make_segmenter",
    "list_methods", "register_method", "get_method", "DEFAULT_METHOD_PREFERENCE",
    "default_method",
]

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "pcground.methods"

#: ``segment_ground``'s default is the first of these that is registered: the paper's CNN
#: once its weights ship, else the strongest classical baseline available.
DEFAULT_METHOD_PREFERENCE = ("cnn", "polar_grid", "mrf", "ring_breakpoint", "range_diff", "height")

#: Built-in methods by import path: used when the package runs from a source tree whose
#: entry points are not installed. Entry points of installed distributions take precedence.
_BUILTIN_METHODS = {
    "cnn": "pcground.cnn.segmenter:CNNSegmenter",
    "height": "baselines.height:HeightSegmenter",
    "polar_grid": "baselines.polar_grid:PolarGridSegmenter",
    "ring_breakpoint": "baselines.ring_breakpoint:RingBreakpointSegmenter",
    "range_diff": "baselines.range_diff:RangeDiffSegmenter",
    "mrf": "baselines.mrf:MRFSegmenter",
}

_registry: dict[str, Any] = {}
_loaded = False


@dataclass(frozen=True)
class MethodConfig:
    """Base of every method's frozen configuration dataclass.

    Subclasses declare their fields with defaults and units in the docstring, and validate in
    ``__post_init__`` (call :meth:`_check_positive` and friends).
    """

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict view (JSON-friendly)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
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
        Effective configuration.
    timings : dict of str to float
        Milliseconds per stage; ``"total"`` always present.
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
        of point cloud, a :class:`~pcground.Cloud` gives a Cloud.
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

    def __init__(self, config: MethodConfig | None = None, **params: Any) -> None:
        if config is not None and params:
            raise ValueError("pass either a config object or keyword parameters, not both")
        self.config = config if config is not None else make_config(self.Config, params, self.name)

    @property
    def params(self) -> dict[str, Any]:
        """Effective configuration as a dict."""
        return self.config.to_dict()

    def segment(self, cloud: Any) -> GroundResult:
        """Segment one cloud.

        Parameters
        ----------
        cloud : anything :func:`pcground.as_cloud` accepts

        Returns
        -------
        GroundResult
        """
        t0 = time.perf_counter()
        c = as_cloud(cloud)
        n = len(c)
        mask = np.zeros(n, dtype=bool)
        score = np.zeros(n, dtype=np.float32)
        timings: dict[str, float] = {}
        valid = c.valid
        n_valid = int(np.count_nonzero(valid))
        if n_valid:
            sub = c if n_valid == n else c.subset(valid)
            s, m = self._segment(sub, timings)
            s = np.asarray(s, dtype=np.float32)
            m = np.asarray(m, dtype=bool)
            if s.shape != (n_valid,) or m.shape != (n_valid,):
                raise RuntimeError(f"method {self.name!r} returned outputs of the wrong shape")
            if not (s.min() >= 0.0 and s.max() <= 1.0):  # also catches NaN
                s = np.clip(np.nan_to_num(s, nan=0.0), 0.0, 1.0)
            if n_valid == n:
                score, mask = s, m
            else:
                score[valid] = s
                mask[valid] = m
        valid = np.array(valid, dtype=bool)
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return GroundResult(mask, score, valid, self.name, self.params, timings)

    def _segment(self, cloud: Cloud, timings: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{type(self).__name__}({args})"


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


def _load_entry_points() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for name, target in _BUILTIN_METHODS.items():
        _registry.setdefault(name, target)
    from .peers import available_peers

    for name, target in available_peers().items():  # only those whose package is installed
        _registry.setdefault(name, target)
    try:
        eps = metadata.entry_points(group=ENTRY_POINT_GROUP)
    except TypeError:  # pragma: no cover - Python < 3.10
        eps = metadata.entry_points().get(ENTRY_POINT_GROUP, [])
    for ep in eps:
        _registry[ep.name] = ep


def register_method(name: str, factory: type[GroundSegmenter] | str | Callable) -> None:
    """Register a method under ``name`` (a segmenter class or ``"module:attr"``)."""
    if not isinstance(name, str) or not name:
        raise ValueError("method name must be a non-empty string")
    _load_entry_points()
    _registry[name] = factory


def list_methods() -> list[str]:
    """Names of the registered methods, sorted. Loads no method module."""
    _load_entry_points()
    return sorted(_registry)


def get_method(name: str) -> type[GroundSegmenter]:
    """Return the segmenter class registered under ``name``.

    Raises
    ------
    ValueError
        Unknown name; the message lists the registered methods.
    """
    _load_entry_points()
    if name not in _registry:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(list_methods())}")
    target = _registry[name]
    if isinstance(target, str):
        import importlib

        module, _, attr = target.partition(":")
        target = getattr(importlib.import_module(module), attr)
    elif isinstance(target, metadata.EntryPoint):
        target = target.load()
    _registry[name] = target
    return target


def default_method() -> str:
    """The method ``segment_ground`` uses when none is named (see
    :data:`DEFAULT_METHOD_PREFERENCE`)."""
    names = set(list_methods())
    for m in DEFAULT_METHOD_PREFERENCE:
        if m in names:
            return m
    return sorted(names)[0]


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
    cls = get_method(method or default_method())
    return cls(**params)


def segment_ground(cloud: Any, method: str | None = None, **params: Any) -> GroundResult:
    """Label every point of ``cloud`` ground / not ground.

    Parameters
    ----------
    cloud : array_like, structured array, open3d PointCloud (legacy or tensor) or Cloud
        See :func:`pcground.as_cloud`.
    method : str, optional
        Registered method; default :func:`default_method` (the CNN once it ships).
    **params
        Method configuration, e.g. ``sensor_height=1.73``.

    Returns
    -------
    GroundResult
        ``mask``/``score``/``valid`` in input order.
    """
    return make_segmenter(method, **params).segment(cloud)
