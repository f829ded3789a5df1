"""The method registry: the one table of built-in methods and peers, plus plug-ins.

:data:`BUILTIN_METHODS` names every method that ships with pcground -- the paper's CNN, the
classical baselines and the wrappers of peer packages -- by import path, with the package a
peer needs. Nothing here imports a method module until :func:`get_method` is asked for one,
so listing methods stays light (``find_spec`` checks a peer's package without importing it).

Third-party packages add methods through the ``pcground.methods`` entry-point group (an entry
point names a :class:`~pcground.GroundSegmenter` subclass); :func:`register_method` adds one
at run time. A plug-in cannot replace a built-in name (it is ignored with a warning).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from importlib import metadata
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:  # pragma: no cover
    from .methods import GroundSegmenter

__all__ = ["BUILTIN_METHODS", "ENTRY_POINT_GROUP", "DEFAULT_METHOD_PREFERENCE", "Builtin",
           "register_method", "list_methods", "get_method", "default_method",
           "method_parameters", "applicable_params"]

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "pcground.methods"


class Builtin(NamedTuple):
    """A built-in method: ``target`` ``"module:Class"``; ``requires`` the top-level package
    that must be importable for it to be registered (None: always)."""

    target: str
    requires: str | None = None


#: Every method that ships with pcground.
BUILTIN_METHODS: dict[str, Builtin] = {
    "cnn": Builtin("pcground.cnn.segmenter:CNNSegmenter"),
    "height": Builtin("baselines.height:HeightSegmenter"),
    "polar_grid": Builtin("baselines.polar_grid:PolarGridSegmenter"),
    "ring_breakpoint": Builtin("baselines.ring_breakpoint:RingBreakpointSegmenter"),
    "range_diff": Builtin("baselines.range_diff:RangeDiffSegmenter"),
    "mrf": Builtin("baselines.mrf:MRFSegmenter"),
    "patchworkpp": Builtin("pcground.peers:PatchworkppSegmenter", "pypatchworkpp"),
    "patchwork": Builtin("pcground.peers:PatchworkSegmenter", "pypatchworkpp"),
    "linefit": Builtin("pcground.peers:LinefitSegmenter", "linefit"),
    "ransac": Builtin("pcground.peers:RansacSegmenter"),
}

#: ``segment_ground``'s default is the first of these that is registered: the paper's CNN,
#: else the strongest classical baseline available.
DEFAULT_METHOD_PREFERENCE = ("cnn", "polar_grid", "mrf", "ring_breakpoint", "range_diff", "height")

_registry: dict[str, Any] = {}
_loaded = False
_lock = threading.RLock()


def _available(requires: str | None) -> bool:
    if requires is None:
        return True
    try:
        return importlib.util.find_spec(requires) is not None
    except (ImportError, ValueError):  # pragma: no cover - broken installs
        return False


def _load() -> None:
    global _loaded
    with _lock:
        if _loaded:
            return
        for name, b in BUILTIN_METHODS.items():
            if _available(b.requires):
                _registry.setdefault(name, b.target)
        try:
            eps = metadata.entry_points(group=ENTRY_POINT_GROUP)
        except TypeError:  # pragma: no cover - Python < 3.10
            eps = metadata.entry_points().get(ENTRY_POINT_GROUP, [])
        for ep in eps:
            if ep.name in BUILTIN_METHODS:
                if ep.value != BUILTIN_METHODS[ep.name].target:
                    log.warning("entry point %s = %s ignored: %r is a built-in method",
                                ep.name, ep.value, ep.name)
                continue
            _registry.setdefault(ep.name, ep)
        _loaded = True


def register_method(name: str, factory: type[GroundSegmenter] | str | Callable) -> None:
    """Register a method under ``name`` (a segmenter class or ``"module:attr"``); replaces an
    earlier registration of the same name."""
    if not isinstance(name, str) or not name:
        raise ValueError("method name must be a non-empty string")
    _load()
    with _lock:
        _registry[name] = factory


def list_methods() -> list[str]:
    """Names of the registered methods, sorted. Imports no method module."""
    _load()
    return sorted(_registry)


def get_method(name: str) -> type[GroundSegmenter]:
    """Return the segmenter class registered under ``name`` (importing its module).

    Raises
    ------
    ValueError
        Unknown name; the message lists the registered methods.
    """
    _load()
    if not isinstance(name, str) or name not in _registry:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(list_methods())}")
    target = _registry[name]
    if isinstance(target, str):
        module, _, attr = target.partition(":")
        target = getattr(importlib.import_module(module), attr)
    elif isinstance(target, metadata.EntryPoint):
        target = target.load()
    with _lock:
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


def method_parameters(name: str) -> tuple[str, ...]:
    """The configuration fields of method ``name``, in declaration order."""
    return tuple(f.name for f in dataclasses.fields(get_method(name).Config))


def applicable_params(name: str, params: Mapping[str, Any] | Iterable[tuple[str, Any]],
                      ) -> dict[str, Any]:
    """The subset of ``params`` that method ``name`` takes, leaving out None values.

    Used to pass shared settings (``sensor``, ``sensor_height`` ...) to every method of a
    comparison or a labeller without naming each method's fields.
    """
    fields = set(method_parameters(name))
    items = params.items() if isinstance(params, Mapping) else params
    return {k: v for k, v in items if k in fields and v is not None}
