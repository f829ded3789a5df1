"""A helper process that compiles a method's kernels while the first call compiles its own.

Where neither the compiled-ahead library (:mod:`.aot`) nor numba's on-disk cache holds the
kernels, a process's first segmentation compiles every kernel of its path in turn: about 5 s
for the default CNN on a 2-core EPYC (docs/speed.md). numba compiles under one lock and
mostly in Python, so a process compiles one kernel at a time, whatever its cores.

:func:`start` (called by :func:`pcground.make_segmenter`) launches a second Python process,
``python -m pcground._kernels.prewarm --compile METHOD``, that compiles the same kernels into
the shared cache **from the end of the path backwards**, while the calling process compiles
from the front. On reaching a kernel that the helper has already written, the caller loads it
from the cache (milliseconds) instead of compiling it; the two meet about half way, and the
helper stops at the first kernel it finds cached. Where they meet, the helper names the kernel
it is compiling in a file of the cache folder (:data:`MARK_NAME`): a caller that reaches that
very kernel waits for the helper to finish it (:func:`wait_for_helper`) rather than compile it
a second time beside it (on the 2-core EPYC the meeting kernel was the encoding's, 0.6-0.7 s
compiled twice). Beyond that the caller never waits for the helper and its results never
depend on it: a kernel the helper has not started is compiled by the caller as before. numba
writes its cache files atomically, so the two processes can share the folder.

A few kernels have a compile-free form that gives the same values (:data:`DEFERRED`:
:mod:`pcground._numpy_forms`). While the helper runs, the
caller computes those in that form instead of compiling them, and the helper compiles them
after the others, so that the first call waits for the rest only; later frames use the
kernel once it is in the cache.

The kernels of each method's first call and their argument types are listed in
``first_call.json`` beside this module, recorded from a run of each method on a simulated
HDL-64E scan given as an N x 4 float32 array (the common raw input, as a KITTI ``.bin``):
``python -m pcground.warmup --record-first-call`` writes it again
(:func:`pcground.warmup.record_first_call`), and a test checks it against the code.

Each process decides once per method (at its first segmenter of that method, or the next one
while another method's helper was still running), and the helper starts only where it can
help:

* ``PCGROUND_PREWARM`` is not ``0`` (nor ``false`` / ``no`` / ``off``);
* no compiled-ahead library is in use (then nothing compiles, and numba is not imported);
* the method has a list, and numba's cache holds nothing for the kernel the helper would
  compile first (the last of the path): a cold cache;
* the process may use at least two cores (CPU affinity, cgroup quota) and
  :func:`pcground.runtime.set_kernel_threads` / ``PCGROUND_KERNEL_THREADS`` is not 1;
* no helper of this process is still running, and this interpreter is a Python executable;
  a helper that finds another one compiling into the same cache folder (several cold
  processes at once, e.g. a pool of workers) exits at once (an ``flock`` there).

The helper runs at a low priority (``nice`` 10: beside a busy neighbour it takes little of a
core), writes nothing but numba's cache files, stops
when the process that started it has gone, and is reaped by a daemon thread. Why it did not
start (or how it ended) is logged at debug level.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["start", "manifest", "compile_kernels", "wait_for_helper", "helper_running", "ENV",
           "MANIFEST", "FORMAT", "MARK_NAME", "DEFERRED", "compiling_now"]

#: Environment variable: ``0`` never starts the helper process.
ENV = "PCGROUND_PREWARM"
#: The kernels of each method's first call, in the order the method compiles them.
MANIFEST = Path(__file__).resolve().parent / "first_call.json"
#: Version of :data:`MANIFEST`'s layout.
FORMAT = 1

_lock = threading.RLock()
_state: dict[str, Any] = {"checked": set(), "proc": None, "manifest": None}


def manifest() -> dict[str, list]:
    """``{method: [[module, kernel, argument keys], ...]}`` from :data:`MANIFEST` (read once;
    an unreadable or unknown file gives ``{}``). Argument keys are those of
    :mod:`.aot`: ``[dtype, ndim, layout, readonly]`` for an array, a dtype code for a
    scalar."""
    with _lock:
        if _state["manifest"] is None:
            try:
                data = json.loads(MANIFEST.read_text())
                methods = data["methods"] if data.get("format") == FORMAT else {}
                if not isinstance(methods, dict):
                    methods = {}
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
                log.debug("no first-call kernel list (%s): %s", MANIFEST, exc)
                methods = {}
            _state["manifest"] = methods
        return _state["manifest"]


def _off() -> bool:
    from ..runtime import env_off

    return env_off(ENV)


def _dispatcher(module: str, name: str) -> Any:
    return getattr(importlib.import_module(f"pcground._kernels.{module}"), name)


def _cold(disp: Any) -> bool | None:
    """Whether numba's cache holds nothing current for ``disp`` (None: cannot tell)."""
    from .aot import jit_cache_empty

    return jit_cache_empty(disp)


def _python() -> str | None:
    exe = sys.executable
    if exe and "python" in os.path.basename(exe).lower() and os.access(exe, os.X_OK):
        return exe
    return None


def _why_not(method: str) -> str | None:
    """Why no helper should start for ``method`` now (None: it should)."""
    if _off():
        return f"{ENV}=0"
    if method in _state["checked"]:
        return "asked once for this method already"
    proc = _state["proc"]
    if proc is not None and proc.poll() is None:
        return "a helper is still running"   # asked again at the method's next segmenter
    _state["checked"].add(method)
    entries = manifest().get(method)
    if not entries:
        return "no first-call kernel list for this method"
    from . import aot

    if aot.status()["used"]:
        return "the compiled-ahead library is in use"
    from .. import runtime

    # the usable cores and the user's thread cap, not the cores free this instant: a process
    # that has just started often reads its own launcher as busy, and the helper runs at a
    # low priority, so a busy neighbour keeps its core
    if min(runtime.available_cores(), runtime._kernel_cap()) < 2:
        return "fewer than two cores usable, or a kernel-thread cap of 1"
    if _python() is None:
        return f"not a Python executable: {sys.executable!r}"
    module, name = entries[-1][:2]
    try:
        cold = _cold(_dispatcher(module, name))
    except (ImportError, AttributeError) as exc:
        return f"kernel {module}.{name} not found: {exc}"
    if cold is None:
        return "cannot read numba's cache index"
    if not cold:
        return "numba's cache already holds the kernels"
    return None


def _environment() -> dict[str, str]:
    """The helper's environment: this process's, with numba's cache folder as this process
    uses it and this process's import path (this copy of pcground first)."""
    env = dict(os.environ)
    env[ENV] = "0"
    try:
        from numba.core import config

        if config.CACHE_DIR:
            env["NUMBA_CACHE_DIR"] = str(config.CACHE_DIR)
    except ImportError:  # pragma: no cover - numba is a requirement
        pass
    # the import path of this process, in its order (with this copy of pcground first): the
    # helper imports the same pcground and numba as the process it compiles for
    root = str(Path(__file__).resolve().parents[2])
    path = [root] + [os.path.abspath(p) if p else os.getcwd() for p in sys.path
                     if isinstance(p, str)]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(path))
    return env


def _spawn(method: str) -> subprocess.Popen:
    return subprocess.Popen(
        [_python(), "-m", "pcground._kernels.prewarm", "--compile", method,
         "--parent", str(os.getpid())],
        env=_environment(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)


def _forget_manifest() -> None:
    with _lock:
        _state["manifest"] = None


def _reap(proc: subprocess.Popen, method: str) -> None:
    rc = proc.wait()
    log.debug("kernel helper for %s ended (exit status %s)", method, rc)


def start(method: str) -> bool:
    """Start the helper process for ``method``'s first call where it can help (module
    docstring); True if one started. Never raises: a failure is logged and the caller
    compiles its kernels itself, as without the helper."""
    try:
        with _lock:
            why = _why_not(method)
            if why is not None:
                log.debug("no kernel helper for %s: %s", method, why)
                return False
            proc = _state["proc"] = _spawn(method)
            from . import aot

            aot._helper = (helper_running, wait_for_helper)   # (its JIT handles wait for it)
        threading.Thread(target=_reap, args=(proc, method), daemon=True,
                         name="pcground-prewarm-reaper").start()
        log.info("numba's cache is empty: compiling %s's kernels in a helper process too "
                 "(pid %d; %s=0 turns this off)", method, proc.pid, ENV)
        return True
    except Exception as exc:  # noqa: BLE001 - the helper is an optimisation, never a failure
        log.debug("kernel helper for %s not started: %s", method, exc)
        return False


# ------------------------------------------------------------------------- in the helper
def _numba_type(key: Any) -> Any:
    import numpy as np
    from numba import from_dtype, types

    if isinstance(key, str):
        return types.boolean if key == "b1" else from_dtype(np.dtype(key))
    dt, ndim, layout, readonly = key
    return types.Array(from_dtype(np.dtype(dt)), int(ndim), str(layout), readonly=bool(readonly))


#: Kernels that a caller does not compile while its helper runs: it computes their results
#: in a compile-free form of the same values instead (:func:`.aot.helper_compiles`), so the
#: helper compiles them last, after the kernels the two processes share out: the detection's
#: ground-plane fit, near points and ring medians, the input boundary's pass, the ring
#: recovery's, the encoding's three, the refinement's cells and the vertical-surface veto
#: (:mod:`pcground._numpy_forms`; about 8 s of compiling with their callees on the 2-core
#: EPYC).
DEFERRED = frozenset({("mount", "plane_below"), ("cloud", "split_rows4"),
                      ("mount", "ring_medians_spread"), ("rings", "wrap_rings"),
                      ("mount", "near_sample"), ("encoding", "azimuth_positions"),
                      ("encoding", "bin_points"), ("encoding", "finish_image"),
                      ("refine", "assign_cells"), ("refine", "steep_bins")})


def compile_kernels(method: str, parent: int | None = None) -> list[str]:
    """Compile ``method``'s first-call kernels (:func:`manifest`) into numba's cache, the last
    first, until one is found cached already or ``parent`` (a process id) has gone, then the
    :data:`DEFERRED` ones of the list; each named in :data:`MARK_NAME` while it compiles.
    Returns the kernels compiled here (``module.name``).

    The deferred kernels are compiled even where ``parent`` has gone meanwhile (a process
    that segmented one frame and ended): the caller computed them in numpy, and a later
    process would otherwise find the cache warm but for them and compile them in its first
    call. Nothing is compiled where ``parent`` has gone before the first kernel."""
    done: list[str] = []
    mark = _mark_path()
    entries = manifest().get(method, ())
    later = [e for e in entries if (e[0], e[1]) in DEFERRED]
    if parent is not None and os.getppid() != parent:
        return done
    try:
        for module, name, keys in reversed(entries):
            if parent is not None and os.getppid() != parent:
                break
            if (module, name) in DEFERRED:
                continue
            if _compile(mark, module, name, keys):
                break  # the caller got here first
            done.append(f"{module}.{name}")
        for module, name, keys in later:
            if not _compile(mark, module, name, keys):
                done.append(f"{module}.{name}")
    finally:
        _write_mark(mark, None)
    return done


def _compile(mark: str | None, module: str, name: str, keys: list) -> bool:
    """Compile one kernel of the list (named in the mark file meanwhile); True where numba
    loaded it from its cache instead (another process compiled it first)."""
    disp = _dispatcher(module, name)
    hits = sum(disp.stats.cache_hits.values())
    _write_mark(mark, f"{module}.{name}")
    disp.compile(tuple(_numba_type(k) for k in keys))
    return sum(disp.stats.cache_hits.values()) > hits


#: The file (in numba's cache folder) that names the kernel a helper is compiling
#: (``module.name``, then the helper's process id on a line of its own); absent or empty when
#: it compiles none.
MARK_NAME = ".pcground-prewarm.compiling"


def _mark_path() -> str | None:
    try:
        from numba.core import config
    except ImportError:  # pragma: no cover - numba is a requirement
        return None
    return os.path.join(config.CACHE_DIR, MARK_NAME) if config.CACHE_DIR else None


def _write_mark(path: str | None, kernel: str | None) -> None:
    """Name ``kernel`` in the mark file, with this process's id on a second line (None:
    remove it); atomically, never failing."""
    if path is None:
        return
    from ..io._atomic import atomic_write_text

    try:
        if kernel is None:
            os.remove(path)
        else:
            atomic_write_text(path, f"{kernel}\n{os.getpid()}\n")
    except OSError:
        pass


def _read_mark(path: str) -> str:
    """The kernel the mark file names ("" where there is none)."""
    return _mark_of(path)[0]


def _mark_of(path: str) -> tuple[str, int | None]:
    """The mark file's kernel and writer's process id ("", None where unreadable)."""
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except OSError:
        return "", None
    kernel = lines[0] if lines else ""
    try:
        return kernel, int(lines[1])
    except (IndexError, ValueError):
        return kernel, None


#: A mark file older than this (seconds) is a helper's that died: no kernel compiles that
#: long (the longest, with its callees, takes 2-3 s on the 2-core EPYC).
MARK_STALE_S = 120.0


def compiling_now() -> bool:
    """Whether a kernel helper, this process's or another process's, is compiling into
    numba's cache folder at this moment: the mark file names a kernel, was written within
    :data:`MARK_STALE_S` seconds, and the process that wrote it is alive. A process that
    starts while another's helper still compiles the :data:`DEFERRED` kernels runs their numpy
    forms too (:func:`.aot.helper_compiles`) rather than compile them beside it. One ``stat``
    where no helper compiles."""
    path = _mark_path()
    if path is None:
        return False
    try:
        age = time.time() - os.stat(path).st_mtime
    except OSError:
        return False
    if not age < MARK_STALE_S:
        return False
    kernel, pid = _mark_of(path)
    if not kernel or pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:   # alive, another user's
        return True
    return True


def _register() -> None:
    from . import aot

    aot._compiling_now = compiling_now


_register()


def helper_running() -> bool:
    """Whether this process's helper (:func:`start`) is still compiling."""
    proc = _state["proc"]
    return proc is not None and proc.poll() is None


def wait_for_helper(module: str, name: str, timeout_s: float = 10.0) -> bool:
    """Where this process's helper is compiling kernel ``module.name`` at this moment, wait
    until it has finished it (the mark file names another kernel, or none), has ended, or
    ``timeout_s`` has passed: the caller then loads the kernel from numba's cache instead of
    compiling it beside the helper. True if it waited. A few microseconds where the helper
    is at another kernel (one small file read); nothing where no helper runs."""
    if not helper_running():
        return False
    path = _mark_path()
    key = f"{module}.{name}"
    if path is None or _read_mark(path) != key:
        return False
    t0 = time.monotonic()
    while (time.monotonic() - t0 < timeout_s and helper_running()
           and _read_mark(path) == key):
        time.sleep(0.005)
    log.debug("waited %.2f s for the kernel helper to compile %s", time.monotonic() - t0, key)
    return True


#: The lock file (in numba's cache folder) that lets one helper at a time compile into it.
LOCK_NAME = ".pcground-prewarm.lock"


@contextlib.contextmanager
def _only_helper():
    """True within the block where no other helper holds numba's cache folder (an exclusive
    ``flock`` on :data:`LOCK_NAME`, released with the process); also True where it cannot be
    taken (no ``fcntl``, numba's default cache beside the sources, an unwritable folder)."""
    try:
        import fcntl

        from numba.core import config

        folder = config.CACHE_DIR
    except ImportError:
        yield True
        return
    if not folder:
        yield True
        return
    try:
        os.makedirs(folder, exist_ok=True)
        fd = os.open(os.path.join(folder, LOCK_NAME), os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        yield True
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # another process's helper is compiling into this folder
            yield False
            return
        yield True
    finally:
        os.close(fd)


def _main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m pcground._kernels.prewarm",
                                 description=__doc__.split("\n", 1)[0])
    ap.add_argument("--compile", metavar="METHOD", required=True,
                    help="compile METHOD's first-call kernels into numba's cache")
    ap.add_argument("--parent", type=int, help="stop when this process id is gone")
    args = ap.parse_args(argv)
    if hasattr(os, "nice"):
        os.nice(10)
    with _only_helper() as alone:   # several cold processes at once (a worker pool): one helper
        print(json.dumps(compile_kernels(args.compile, args.parent) if alone else []))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
