"""Ahead-of-time compiled kernels: a first call without numba's compiler.

A fresh process pays for every numba kernel it calls: typing and LLVM lowering on a cold cache
(~10 s for the CNN's pipeline), importing numba and loading the cache on a warm one (~0.7 s).
:func:`build` compiles the kernels once, at install time (``pcground warmup --aot``,
:func:`pcground.warmup.compile_ahead`), into a
plain extension module with numba's ``pycc``; :func:`kernels` hands out callables that run the
compiled code when a call's argument types are exactly those of a compiled signature, and the
numba JIT otherwise. numba is imported only on such a miss.

The compiled library is used only where it is known to be the current code for this CPU; it is
ignored (logged) when

* its record names other kernel sources than the installed ones (a sha-256 over every module
  in ``pcground/_kernels/``), another Python or NumPy version;
* it was compiled for the host CPU and this CPU's instruction-set flags differ (a library
  copied to another machine), or ``NUMBA_CPU_NAME`` names another target (each target has its
  own library: ``pcground warmup --aot`` with ``NUMBA_CPU_NAME=haswell`` builds the AVX2 one);
* ``PCGROUND_AOT=0`` is set.

pycc's entry points do not check their arguments (a float64 array given for float32 would be
read as float32), so the guard here is the only gate: arrays must match dtype (native byte
order), dimensions, alignment and layout (``C`` unless compiled for any layout) and may be
read-only only where the signature allows it; Python ``int`` / ``float`` / ``bool`` and NumPy
scalars match int64 / float64 / bool / their own dtype. Everything else goes to the JIT.
The compiled functions release the GIL, like the ``nogil`` JIT kernels.

Folder: ``PCGROUND_AOT_DIR``, else ``$XDG_CACHE_HOME/pcground/aot`` (``~/.cache/pcground/aot``).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import importlib.machinery
import importlib.util
import json
import logging
import os
import sys
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["kernels", "ready", "helper_compiles", "kernels_compiled", "build", "status", "reset",
           "jit_only", "aot_dir", "FORMAT"]

#: Version of the record written beside a compiled library.
FORMAT = 1

_KERNEL_DIR = Path(__file__).resolve().parent
#: Kernel modules whose functions :func:`build` compiles (every public kernel they define).
KERNEL_MODULES = ("cloud", "encoding", "flood", "grid", "lzf", "mount", "raycast", "refine",
                  "rings")

_DTYPES = {np.dtype(c): c for c in ("f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4",
                                      "u8", "b1")}


def aot_dir() -> Path:
    """The folder that holds the compiled libraries (see the module docstring)."""
    d = os.environ.get("PCGROUND_AOT_DIR")
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "pcground" / "aot"


def _target() -> str:
    """``NUMBA_CPU_NAME``, else ``host``: read once (every kernel call asks), again after
    :func:`reset`."""
    t = _target_seen[0]
    if t is None:
        t = _target_seen[0] = os.environ.get("NUMBA_CPU_NAME") or "host"
    return t


_target_seen: list[str | None] = [None]


def _module_name(target: str) -> str:
    safe = "".join(ch if ch.isalnum() else "_" for ch in target)
    return f"_pcground_kernels_{safe}"


def source_digest() -> str:
    """sha-256 over the kernel modules' source (what a compiled library must have been built
    from)."""
    h = hashlib.sha256()
    for name in KERNEL_MODULES:
        h.update(name.encode())
        h.update((_KERNEL_DIR / f"{name}.py").read_bytes())
    return h.hexdigest()


def _cpu_flags() -> list[str] | None:
    """This CPU's instruction-set flags (Linux ``/proc/cpuinfo``), None where unknown."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return sorted(set(line.split(":", 1)[1].split()))
    except OSError:
        return None
    return None


def _environment() -> dict:
    return {"python": sys.version.split()[0], "numpy": np.__version__,
            "platform": sys.platform, "sources": source_digest()}


# --------------------------------------------------------------------------------- loading
_lock = threading.Lock()
#: Why no library is used where none was meant to be: the JIT's ordinary state, not a warning.
_OFF = "PCGROUND_AOT=0"
_NONE = "no compiled library in"
_state: dict[str, Any] = {}


def _load() -> tuple[Any, dict, str]:
    """(module or None, record, reason) for the current target, computed once per process."""
    with _lock:
        target = _target()
        if target in _state:
            return _state[target]
        _state[target] = res = _try_load(target)
        if res[0] is None:
            if res[2].startswith((_OFF, _NONE)):
                log.debug("compiled kernels not used: %s", res[2])
            else:  # a library was built but cannot be used: say so once, with the way out
                fix = "" if "warmup --aot" in res[2] else "; pcground warmup --aot rebuilds it"
                log.warning("compiled kernels not used: %s%s; numba compiles the kernels on "
                            "first use instead (seconds each with an empty cache)", res[2], fix)
        return res


def _try_load(target: str) -> tuple[Any, dict, str]:
    from ..runtime import env_off

    if env_off("PCGROUND_AOT"):
        return None, {}, _OFF
    name = _module_name(target)
    folder = aot_dir()
    rec_path = folder / f"{name}.json"
    try:
        record = json.loads(rec_path.read_text())
    except FileNotFoundError:
        return None, {}, f"{_NONE} {folder} (pcground warmup --aot builds it)"
    except (OSError, ValueError) as exc:
        return None, {}, f"unreadable record {rec_path}: {exc}"
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        return None, {}, f"{rec_path}: unknown record format"
    env = _environment()
    for key, now in env.items():
        if record.get(key) != now:
            what = "kernel sources changed" if key == "sources" else \
                f"{key} {record.get(key)} != {now}"
            return None, record, f"{rec_path.name} is stale ({what}); rebuild with " \
                                 "pcground warmup --aot"
    if target == "host":
        flags = _cpu_flags()
        if flags is None:
            return None, record, "this CPU's instruction-set flags are unknown (no " \
                                 "/proc/cpuinfo): a host-compiled library cannot be checked"
        if flags != record.get("cpu_flags"):
            return None, record, "compiled for another CPU (instruction-set flags differ)"
    lib = folder / record.get("library", "")
    if not lib.is_file() or lib.parent != folder:
        return None, record, f"library file missing: {lib}"
    try:
        spec = importlib.util.spec_from_file_location(name, lib)
        if spec is None or spec.loader is None:
            return None, record, f"cannot import {lib}"
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    except Exception as exc:  # noqa: BLE001 - any import failure means: use the JIT
        return None, record, f"cannot import {lib}: {exc}"
    return mod, record, "ok"


def status() -> dict:
    """Whether compiled kernels are used in this process, and why not if not.

    Returns
    -------
    dict
        ``used`` (bool), ``reason`` (str), ``target`` (``host`` or ``NUMBA_CPU_NAME``),
        ``folder`` (str) and ``signatures`` (number compiled).
    """
    mod, record, reason = _load()
    return {"used": mod is not None, "reason": reason, "target": _target(),
            "folder": str(aot_dir()), "signatures": len(record.get("exports", ()))}


# ------------------------------------------------------------------------------ dispatching
def _argkey(a: Any) -> tuple | str | None:
    t = type(a)   # the common argument types first (a kernel call keys every argument)
    if t is float:
        return "f8"
    if t is int:
        return "i8" if -(2 ** 63) <= a < 2 ** 63 else None
    if isinstance(a, np.ndarray):
        dt = _DTYPES.get(a.dtype)
        f = a.flags
        if dt is None or not f.aligned:
            return None
        layout = "C" if f.c_contiguous else ("F" if f.f_contiguous else "A")
        return (dt, a.ndim, layout, not f.writeable)
    if isinstance(a, (bool, np.bool_)):
        return "b1"
    if isinstance(a, int):
        return "i8" if -(2 ** 63) <= a < 2 ** 63 else None
    if isinstance(a, float):
        return "f8"
    if isinstance(a, np.generic):
        return _DTYPES.get(a.dtype)
    return None


def _fits(actual: tuple | str | None, param: Any) -> bool:
    if actual is None:
        return False
    if isinstance(param, str):
        return actual == param
    if not isinstance(actual, tuple):
        return False
    dt, nd, layout, ro = actual
    pdt, pnd, playout, pro = param
    return (dt == pdt and nd == pnd and (playout == "A" or layout == playout)
            and (pro or not ro))


class _Kernel:
    """A kernel: the compiled entry point whose signature fits the call, else the JIT."""

    __slots__ = ("module", "name", "_compiled", "_jit", "_chosen")

    def __init__(self, module: str, name: str, compiled: list):
        self.module = module
        self.name = name
        self._compiled = compiled  # [(param keys, function)]
        self._jit = None
        self._chosen: dict[tuple, Callable | None] = {}   # argument keys -> entry (None: JIT)

    def __call__(self, *args):
        fn = self._choose(tuple(map(_argkey, args)))
        return fn(*args) if fn is not None else self.jit(*args)

    def _choose(self, keys: tuple) -> Callable | None:
        """:meth:`_entry` of the argument ``keys``, kept per keys."""
        try:
            return self._chosen[keys]
        except KeyError:
            fn = self._entry(keys)
            if len(self._chosen) < 64:   # the signatures a process meets: a handful
                self._chosen[keys] = fn
            return fn

    def _entry(self, keys: tuple) -> Callable | None:
        """The compiled entry point whose parameters fit the argument ``keys`` (None: none)."""
        return next((f for params, f in self._compiled
                     if len(params) == len(keys) and all(map(_fits, keys, params))), None)

    @property
    def jit(self) -> Callable:
        """The numba JIT dispatcher (imports numba)."""
        if self._jit is None:
            log.debug("kernel %s.%s: no compiled signature fits; using the JIT", self.module,
                      self.name)
            self._jit = getattr(importlib.import_module(f"pcground._kernels.{self.module}"),
                                self.name)
        return self._jit

    def __repr__(self) -> str:
        return f"<kernel {self.module}.{self.name}: {len(self._compiled)} compiled signatures>"


def kernels(module: str, *names: str) -> Any:
    """The kernels ``names`` of ``pcground._kernels.<module>``: one callable, or a tuple.

    Each is the JIT dispatcher itself when no compiled library is in use, else a guard over
    the kernel's compiled entry points (module docstring; with none, it imports the JIT when
    first called).
    """
    target = _target()
    out = []
    for name in names:
        handle = _handles.get((target, module, name))
        if handle is None:
            handle = _handles[(target, module, name)] = _handle(module, name)
        out.append(handle)
    return out[0] if len(out) == 1 else tuple(out)


_handles: dict[tuple[str, str, str], Any] = {}
#: (target, module, name) -> whether numba's JIT holds the kernel (:func:`ready`)
_jit_ready: dict[tuple[str, str, str], bool] = {}
#: (target, module, name) of the kernels that numba's JIT holds compiled in this process
#: (:func:`helper_compiles` found them so; a dispatcher never drops an overload)
_held: set[tuple[str, str, str]] = set()


def ready(module: str, name: str, *args: Any) -> bool:
    """Whether calling the kernel ``name`` of ``pcground._kernels.<module>`` with ``args`` now
    runs machine code that exists already, so that the call compiles nothing: a compiled-ahead
    entry fits the arguments, or (no library in use) numba's JIT holds the kernel, compiled in
    this process or in its cache on disk (decided once per process). For work that is worth
    starting early only where it compiles nothing
    (:func:`pcground.autodetect.start_plane_fit`)."""
    handle = kernels(module, name)
    if isinstance(handle, _Kernel):   # a library in use: no numba import here
        return handle._choose(tuple(map(_argkey, args))) is not None
    key = (_target(), module, name)
    got = _jit_ready.get(key)
    if got is None:
        disp = getattr(handle, "disp", handle)   # a _Cold's dispatcher
        got = bool(disp.signatures) or jit_cache_empty(disp) is False
        _jit_ready[key] = got
    return got


def helper_compiles(module: str, name: str) -> bool:
    """Whether a kernel helper (:mod:`.prewarm`: this process's, or another process's that
    compiles into the same cache folder) is running while numba's JIT does not hold the
    kernel ``name`` of ``pcground._kernels.<module>`` yet (not compiled in this process,
    nothing in numba's cache): a caller with a compile-free form of the kernel runs that form
    instead of compiling the kernel beside the helper, which compiles it after the first
    call's other kernels (:data:`.prewarm.DEFERRED`). False at once with a compiled-ahead
    library in use, inside :func:`kernels_compiled` and once this process holds the kernel;
    before that, one ``stat`` of the helper's mark file where no helper runs, and a small
    read of numba's cache index where one does."""
    if _forms_off[0]:
        return False
    key = (_target(), module, name)
    if key in _held:
        return False
    handle = kernels(module, name)
    if isinstance(handle, _Kernel):
        return False
    disp = getattr(handle, "disp", handle)   # a _Cold's dispatcher
    if getattr(disp, "signatures", None):
        # held from now on: numba's ``signatures`` lists (and hashes) every overload, 5-10 us
        # a call, and a CNN frame asks for its ten deferred kernels every time
        _held.add(key)
        return False
    helper = _helper
    if not (helper is not None and helper[0]()):
        elsewhere = _compiling_now
        if elsewhere is None or not elsewhere():
            return False
    return jit_cache_empty(disp) is True


#: Whether any process's kernel helper compiles into numba's cache folder now
#: (:func:`.prewarm.compiling_now`, set when :mod:`.prewarm` is imported; None before).
_compiling_now: Callable[[], bool] | None = None

#: Depth of :func:`kernels_compiled` blocks: above 0, :func:`helper_compiles` is False.
_forms_off = [0]


@contextlib.contextmanager
def kernels_compiled() -> Iterator[None]:
    """Within the block, :func:`helper_compiles` is False: every kernel call runs (and where
    needed compiles) the kernel itself, never a numpy form beside the helper. For a warm-up,
    whose point is that the dispatchers compile and record every signature of the path
    (:func:`build` compiles ahead what they hold)."""
    with _lock:
        _forms_off[0] += 1
    try:
        yield
    finally:
        with _lock:
            _forms_off[0] -= 1


def jit_cache_empty(disp: Any) -> bool | None:
    """Whether numba's cache on disk holds nothing current for the JIT dispatcher ``disp``
    (None: cannot tell)."""
    try:
        return len(disp._cache._cache_file._load_index()) == 0
    except Exception:  # noqa: BLE001 - another numba's internals: do not guess
        return None


#: (running, wait) of this process's kernel helper (:mod:`.prewarm` sets them when it starts
#: one): ``running()`` whether it still compiles, ``wait(module, name)`` waits where it is
#: compiling that kernel (:func:`.prewarm.wait_for_helper`).
_helper: tuple[Callable[[], bool], Callable[[str, str], Any]] | None = None


class _Cold:
    """numba's dispatcher of a kernel, handed out while this process's kernel helper
    (:mod:`.prewarm`) compiles: the first call waits where the helper is compiling this very
    kernel (:func:`.prewarm.wait_for_helper`), so that the dispatcher loads it from the cache
    instead of compiling it a second time; from then on :func:`kernels` gives the dispatcher
    itself."""

    __slots__ = ("disp", "module", "name", "_waited")

    def __init__(self, disp: Any, module: str, name: str) -> None:
        self.disp, self.module, self.name = disp, module, name
        self._waited = False

    def __call__(self, *args):
        if not self._waited:
            helper = _helper
            if helper is not None:
                helper[1](self.module, self.name)
            self._waited = True
            _handles[(_target(), self.module, self.name)] = self.disp
        return self.disp(*args)

    def __getattr__(self, attr: str) -> Any:
        return getattr(self.disp, attr)

    def __repr__(self) -> str:
        return f"<kernel {self.module}.{self.name}: numba's JIT, a kernel helper compiling>"


def _handle(module: str, name: str) -> Any:
    mod, record, _ = _load()
    if mod is None:
        disp = getattr(importlib.import_module(f"pcground._kernels.{module}"), name)
        helper = _helper
        return _Cold(disp, module, name) if helper is not None and helper[0]() else disp
    compiled = []
    for ex in record.get("exports", ()):
        if ex["module"] == module and ex["name"] == name:
            fn = getattr(mod, ex["symbol"], None)
            if fn is not None:
                params = tuple(p if isinstance(p, str) else tuple(p) for p in ex["args"])
                compiled.append((params, fn))
    return _Kernel(module, name, compiled)


# ---------------------------------------------------------------------------------- building
def _type_key(t: Any) -> tuple | str | None:
    from numba import types
    from numba.np import numpy_support

    if isinstance(t, types.Array):
        try:
            dt = _DTYPES.get(numpy_support.as_dtype(t.dtype))
        except Exception:  # noqa: BLE001 - records, datetimes, ...: not compiled
            return None
        if dt is None or not t.aligned or t.layout not in ("C", "F", "A"):
            return None
        return [dt, t.ndim, t.layout, not t.mutable]
    if isinstance(t, types.Literal):
        return None   # a callee's specialisation for a constant argument: not an entry point
    if isinstance(t, types.Boolean):
        return "b1"
    if isinstance(t, (types.Integer, types.Float)):
        return _DTYPES.get(np.dtype(t.name))
    return None


def build(folder: str | os.PathLike | None = None, *, target: str | None = None,
          modules: Sequence[str] = KERNEL_MODULES,
          warm: Callable[[], dict] | None = None) -> dict:
    """Compile the kernel signatures the JIT dispatchers hold into one extension module.

    :func:`pcground.warmup.compile_ahead` first runs every built-in method on simulated scans
    (``warm``), so the dispatchers hold every signature the methods use. The library and its
    record are written into a temporary folder and moved into place, so a reader never sees a
    half-written library.

    Parameters
    ----------
    folder : path, optional
        Where to write (default :func:`aot_dir`).
    target : str, optional
        LLVM CPU name (default ``NUMBA_CPU_NAME``, else ``host``: this CPU's full instruction
        set; the library is then used only on a CPU with the same flags).
    modules : sequence of str
        Kernel modules to compile.
    warm : callable, optional
        Run first, with the compiled library switched off (``PCGROUND_AOT=0``), to make the
        JIT compile (or load from its cache) the signatures to export; its return value is
        returned as ``warmup``. Without it: the signatures compiled so far in this process.

    Returns
    -------
    dict
        ``library`` (path), ``record`` (path), ``signatures`` (int), ``skipped`` (list of
        ``module.name`` whose signatures cannot be compiled ahead), ``warmup`` (what ``warm``
        returned) and ``seconds`` (in all).

    Raises
    ------
    RuntimeError
        When numba's ``pycc`` is unavailable or compilation fails (no C compiler).
    """
    import tempfile
    import time

    t0 = time.perf_counter()
    target = target or _target()
    warmed: dict = {}
    if warm is not None:
        with jit_only():  # warm up the JIT itself: its dispatchers record the types
            warmed = warm()
    try:
        import warnings

        with warnings.catch_warnings():  # pycc is "pending deprecation"; the JIT stays the fallback
            warnings.simplefilter("ignore")
            import numba.pycc.compiler as pycc_compiler
            from numba.pycc import CC
        from numba.core.registry import CPUDispatcher
    except ImportError as exc:  # pragma: no cover - numba without pycc
        raise RuntimeError(f"numba's ahead-of-time compiler is unavailable: {exc}") from exc

    folder = Path(folder) if folder is not None else aot_dir()
    folder.mkdir(parents=True, exist_ok=True)
    name = _module_name(target)
    exports, skipped = [], []
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
        cc = CC(name)
        cc.output_dir = tmp
        cc.target_cpu = target
        cc.verbose = False
        for modname in modules:
            mod = importlib.import_module(f"pcground._kernels.{modname}")
            for kname, disp in sorted(vars(mod).items()):
                if (not isinstance(disp, CPUDispatcher) or kname.startswith("_")
                        or disp.__module__ != mod.__name__):
                    continue
                for i, cres in enumerate(disp.overloads.values()):
                    sig = cres.signature
                    keys = [_type_key(t) for t in sig.args]
                    if any(k is None for k in keys):
                        skipped.append(f"{modname}.{kname}{sig.args}")
                        continue
                    symbol = f"{modname}__{kname}__{i}"
                    cc.export(symbol, sig)(disp.py_func)
                    exports.append({"module": modname, "name": kname, "symbol": symbol,
                                    "args": keys})
        if not exports:
            raise RuntimeError("no kernel signatures to compile (run the warm-up first)")
        try:
            with _releasing_gil(pycc_compiler):
                cc.compile()
        except Exception as exc:
            raise RuntimeError(f"ahead-of-time compilation failed: {exc}") from exc
        built = [p for p in Path(tmp).iterdir() if p.name.startswith(name + ".")
                 and p.suffix in (".so", ".pyd", ".dylib")]
        if len(built) != 1:
            raise RuntimeError(f"pycc wrote {[p.name for p in Path(tmp).iterdir()]}")
        # a new file name per build: a process that has the old library loaded keeps it
        env = _environment()
        lib_name = (f"{name}-{env['sources'][:12]}-{uuid.uuid4().hex[:10]}"
                    f"{''.join(built[0].suffixes)}")
        record = {"format": FORMAT, **env, "target": target,
                  "cpu_flags": _cpu_flags() if target == "host" else None,
                  "library": lib_name, "exports": exports}
        rec_tmp = Path(tmp) / "record.json"
        rec_tmp.write_text(json.dumps(record, indent=1))
        old = _previous_library(folder / f"{name}.json")
        os.replace(built[0], folder / lib_name)
        os.replace(rec_tmp, folder / f"{name}.json")
        if old and old != lib_name:
            try:
                (folder / old).unlink()
            except OSError:
                pass
    reset()
    log.info("compiled %d kernel signatures ahead into %s", len(exports), folder / lib_name)
    return {"library": str(folder / lib_name), "record": str(folder / f"{name}.json"),
            "signatures": len(exports), "skipped": skipped, "warmup": warmed,
            "seconds": time.perf_counter() - t0}


def _previous_library(rec: Path) -> str | None:
    try:
        return json.loads(rec.read_text()).get("library")
    except (OSError, ValueError, AttributeError):
        return None


@contextlib.contextmanager
def _releasing_gil(pycc_compiler: Any) -> Iterator[None]:
    """Within the block, pycc's entry points release the GIL (as the ``nogil=True`` JIT kernels
    do): pycc builds its compile flags from ``numba.core.compiler.Flags``, whose
    ``release_gil`` is False."""
    original = pycc_compiler.Flags

    class _Flags(original):  # type: ignore[misc, valid-type]
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.release_gil = True

    pycc_compiler.Flags = _Flags
    try:
        yield
    finally:
        pycc_compiler.Flags = original


@contextlib.contextmanager
def jit_only() -> Iterator[None]:
    """Within the block, every kernel handed out is numba's JIT dispatcher (as with
    ``PCGROUND_AOT=0``); the setting before is restored after it."""
    before = os.environ.get("PCGROUND_AOT")
    os.environ["PCGROUND_AOT"] = "0"
    reset()
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("PCGROUND_AOT", None)
        else:
            os.environ["PCGROUND_AOT"] = before
        reset()


def reset() -> None:
    """Forget the loaded library and handed-out kernels (the next :func:`kernels` call looks
    again: after a build, or a change of ``PCGROUND_AOT`` / ``PCGROUND_AOT_DIR`` /
    ``NUMBA_CPU_NAME``)."""
    with _lock:
        _state.clear()
        _handles.clear()
        _jit_ready.clear()
        _held.clear()
        _target_seen[0] = None
