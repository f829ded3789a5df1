"""Private numba kernels: pure functions over contiguous arrays.

Wrappers in the public modules validate and cast inputs (float32 xyz, int32 rings, ...) before
calling a kernel, so every kernel compiles once per signature and is cached on disk
(``NUMBA_CACHE_DIR``). Kernels never index out of bounds: every index they write through is
range-checked inside the kernel.

Call sites get their kernels through :func:`kernels`: the compiled-ahead library of
:mod:`.aot` (``pcground warmup --aot``) where one is current for this CPU and these sources,
else numba's JIT dispatchers.

numba's cache keeps a kernel's machine code, not the implementations of the numpy functions and
builtins it calls: a process that compiles a kernel compiles those as well, once per argument
types (20-170 ms each). The kernels of the default method's first call therefore allocate with
a 1-D ``np.empty`` of an explicit dtype (``.reshape`` for 2-D, ``a[:] = 0`` for zeros), write
minima / maxima out as comparisons and truncate with ``np.int64(x)``: no ``np.zeros`` /
``np.full`` / ``np.argmax``, no ``min`` / ``max`` / ``int``, no ``**`` (numba's integer power);
and no kernel there asks numba to inline it (``inline="always"`` types and lowers the callee
again inside every caller, while LLVM inlines small callees anyway).
``tests/_kernels/test_first_compile.py`` checks the source.
"""

import os as _os
import sys as _sys

if "numba" not in _sys.modules and not _os.environ.get("NUMBA_CACHE_DIR"):
    # Compiled kernels are cached per user (an installed package's folder is often read-only,
    # and then every process would compile again): $XDG_CACHE_HOME/pcground/numba, else
    # ~/.cache/pcground/numba. Set NUMBA_CACHE_DIR to choose another folder.
    _base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    _dir = _os.path.join(_base, "pcground", "numba")
    try:
        _os.makedirs(_dir, exist_ok=True)
        if _os.access(_dir, _os.W_OK):
            _os.environ["NUMBA_CACHE_DIR"] = _dir
    except OSError:  # pragma: no cover - no writable home: numba's own default
        pass


def _aot():
    """:mod:`pcground._kernels.aot`, imported on the first kernel lookup and kept (every
    kernel call of the pipeline looks one up: no import statement per lookup)."""
    mod = _aot_module[0]
    if mod is None:
        from . import aot as mod

        _aot_module[0] = mod
    return mod


def kernels(module: str, *names: str):
    """The kernels ``names`` of ``pcground._kernels.<module>``, compiled ahead where a library
    for this CPU and these sources exists, else numba's JIT (:mod:`pcground._kernels.aot`)."""
    return _aot().kernels(module, *names)


def kernel_or_form(module: str, name: str):
    """The kernel ``name`` of ``pcground._kernels.<module>`` (:func:`kernels`), or, while a
    kernel helper process compiles it and this process does not hold it yet, its numpy form
    (:mod:`pcground._numpy_forms`: the same results, nothing compiled here;
    :func:`pcground._kernels.aot.helper_compiles`). For the kernels of
    :data:`pcground._kernels.prewarm.DEFERRED`."""
    if _aot().helper_compiles(module, name):
        from .. import _numpy_forms

        if not (name in _numpy_forms.SCALAR_LIBM and _svml()):
            return getattr(_numpy_forms, name)
    return kernels(module, name)


def _svml() -> bool:
    """Whether numba uses Intel's SVML for vectorised math functions."""
    from numba.core import config

    return bool(getattr(config, "USING_SVML", False))


_aot_module: list = [None]
