"""What the machine offers the inference engines: vector ISA, usable cores, cores free now.

Three questions decide how fast (and how robustly) the CNN runs on a CPU:

* which vector instructions the kernels may use (:func:`cpu_info`): AVX2, AVX-512, AVX512-BF16,
  AMX, as the CPU reports them and as the ISA limits of oneDNN / ATen
  (``ONEDNN_MAX_CPU_ISA``, ``ATEN_CPU_CAPABILITY``) cap them;
* how many cores this process may use (:func:`available_cores`: CPU affinity and the cgroup
  CPU quota);
* how many of those are free at this moment (:func:`free_cores`): a multi-threaded
  convolution whose threads share a core with another busy process waits at every barrier
  for the descheduled thread, so a 2-thread network beside one busy process on two cores is
  slower than the same network on one thread. :class:`ThreadPolicy` sizes the thread count
  to the free cores before every inference.

A frame's independent steps may run side by side on the free cores (:func:`run_beside`,
:func:`frame_threads`, capped by :func:`set_kernel_threads` / ``PCGROUND_KERNEL_THREADS``).

A fourth is the C allocator (:func:`tune_malloc`): glibc returns freed memory above 128 KiB
to the system at once and maps every larger block afresh, so a pipeline that allocates and
frees megabyte arrays per frame (numba kernels, torch activations) pays page faults on every
frame.

Everything here reads ``/proc`` and ``/sys`` on Linux and degrades to ``os.cpu_count()``
elsewhere; nothing here imports torch.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["CpuInfo", "cpu_info", "available_cores", "free_cores", "ThreadPolicy",
           "tune_malloc", "MALLOC_ENV", "set_kernel_threads", "frame_threads", "run_beside",
           "queue_beside", "queue_late", "frame_begins", "frame_ends", "after_idle",
           "KERNEL_THREADS_ENV", "IDLE_GAP_S"]

# oneDNN's ISA names, weakest first (ONEDNN_MAX_CPU_ISA); the AMX / BF16 levels are the ones
# that give bf16 convolutions their speed.
_ONEDNN_LEVELS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE",
                  "AVX512_CORE_VNNI", "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16",
                  "AVX10_1_512_AMX", "AVX512_CORE_AMX", "AVX10_1_512_AMX_FP16",
                  "AVX512_CORE_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2", "DEFAULT", "ALL")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU's vector capabilities.

    Attributes
    ----------
    model : str
        The CPU's model name.
    avx2, avx512, avx512_bf16, amx : bool
        What the CPU reports (``/proc/cpuinfo`` flags ``avx2``, ``avx512f``, ``avx512_bf16``,
        ``amx_tile``).
    onednn_limit : str or None
        ``ONEDNN_MAX_CPU_ISA`` when set: oneDNN (torch's convolutions) uses no instruction
        beyond it.
    aten_limit : str or None
        ``ATEN_CPU_CAPABILITY`` when set: torch's own vectorised kernels.
    """

    model: str
    avx2: bool
    avx512: bool
    avx512_bf16: bool
    amx: bool
    onednn_limit: str | None = None
    aten_limit: str | None = None

    @property
    def fast_bf16(self) -> bool:
        """True when oneDNN may run bf16 convolutions natively (AMX or AVX512-BF16 present
        and not excluded by ``ONEDNN_MAX_CPU_ISA``)."""
        if not (self.amx or self.avx512_bf16):
            return False
        lim = (self.onednn_limit or "").upper()
        if lim and lim in _ONEDNN_LEVELS:
            return _ONEDNN_LEVELS.index(lim) >= _ONEDNN_LEVELS.index("AVX512_CORE_BF16")
        return True

    @property
    def fast_int8(self) -> bool:
        """True when oneDNN runs int8 convolutions with AVX2 or more (after the limit): where
        ``precision="auto"`` picks int8 for calibrated weights."""
        return self.effective_isa in ("AVX2", "AVX-512", "AMX")

    @property
    def effective_isa(self) -> str:
        """The widest ISA the convolutions may use: ``AMX``, ``AVX-512``, ``AVX2`` or
        ``older``, after the oneDNN limit."""
        lim = (self.onednn_limit or "").upper()
        rank = _ONEDNN_LEVELS.index(lim) if lim in _ONEDNN_LEVELS else len(_ONEDNN_LEVELS)
        if self.amx and rank >= _ONEDNN_LEVELS.index("AVX10_1_512_AMX"):
            return "AMX"
        if self.avx512 and rank >= _ONEDNN_LEVELS.index("AVX512_CORE"):
            return "AVX-512"
        if self.avx2 and rank >= _ONEDNN_LEVELS.index("AVX2"):
            return "AVX2"
        return "older"

    def describe(self) -> str:
        """One line: model, what the CPU has, and any limit in force."""
        caps = [n for n, f in (("AVX2", self.avx2), ("AVX-512", self.avx512),
                               ("AVX512-BF16", self.avx512_bf16), ("AMX", self.amx)) if f]
        text = f"{self.model or 'unknown CPU'}: {', '.join(caps) or 'no AVX2'}"
        lims = [f"{k}={v}" for k, v in (("ONEDNN_MAX_CPU_ISA", self.onednn_limit),
                                        ("ATEN_CPU_CAPABILITY", self.aten_limit)) if v]
        if lims:
            text += f"; limited by {', '.join(lims)} -> kernels use {self.effective_isa}"
        return text


def cpu_info() -> CpuInfo:
    """Read the CPU's capabilities (``/proc/cpuinfo``) and the ISA limits in the environment."""
    flags: set[str] = set()
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not flags and line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
            elif not model and line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            if flags and model:
                break
    except OSError:  # pragma: no cover - not Linux
        import platform

        model = platform.processor() or platform.machine()
    return CpuInfo(model=model, avx2="avx2" in flags, avx512="avx512f" in flags,
                   avx512_bf16="avx512_bf16" in flags, amx="amx_tile" in flags,
                   onednn_limit=os.environ.get("ONEDNN_MAX_CPU_ISA") or None,
                   aten_limit=os.environ.get("ATEN_CPU_CAPABILITY") or None)


def _cgroup_quota() -> float | None:
    """CPUs allowed by the cgroup (v2 ``cpu.max`` or v1 ``cfs_quota/period``), None if unset."""
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            return float(quota) / float(period)
        return None
    except (OSError, ValueError):
        pass
    try:
        q = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
        p = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
        return q / p if q > 0 and p > 0 else None
    except (OSError, ValueError):
        return None


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by the cgroup CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    quota = _cgroup_quota()
    if quota is not None:
        n = min(n, max(1, int(quota)))
    return max(1, n)


#: Descriptors kept open on this process's /proc files: ``"loadavg"`` and every thread's
#: ``stat`` (by thread id); read with ``pread`` at offset 0, which gives the current content.
_PROC_FDS: dict[str, int] = {}
_PROC_LOCK = threading.Lock()


def _forget_proc_fds() -> None:
    """After a fork: the child's threads are others, and the lock may be held by a thread that
    the child does not have."""
    global _PROC_LOCK
    _PROC_LOCK = threading.Lock()
    for fd in _PROC_FDS.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _PROC_FDS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_proc_fds)


def _pread_kept(key: str, path: str) -> bytes:
    """``path`` read through a descriptor kept open under ``key``: opened on first use, and
    again where the kept one reads nothing (a thread that ended, its id maybe reused); an
    ``open`` that fails raises ``OSError``. Caller holds ``_PROC_LOCK``."""
    fd = _PROC_FDS.get(key)
    if fd is not None:
        try:
            data = os.pread(fd, 512, 0)
        except OSError:
            data = b""
        if data:
            return data
        with contextlib.suppress(OSError):
            os.close(fd)
        del _PROC_FDS[key]
    fd = _PROC_FDS[key] = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    return os.pread(fd, 512, 0)


def _read_loadavg() -> bytes:
    """``/proc/loadavg`` through a descriptor kept open (:func:`_pread_kept`): no ``open`` and
    ``close`` per reading (4.5 against 1.3 us in a loop here; interleaved with Patchwork++ the
    free-core readings took 2.1-2.8 % of an L03+deconv-inc frame in a py-spy profile, most of
    it in ``open`` and ``close``, and 1.5 % with the descriptors kept, 2026-12-24)."""
    with _PROC_LOCK:
        return _pread_kept("loadavg", "/proc/loadavg")


def _own_running_threads() -> int:
    """Threads of this process in state R (running or runnable) now: every thread's ``stat``,
    each through a descriptor kept open while the thread is listed."""
    n = 0
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:  # pragma: no cover - no procfs
        return 1
    with _PROC_LOCK:
        for tid in tids:
            try:
                stat = _pread_kept(tid, f"/proc/self/task/{tid}/stat")
            except OSError:   # ended since the listing
                continue
            # state is the field after the parenthesised command name
            end = stat.rfind(b")")
            if end >= 0 and stat[end + 2: end + 3] == b"R":
                n += 1
        listed = set(tids)
        for key in [k for k in _PROC_FDS if k != "loadavg" and k not in listed]:
            with contextlib.suppress(OSError):
                os.close(_PROC_FDS[key])
            del _PROC_FDS[key]
    return max(n, 1)


def free_cores(cores: int | None = None) -> int:
    """Cores not taken by other processes at this moment (at least 1).

    Reads the machine's count of runnable tasks (``/proc/loadavg``), subtracts this process's
    own runnable threads, and takes the rest from ``cores`` (default
    :func:`available_cores`). The count is read again after the scan of this process's
    threads, and the smaller of the two readings counts: another task that was runnable for
    a moment only takes no core. Where ``/proc`` is missing it returns ``cores``.
    """
    total = available_cores() if cores is None else int(cores)
    try:
        running = _runnable_tasks()
        # this process's own runnable threads are counted in ``running`` and are at least the
        # calling one: with one runnable task in all, nothing else runs (and the scan of this
        # process's threads, ~60 us, is skipped)
        if running <= 1:
            return max(1, total)
        own = _own_running_threads()
        # read again after the scan: a task of another process still runnable then is load;
        # one that ran for a moment (a kernel thread's wake-up) is not (on the 2-core VM such
        # a reading made 9-17 % of the frames of an L03+deconv-inc run single-threaded,
        # 2026-12-25)
        running = min(running, _runnable_tasks())
    except (OSError, ValueError, IndexError):
        return max(1, total)
    others = max(0, running - own)
    return max(1, min(total, total - others))


def _runnable_tasks() -> int:
    """The machine's runnable tasks now (``/proc/loadavg``'s fourth field, before the slash).

    Raises
    ------
    OSError, ValueError, IndexError
        ``/proc/loadavg`` missing or not in its format.
    """
    return int(_read_loadavg().split()[3].split(b"/")[0])


class ThreadPolicy:
    """Thread count for the next inference.

    Parameters
    ----------
    threads : int or None
        A fixed count (the user's ``threads=``), or None for adaptive: the cores free right
        now (:func:`free_cores`), so a busy neighbour process never shares a core with one of
        the network's threads.
    max_threads : int, optional
        Upper bound of the adaptive count (default :func:`available_cores`).
    refresh_s : float
        The adaptive count is read again when the last reading is older than this (seconds):
        reading ``/proc`` costs about 0.5 ms, so back-to-back frames (a dataset job, the two
        nets of an ensemble) share one reading; a stream at 10-20 Hz reads it every frame.
    """

    def __init__(self, threads: int | None = None, max_threads: int | None = None,
                 refresh_s: float = 0.05) -> None:
        if threads is not None and (not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
        if not refresh_s >= 0:
            raise ValueError(f"refresh_s must be >= 0 seconds, got {refresh_s!r}")
        self.fixed = threads
        self.max_threads = max(1, int(max_threads or available_cores()))
        self.refresh_s = float(refresh_s)
        self._last: tuple[float, int] | None = None

    @property
    def adaptive(self) -> bool:
        return self.fixed is None

    def next(self) -> int:
        """Threads to use for the next call."""
        if self.fixed is not None:
            return self.fixed
        now = time.monotonic()
        if self._last is not None and now - self._last[0] < self.refresh_s:
            return self._last[1]
        n = min(self.max_threads, free_cores(self.max_threads))
        self._last = (now, n)
        return n


def env_off(name: str) -> bool:
    """Whether the environment variable ``name`` switches something off: ``0``, ``false``,
    ``no`` or ``off`` (any case, spaces around ignored); unset or anything else: no."""
    return os.environ.get(name, "").strip().lower() in ("0", "false", "no", "off")


#: Environment variable: ``0`` / ``off`` leaves the C allocator as it is (:func:`tune_malloc`).
MALLOC_ENV = "PCGROUND_MALLOC_TUNING"
#: Blocks up to this size come from the heap instead of fresh mappings (bytes).
MALLOC_MMAP_THRESHOLD = 32 << 20
#: Freed memory kept at the top of the heap before it goes back to the system (bytes).
MALLOC_TRIM_THRESHOLD = 64 << 20
_malloc_state: dict[str, object] = {}


def tune_malloc(force: bool = False) -> bool:
    """Let glibc keep and reuse freed blocks up to 32 MiB (``mallopt``), once per process.

    By default glibc maps every block above 128 KiB afresh and returns freed heap memory above
    its trim threshold at once, so each frame's megabyte arrays cost page faults (measured on
    the development machine: a KITTI frame's refinement 5.3 -> 2.0 ms, the default CNN
    pipeline 40 -> 27 ms, Patchwork++ in the same process 30 -> 24 ms; docs/speed.md). With
    ``M_MMAP_THRESHOLD`` at :data:`MALLOC_MMAP_THRESHOLD` and ``M_TRIM_THRESHOLD`` at
    :data:`MALLOC_TRIM_THRESHOLD` they are reused; the cost is up to 64 MiB of freed memory
    the process keeps. Every segmenter calls it on construction; ``PCGROUND_MALLOC_TUNING=0``
    (:data:`MALLOC_ENV`) or the glibc variables ``MALLOC_MMAP_THRESHOLD_`` /
    ``MALLOC_TRIM_THRESHOLD_`` (the user's own choice) leave the allocator alone.

    Parameters
    ----------
    force : bool
        Apply even where the environment says not to (not where glibc is absent).

    Returns
    -------
    bool
        Whether the settings are in force (False: not glibc, or left alone).
    """
    if "applied" in _malloc_state and not force:
        return bool(_malloc_state["applied"])
    applied = False
    off = env_off(MALLOC_ENV)
    own = any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"))
    if force or not (off or own):
        try:
            import ctypes
            import ctypes.util

            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            if hasattr(libc, "gnu_get_libc_version") and hasattr(libc, "mallopt"):
                m_trim, m_mmap = -1, -3   # glibc's M_TRIM_THRESHOLD, M_MMAP_THRESHOLD
                applied = bool(libc.mallopt(m_mmap, MALLOC_MMAP_THRESHOLD)) and bool(
                    libc.mallopt(m_trim, MALLOC_TRIM_THRESHOLD))
        except (OSError, AttributeError):  # pragma: no cover - no C library to load
            applied = False
        log.info("malloc tuning %s (M_MMAP_THRESHOLD %d MiB, M_TRIM_THRESHOLD %d MiB)",
                 "applied" if applied else "not available", MALLOC_MMAP_THRESHOLD >> 20,
                 MALLOC_TRIM_THRESHOLD >> 20)
    else:
        log.info("malloc tuning left off (%s)", MALLOC_ENV + "=0" if off
                 else "MALLOC_*_THRESHOLD_ set in the environment")
    _malloc_state["applied"] = applied
    return applied


# --------------------------------------------------------------------------------------------
# independent steps of one frame on the free cores

#: Environment variable: the most threads one frame's independent steps run on (``1``: all on
#: the calling thread; unset: the free cores). :func:`set_kernel_threads` overrides it.
KERNEL_THREADS_ENV = "PCGROUND_KERNEL_THREADS"
#: A step goes to a helper thread only for clouds of at least this many points: handing it
#: over costs about 40 us. (Splitting single 120k-point passes of 0.3-0.9 ms over two threads
#: was measured too and gained nothing on the development machine: the passes are memory-bound
#: and the hand-over eats the rest.)
SPLIT_MIN_POINTS = 50_000

#: A frame that starts at least this long after the previous frame ended (seconds), the process
#: having used less than half a core in between, comes after an idle gap (:func:`frame_begins`).
IDLE_GAP_S = 0.010

_pool_state: dict[str, object] = {}


def frame_begins() -> bool:
    """Note that a frame starts (:meth:`pcground.methods.GroundSegmenter.segment` calls it);
    returns, and keeps for this frame's steps (:func:`after_idle`), whether it comes after an
    idle gap: at least :data:`IDLE_GAP_S` since the last frame ended, in which this process
    used less than half a core (a stream's frames 100 ms apart, not a dataset run frame after
    frame or a frame after other work of the caller's).

    After such a gap the machine's other cores are asleep, and a thread there starts late: on
    the 2-core EPYC VM a helper thread's first job started 1.0-1.6 ms after it was handed over
    (0.05-0.1 ms within a run of frames), and onnxruntime's second thread made L03+deconv-inc's
    network 2.7-3.9 instead of 0.9 ms (one thread), the default's 4.6-5.4 against 3.3-4.0 ms
    (2026-12-24, docs/speed.md). So after a gap the frame's steps that are needed soon run on
    the calling thread (:func:`run_beside`, :func:`queue_beside`) and onnxruntime takes one
    thread (:class:`pcground.cnn.inference.OnnxEngine` with ``threads=None``; torch's threads
    were as fast after a gap with one thread as with two, so its policy stays); a step needed
    late (:func:`queue_late`) still goes to a helper thread, waking its core in time."""
    now, cpu = _clocks()
    last = _pool_state.get("frame_end")
    idle = False
    if last is not None:
        wall = now - last[0]
        idle = wall >= IDLE_GAP_S and (cpu - last[1]) < 0.5 * wall
    _pool_state["after_idle"] = idle
    return idle


def frame_ends() -> None:
    """Note that a frame ended (see :func:`frame_begins`); outside a frame :func:`after_idle`
    is False. (A hint for the frame's thread choices only: frames segmented at once on several
    threads share it, which changes where their steps run, never their results.)"""
    _pool_state["frame_end"] = _clocks()
    _pool_state["after_idle"] = False


def _clocks() -> tuple[float, float]:
    """(wall-clock seconds, this process's CPU seconds, all its threads)."""
    return time.perf_counter(), time.process_time()


def after_idle() -> bool:
    """Whether the frame under way came after an idle gap (:func:`frame_begins`; False before
    the first frame and between frames)."""
    return _pool_state.get("after_idle") is True


def _reset_pool_after_fork() -> None:  # pragma: no cover - runs in forked children
    # a forked child has none of the parent's threads: stale helpers would never run a task
    _pool_state.pop("helpers", None)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_pool_after_fork)


def set_kernel_threads(threads: int | None) -> None:
    """Cap the threads one frame's independent steps run on (:func:`run_beside`).

    Parameters
    ----------
    threads : int or None
        ``1`` runs every step on the calling thread; ``n > 1`` allows up to ``n``; None goes
        back to :data:`KERNEL_THREADS_ENV` (unset: the cores free at the moment).
    """
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    _pool_state["cap"] = threads


def _cores_now() -> int:
    """:func:`available_cores`, read again at most once a second (a reading costs ~60 us)."""
    now = time.monotonic()
    seen = _pool_state.get("cores")
    if seen is None or now - seen[0] > 1.0:
        seen = _pool_state["cores"] = (now, available_cores())
    return int(seen[1])


def _kernel_cap() -> int:
    cap = _pool_state.get("cap")
    if cap is None:
        raw = os.environ.get(KERNEL_THREADS_ENV, "").strip()
        if raw:
            try:
                cap = int(raw)
            except ValueError:
                raise ValueError(f"{KERNEL_THREADS_ENV} must be a positive integer, got "
                                 f"{raw!r}") from None
            if cap < 1:
                raise ValueError(f"{KERNEL_THREADS_ENV} must be a positive integer, got {raw!r}")
        else:
            cap = _cores_now()
    return int(cap)


def _frame_policy() -> ThreadPolicy:
    policy = _pool_state.get("policy")
    if policy is None:
        policy = _pool_state["policy"] = ThreadPolicy(None)
    return policy


def cores_free_now() -> int:
    """The cores free of other processes now: the :class:`ThreadPolicy` reading that
    :func:`frame_threads` uses (reused for 50 ms, so a frame reads ``/proc`` once)."""
    return _frame_policy().next()


def frame_threads(n_items: int) -> int:
    """How many threads a frame of ``n_items`` points may use now: 1 below
    :data:`SPLIT_MIN_POINTS` or with one core free, else the free cores (a
    :class:`ThreadPolicy` reading, reused for 50 ms) less the helper threads busy with
    :func:`run_beside` jobs, up to the cap of :func:`set_kernel_threads` /
    :data:`KERNEL_THREADS_ENV`."""
    # helper threads busy with a job of run_beside cannot take a part
    pool = _pool_state.get("helpers")
    return _threads_for(n_items, pool.busy if pool is not None else 0)


def _threads_for(n_items: int, busy: int) -> int:
    """:func:`frame_threads` with ``busy`` helper threads taken."""
    if n_items < SPLIT_MIN_POINTS:
        return 1
    cap = _kernel_cap()
    if cap <= 1:
        return 1
    idle = _cores_now() - busy
    return max(1, min(cap, _frame_policy().next(), idle, n_items // (SPLIT_MIN_POINTS // 2)))


class _Helpers:
    """The helper threads of :func:`run_beside`: up to ``size`` daemon threads (named
    ``pcground-kernel-<i>``, started as jobs need them) that take the jobs of one queue in
    order. ``busy``: the jobs handed over and not yet done (by a helper, or by the caller
    that asked for one no helper had begun, :class:`_Job`).

    A lean stand-in for ``concurrent.futures.ThreadPoolExecutor``: a job is a ``deque``
    entry, an idle thread waits on a lock of its own that the submitter releases, and the
    job's result waits on a lock of the job's. Handing a job over after 12 ms of other work
    (a frame interleaved with Patchwork++) took 25-43 us against the executor's 60 us on the
    2-core EPYC (2026-12-24), twice per CNN frame. (After an idle gap, :func:`frame_begins`,
    the helper's core wakes late whatever the pool.)
    """

    def __init__(self, size: int) -> None:
        self.size = max(1, int(size))
        self._jobs: collections.deque = collections.deque()
        self._idle: list = []          # the wake locks of threads waiting for a job
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self.busy = 0

    def submit(self, job: _Job) -> None:
        job.finished = self._done
        with self._lock:
            self.busy += 1
            self._jobs.append(job)
            wake = self._idle.pop() if self._idle else None
            start = wake is None and len(self._threads) < self.size
            if start:
                lock = threading.Lock()
                lock.acquire()
                t = threading.Thread(target=self._run, args=(lock,), daemon=True,
                                     name=f"pcground-kernel-{len(self._threads)}")
                self._threads.append(t)
        if wake is not None:
            wake.release()
        elif start:
            t.start()

    def _run(self, wake) -> None:
        while True:
            with self._lock:
                job = self._jobs.popleft() if self._jobs else None
                if job is None:
                    self._idle.append(wake)
            if job is None:
                wake.acquire()   # released by the submitter that takes this thread
                continue
            job.run()

    def _done(self) -> None:
        with self._lock:
            self.busy -= 1


class _Job:
    """One call handed to :class:`_Helpers`; :meth:`result` waits for it, or runs it on the
    calling thread where no helper has begun it yet.

    Whoever takes the job's claim first runs it: a helper thread when it reaches the job in
    its queue, or :meth:`result` while the job still waits there (behind an earlier job, or
    for a helper whose core has not woken), so a caller never waits for work that has not
    begun. The helper then passes over the job."""

    __slots__ = ("_call", "_claim", "_done", "_value", "_error", "finished")

    def __init__(self, fn, args, kwargs) -> None:
        self._call = (fn, args, kwargs)
        self._claim = threading.Lock()   # taken by whoever runs the call
        self._done = threading.Lock()
        self._done.acquire()
        self._value = self._error = None
        #: Called once the call has returned (or raised), on the thread that ran it, before
        #: a waiting :meth:`result` returns (the pool's count of jobs not done).
        self.finished: Callable[[], None] | None = None

    @property
    def taken(self) -> bool:
        """Whether a thread has begun the call (or finished it)."""
        return self._claim.locked()

    def _run_claimed(self) -> None:
        fn, args, kwargs = self._call
        try:
            self._value = fn(*args, **kwargs)
        except BaseException as err:  # noqa: BLE001 - handed to result(), as a future does
            self._error = err
        finally:
            self._call = None
            if self.finished is not None:
                self.finished()
            self._done.release()

    def run(self) -> None:
        """On a helper thread: call the job unless :meth:`result` has taken it."""
        if self._claim.acquire(blocking=False):
            self._run_claimed()

    def result(self):
        if self._claim.acquire(blocking=False):   # not begun: run here instead of waiting
            self._run_claimed()
        else:
            with self._done:   # held until the job is done; then free for every later call
                pass
        if self._error is not None:
            raise self._error
        return self._value


def _helpers() -> _Helpers:
    pool = _pool_state.get("helpers")
    if pool is None:
        pool = _pool_state["helpers"] = _Helpers(max(1, available_cores() - 1))
    return pool


class _Deferred:
    """A call run on a helper thread (``started``) or, without one, when its result is asked."""

    def __init__(self, fn, args, kwargs, started: bool) -> None:
        self._call = None if started else (fn, args, kwargs)
        self._job = _Job(fn, args, kwargs) if started else None
        if started:
            _helpers().submit(self._job)

    @property
    def started(self) -> bool:
        """Whether the call runs on a helper thread (else it runs in :meth:`result`)."""
        return self._job is not None

    def result(self):
        if self._job is not None:
            return self._job.result()
        fn, args, kwargs = self._call
        return fn(*args, **kwargs)


def run_beside(n_items: int, fn, *args, **kwargs) -> _Deferred:
    """Start ``fn(*args, **kwargs)`` on a helper thread when :func:`frame_threads` allows a
    second thread for ``n_items`` points, else defer it to ``.result()``, which gives its
    value (or raises its exception) either way. ``fn`` should spend its time in numba kernels
    with ``nogil=True`` (or other code that releases the GIL), so that it runs beside the
    caller: e.g. the sensor detection's ground-plane fit beside its ring-structure search
    (:func:`pcground.autodetect.detect_setup`, 4.2 instead of 5.1 ms per KITTI frame on the
    development machine). After an idle gap (:func:`after_idle`) it is deferred: the helper's
    core would start it late."""
    return _Deferred(fn, args, kwargs, frame_threads(n_items) > 1 and not after_idle())


def queue_beside(n_items: int, fn, *args, **kwargs) -> _Deferred:
    """:func:`run_beside`, but also where the helper thread is busy with an earlier job: this
    one then runs after it (the helper threads take their jobs in order). For a frame's
    second job when the first one ends sooner than the caller needs this one's result: e.g.
    the CNN's refinement cells behind the detection's ground-plane fit, both done while the
    calling thread recovers the rings. Deferred to ``.result()`` where :func:`run_beside`
    would defer it with an idle helper (a small cloud, one free core, a cap of 1), and after an
    idle gap (:func:`after_idle`)."""
    return _Deferred(fn, args, kwargs, _threads_for(n_items, 0) > 1 and not after_idle())


def queue_late(n_items: int, fn, *args, **kwargs) -> _Deferred:
    """:func:`queue_beside` for a step whose result the frame needs late (the CNN's refinement
    cells, used after the network): queued on a helper thread also after an idle gap, where the
    helper's core, asleep, wakes while the caller does the steps needed soon itself
    (:func:`frame_begins`)."""
    return _Deferred(fn, args, kwargs, _threads_for(n_items, 0) > 1)
