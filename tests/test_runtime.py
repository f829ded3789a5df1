"""pcground.runtime: CPU capabilities, ISA limits, usable and free cores, the thread policy."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from pcground.runtime import CpuInfo, ThreadPolicy, available_cores, cpu_info, free_cores


def test_cpu_info_reads_this_cpu():
    info = cpu_info()
    assert isinstance(info.avx2, bool) and isinstance(info.amx, bool)
    text = info.describe()
    assert (info.model or "unknown CPU") in text
    if info.avx2:
        assert "AVX2" in text


def test_onednn_limit_decides_bf16_and_the_effective_isa():
    amx = CpuInfo("x", avx2=True, avx512=True, avx512_bf16=True, amx=True)
    assert amx.fast_bf16 and amx.effective_isa == "AMX"
    capped = CpuInfo("x", True, True, True, True, onednn_limit="AVX2")
    assert not capped.fast_bf16 and capped.effective_isa == "AVX2"
    assert "ONEDNN_MAX_CPU_ISA=AVX2" in capped.describe()
    bf16 = CpuInfo("x", True, True, True, True, onednn_limit="avx512_core_bf16")
    assert bf16.fast_bf16 and bf16.effective_isa == "AVX-512"
    plain = CpuInfo("x", avx2=True, avx512=False, avx512_bf16=False, amx=False)
    assert not plain.fast_bf16 and plain.effective_isa == "AVX2"


def test_cpu_info_sees_the_environment_limit(monkeypatch):
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    info = cpu_info()
    assert info.onednn_limit == "AVX2" and info.aten_limit == "avx2"
    assert not info.fast_bf16


def test_auto_precision_is_fp32_under_an_avx2_limit(monkeypatch):
    pytest.importorskip("torch")
    from pcground.cnn.inference import resolve_precision

    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert resolve_precision("auto", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu") == "bf16"  # an explicit choice stands


def test_available_cores_is_within_the_machine():
    n = available_cores()
    assert 1 <= n <= (os.cpu_count() or 1)


@pytest.mark.skipif(not os.path.exists("/proc/loadavg"), reason="needs Linux /proc")
def test_free_cores_drops_when_every_core_is_busy():
    import pcground.runtime as rt

    n = available_cores()
    free_cores()   # /proc/loadavg opened now, read again below through the same descriptor
    assert "loadavg" in rt._PROC_FDS
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        time.sleep(0.5)
        seen = [free_cores() for _ in range(5)]
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert seen == [1] * 5


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs Linux /proc")
def test_own_running_threads_through_kept_descriptors():
    """A thread busy outside the GIL counts as running, read through the descriptors kept
    open on the threads' stat files; those of ended threads are closed, so short-lived
    threads leave no descriptors behind; a forked child starts with none of its parent's."""
    import threading

    from numba import njit

    import pcground.runtime as rt

    @njit(nogil=True)
    def spin(n):
        s = 0.0
        for i in range(n):
            s += (i % 7) * 0.5
        return s

    spin(10)
    stop = threading.Event()

    def busy():
        while not stop.is_set():
            spin(2_000_000)

    # the count before, without a thread of another test that happened to run at one reading
    base = min(rt._own_running_threads() for _ in range(5))
    th = threading.Thread(target=busy)
    th.start()
    try:
        time.sleep(0.2)
        seen = max(rt._own_running_threads() for _ in range(20))
    finally:
        stop.set()
        th.join()
    assert seen >= base + 1 and seen >= 2
    tid = str(th.native_id)
    for _ in range(200):   # the kernel lists a thread a moment after join() returns
        if tid not in os.listdir("/proc/self/task"):
            break
        time.sleep(0.005)
    rt._own_running_threads()
    assert tid not in rt._PROC_FDS   # the ended thread's descriptor is closed
    for _ in range(30):   # short-lived threads: the kept descriptors do not pile up
        t = threading.Thread(target=time.sleep, args=(0.001,))
        t.start()
        rt._own_running_threads()
        t.join()
    rt._own_running_threads()
    assert len(rt._PROC_FDS) <= len(os.listdir("/proc/self/task")) + 1   # + loadavg
    kept = dict(rt._PROC_FDS)
    assert all(os.fstat(fd) for fd in kept.values())   # open
    pid = os.fork()
    if pid == 0:   # the child: none of the parent's descriptors, readings still work
        ok = not rt._PROC_FDS and rt._own_running_threads() >= 1 and rt.free_cores(2) >= 1
        os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 0
    assert rt._PROC_FDS == kept   # the parent's are kept


def test_free_cores_counts_others_from_the_runnable_tasks(monkeypatch):
    import pcground.runtime as rt

    state = {"running": 1, "own": 1, "scans": 0}

    def read():
        return f"0.50 0.40 0.30 {state['running']}/120 4242\n".encode()

    def own():
        state["scans"] += 1
        return state["own"]

    monkeypatch.setattr(rt, "_read_loadavg", read)
    monkeypatch.setattr(rt, "_own_running_threads", own)
    # one runnable task: the caller itself; its threads are not scanned
    assert free_cores(4) == 4 and state["scans"] == 0
    state.update(running=3, own=1)   # two other tasks run
    assert free_cores(4) == 2 and state["scans"] == 1
    state.update(running=3, own=3)   # all three are this process's threads
    assert free_cores(4) == 4
    state.update(running=9, own=1)   # more than every core busy: at least one
    assert free_cores(4) == 1


def test_free_cores_takes_no_core_for_a_task_runnable_for_a_moment(monkeypatch):
    import pcground.runtime as rt

    readings = []

    def read():
        return f"0.50 0.40 0.30 {readings.pop(0)}/120 4242\n".encode()

    monkeypatch.setattr(rt, "_read_loadavg", read)
    monkeypatch.setattr(rt, "_own_running_threads", lambda: 1)
    # another task runnable at the first reading, gone by the one after the thread scan
    readings[:] = [2, 1]
    assert free_cores(2) == 2 and not readings
    # one still runnable then: it takes a core
    readings[:] = [2, 2]
    assert free_cores(2) == 1
    # the smaller reading counts, whichever comes first
    readings[:] = [3, 2]
    assert free_cores(4) == 3
    readings[:] = [2, 3]
    assert free_cores(4) == 3


def test_thread_policy():
    assert ThreadPolicy(3).next() == 3 and not ThreadPolicy(3).adaptive
    auto = ThreadPolicy(None, max_threads=1)
    assert auto.adaptive and auto.next() == 1
    assert 1 <= ThreadPolicy().next() <= available_cores()
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ValueError, match="threads"):
            ThreadPolicy(bad)
    with pytest.raises(ValueError, match="refresh_s"):
        ThreadPolicy(None, refresh_s=-1)


def test_thread_policy_reads_the_free_cores_at_most_every_refresh(monkeypatch):
    import pcground.runtime as rt

    free = iter([2, 1, 1, 2])
    calls = []
    monkeypatch.setattr(rt, "free_cores", lambda cores=None: calls.append(1) or next(free))
    cached = ThreadPolicy(None, max_threads=2, refresh_s=60.0)
    assert [cached.next() for _ in range(3)] == [2, 2, 2] and len(calls) == 1
    fresh = ThreadPolicy(None, max_threads=2, refresh_s=0.0)
    assert [fresh.next() for _ in range(3)] == [1, 1, 2] and len(calls) == 4


_FAULTS = """
import resource, sys
import numpy as np
import pcground
from pcground.runtime import tune_malloc
if sys.argv[1] == "segmenter":
    pcground.make_segmenter("height")         # construction tunes the allocator
    applied = tune_malloc()
else:
    applied = tune_malloc()
def cycle():
    blocks = [np.ones(1 << 19) for _ in range(4)]   # four 4 MiB blocks, touched, freed
    return sum(float(b[-1]) for b in blocks)
cycle()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(30):
    cycle()
print(int(applied), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


_MALLOC_VARS = ("PCGROUND_MALLOC_TUNING", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def _faults(mode, **env):
    base = {k: v for k, v in os.environ.items() if k not in _MALLOC_VARS}
    out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True,
                         timeout=120, env={**base, **env})
    assert out.returncode == 0, out.stderr
    applied, faults = out.stdout.split()
    return int(applied), int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux")
def test_tune_malloc_reuses_freed_blocks():
    """With the tuning (a segmenter's construction applies it) freed 4 MiB blocks are reused:
    no page faults per frame-like cycle; PCGROUND_MALLOC_TUNING=0 and the user's own glibc
    variables leave the allocator alone, which maps and faults them again every cycle."""
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    applied, tuned = _faults("segmenter")
    assert applied == 1 and tuned < 100
    off, untuned = _faults("direct", PCGROUND_MALLOC_TUNING="0")
    assert off == 0 and untuned > 30 * 1000      # 16 MiB = 4096 pages per cycle, mapped anew
    own, _ = _faults("direct", MALLOC_TRIM_THRESHOLD_="1000000000")
    assert own == 0


def test_frame_threads_by_size_cap_and_environment(two_free_cores, monkeypatch):
    rt = two_free_cores
    assert rt.frame_threads(rt.SPLIT_MIN_POINTS - 1) == 1
    assert rt.frame_threads(120_000) == 2
    rt.set_kernel_threads(1)
    assert rt.frame_threads(120_000) == 1
    rt.set_kernel_threads(None)
    monkeypatch.setenv(rt.KERNEL_THREADS_ENV, "1")
    assert rt.frame_threads(120_000) == 1
    monkeypatch.setenv(rt.KERNEL_THREADS_ENV, "two")
    with pytest.raises(ValueError, match="PCGROUND_KERNEL_THREADS"):
        rt.frame_threads(120_000)
    monkeypatch.setenv(rt.KERNEL_THREADS_ENV, "0")
    with pytest.raises(ValueError, match="positive"):
        rt.frame_threads(120_000)
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ValueError, match="positive integer"):
            rt.set_kernel_threads(bad)


def test_run_beside_runs_on_a_helper_thread_and_passes_errors(two_free_cores):
    import threading

    rt = two_free_cores
    gate = threading.Event()

    def job(x):
        gate.wait(5)
        return x * 2, threading.current_thread().name

    j = rt.run_beside(120_000, job, 21)
    # while the job holds the helper thread, a frame may use one thread only
    assert rt.frame_threads(120_000) == 1
    assert _wait_taken(j._job)   # begun there (a result() asked before would run it here)
    gate.set()
    value, where = j.result()
    assert value == 42 and where.startswith("pcground-kernel")

    def boom():
        raise ArithmeticError("from the helper")

    with pytest.raises(ArithmeticError, match="from the helper"):
        rt.run_beside(120_000, boom).result()
    # too small a cloud, or a cap of 1: deferred to result(), on the calling thread
    rt.set_kernel_threads(1)
    value, where = rt.run_beside(120_000, lambda: (1, threading.current_thread().name)).result()
    assert where == threading.current_thread().name
    with pytest.raises(ArithmeticError):
        rt.run_beside(10, boom).result()


def _wait_taken(job, timeout=5.0):
    import time

    end = time.monotonic() + timeout
    while not job.taken and time.monotonic() < end:
        time.sleep(0.001)
    return job.taken


def _wait_idle(pool, timeout=5.0):
    import time

    end = time.monotonic() + timeout
    while pool.busy and time.monotonic() < end:
        time.sleep(0.001)
    return pool.busy


def test_queue_beside_runs_behind_a_busy_helper(two_free_cores):
    """run_beside defers a job to its result() while the helper thread is busy; queue_beside
    hands it to the helper anyway, to run when the earlier job is done."""
    import threading

    rt = two_free_cores
    gate = threading.Event()
    order = []

    def first():
        gate.wait(5)
        order.append("first")
        return threading.current_thread().name

    def second():
        order.append("second")
        return threading.current_thread().name

    j1 = rt.run_beside(120_000, first)
    deferred = rt.run_beside(120_000, second)      # the helper is busy: deferred
    queued = rt.queue_beside(120_000, second)      # behind the first job, on the helper
    assert _wait_taken(j1._job)   # begun on the helper (else result() would run it here)
    assert queued.started and not queued._job.taken   # queued behind the first job
    gate.set()
    assert j1.result().startswith("pcground-kernel")
    _wait_idle(rt._helpers())   # the helper takes it next (a result() asked before would
    assert queued._job.taken    # run it here: test_a_job_not_begun_runs_on_the_caller...)
    assert queued.result().startswith("pcground-kernel")
    assert order == ["first", "second"]
    assert deferred.result() == threading.current_thread().name
    # a small cloud or a cap of 1: deferred as run_beside defers
    assert rt.queue_beside(10, second).result() == threading.current_thread().name
    rt.set_kernel_threads(1)
    assert rt.queue_beside(120_000, second).result() == threading.current_thread().name


def test_run_beside_works_in_a_forked_child(two_free_cores):
    import multiprocessing as mp

    rt = two_free_cores
    assert rt.run_beside(120_000, lambda: 7).result() == 7   # the parent's helper exists
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        assert pool.apply_async(_beside_in_child).get(timeout=60) == 8


def _beside_in_child():
    from pcground import runtime

    runtime._pool_state["policy"] = runtime.ThreadPolicy(2)
    return runtime.run_beside(120_000, lambda: 8).result()


def test_detection_is_the_same_with_and_without_the_helper_thread(two_free_cores):
    from pcground import sim
    from pcground.autodetect import detect_setup

    rt = two_free_cores
    cloud, _ = sim.scan(sim.scenes.urban(seed=3), sensor="HDL-64E", seed=3)
    pts = np.c_[cloud.xyz, cloud.intensity].astype(np.float32)   # no ring field
    assert len(pts) >= rt.SPLIT_MIN_POINTS
    rt.set_kernel_threads(1)
    one = detect_setup(pts)
    rt.set_kernel_threads(None)
    two = detect_setup(pts)
    assert one.to_dict() == two.to_dict()
    assert np.array_equal(one.rings, two.rings)


def test_helper_pool_runs_every_job_once_in_order_within_its_size():
    """The helper pool behind run_beside: jobs start in the order they came, at most ``size``
    at once on the helpers, from any number of submitting threads; each job runs once (on a
    helper, or on the caller that asks for a job not begun), each result (or error) is the
    job's own, and asking for it again gives it again."""
    import threading

    from pcground.runtime import _Helpers, _Job

    pool = _Helpers(2)
    gate = threading.Event()
    running, peak, started, where = [0], [0], [], {}
    lock = threading.Lock()

    def job(i):
        helper = threading.current_thread().name.startswith("pcground-kernel-")
        with lock:
            started.append(i)
            where[i] = helper
            running[0] += helper
            peak[0] = max(peak[0], running[0])
        gate.wait(5)
        with lock:
            running[0] -= helper
        if i % 7 == 3:
            raise LookupError(f"job {i}")
        return i * i

    jobs = [_Job(job, (i,), {}) for i in range(40)]
    for j in jobs[:10]:
        pool.submit(j)
    # the other 30 from three threads at once
    subs = [threading.Thread(target=lambda js=jobs[10 + k:40:3]: [pool.submit(j) for j in js])
            for k in range(3)]
    for t in subs:
        t.start()
    for t in subs:
        t.join()
    gate.set()
    for i, j in enumerate(jobs):
        if i % 7 == 3:
            with pytest.raises(LookupError, match=f"job {i}$"):
                j.result()
            with pytest.raises(LookupError):
                j.result()
        else:
            assert j.result() == i * i and j.result() == i * i
    assert sorted(started) == list(range(40)) and set(started[:2]) == {0, 1}
    assert where[0] and where[1]   # the first two on the helpers
    assert peak[0] <= 2 and len(pool._threads) == 2
    assert _wait_idle(pool) == 0   # every job counted as done, those the caller ran too
    assert all(t.name.startswith("pcground-kernel-") for t in pool._threads)
    # one helper and no caller asking: strictly one job after the other, in order
    one, order = _Helpers(1), []
    hold = threading.Event()
    first = _Job(lambda: (hold.wait(5), order.append(0)), (), {})
    one.submit(first)
    seq = [_Job(order.append, (i,), {}) for i in range(1, 25)]
    for j in seq:
        one.submit(j)
    hold.set()
    assert _wait_idle(one) == 0
    assert order == list(range(25)) and len(one._threads) == 1
    assert all(j.taken for j in seq)


def test_a_job_not_begun_runs_on_the_caller_that_asks_for_it():
    """result() of a job still queued behind a busy helper runs it at once on the calling
    thread (no wait for the helper); the helper then passes over it, so it runs once; a job
    the helper has begun is waited for; an error raised on the caller comes back as one."""
    import threading

    from pcground.runtime import _Helpers, _Job

    pool = _Helpers(1)
    gate, begun = threading.Event(), threading.Event()
    ran = []

    def slow():
        begun.set()
        gate.wait(5)
        ran.append(("slow", threading.current_thread().name))
        return "slow"

    def quick(x):
        ran.append(("quick", threading.current_thread().name))
        return x + 1

    def bad():
        raise KeyError("bad")

    a, b, c = _Job(slow, (), {}), _Job(quick, (41,), {}), _Job(bad, (), {})
    for j in (a, b, c):
        pool.submit(j)
    assert begun.wait(5) and a.taken and not b.taken
    assert b.result() == 42 and b.result() == 42   # while the helper is still in ``slow``
    assert ran == [("quick", threading.current_thread().name)]
    with pytest.raises(KeyError, match="bad"):
        c.result()
    gate.set()
    assert a.result() == "slow"
    assert _wait_idle(pool) == 0
    assert [r[0] for r in ran] == ["quick", "slow"]
    assert ran[1][1].startswith("pcground-kernel-")


def test_frame_begins_after_an_idle_gap_only(monkeypatch):
    """A frame comes after an idle gap when at least IDLE_GAP_S passed since the last frame
    ended with the process using under half a core; not the first frame, not a frame right
    after the last one or after the caller's own work; between frames after_idle is False."""
    import pcground.runtime as rt

    now = {"wall": 100.0, "cpu": 5.0}
    monkeypatch.setattr(rt, "_clocks", lambda: (now["wall"], now["cpu"]))
    monkeypatch.delitem(rt._pool_state, "frame_end", raising=False)
    monkeypatch.setitem(rt._pool_state, "after_idle", False)
    gap = rt.IDLE_GAP_S

    def frame(wall_before, cpu_before):
        now["wall"] += wall_before
        now["cpu"] += cpu_before
        idle = rt.frame_begins()
        assert rt.after_idle() is idle
        now["wall"] += 0.004   # the frame itself: busy
        now["cpu"] += 0.004
        rt.frame_ends()
        assert rt.after_idle() is False
        return idle

    assert frame(1.0, 0.0) is False                   # the first frame: nothing to go by
    assert frame(0.0, 0.0) is False                   # right after the last one
    assert frame(gap * 0.5, 0.0) is False             # a gap shorter than IDLE_GAP_S
    assert frame(gap * 10, 0.0) is True               # a stream's gap: asleep
    assert frame(gap * 10, gap * 4.9) is True         # under half a core in the gap
    assert frame(gap * 10, gap * 5.1) is False        # the caller busy in between (other work)
    assert frame(0.1, 0.1) is False                   # e.g. Patchwork++ before the frame


def test_helper_jobs_after_an_idle_gap(two_free_cores, monkeypatch):
    """After an idle gap the steps needed soon run where their result is asked (run_beside,
    queue_beside) and a step needed late still starts on a helper thread (queue_late); within
    a run of frames all three start on the helper."""
    import threading

    rt = two_free_cores

    def where():
        return threading.current_thread().name

    for idle in (False, True):
        monkeypatch.setitem(rt._pool_state, "after_idle", idle)
        soon = [rt.run_beside(120_000, where), rt.queue_beside(120_000, where)]
        late = rt.queue_late(120_000, where)
        assert [j.started for j in soon] == [not idle, not idle] and late.started
        # (a result asked before the helper begins a job runs it here: waited for)
        names = [(j.started and _wait_taken(j._job), j.result())[1] for j in soon]
        assert _wait_taken(late._job)
        assert all(n.startswith("pcground-kernel") != idle for n in names), names
        assert late.result().startswith("pcground-kernel")
    # small clouds and a cap of 1 keep queue_late on the calling thread too
    assert not rt.queue_late(10, where).started
    rt.set_kernel_threads(1)
    assert rt.queue_late(120_000, where).result() == threading.current_thread().name


def test_segment_notes_every_frame_also_one_that_fails(urban_scan, monkeypatch):
    """GroundSegmenter.segment marks each frame's start and end (runtime.frame_begins /
    frame_ends), also where the frame raises, so a failed frame leaves after_idle False."""
    import pcground
    import pcground.runtime as rt

    calls = []
    real_begins, real_ends = rt.frame_begins, rt.frame_ends
    monkeypatch.setattr(rt, "frame_begins", lambda: calls.append("begins") or real_begins())
    monkeypatch.setattr(rt, "frame_ends", lambda: calls.append("ends") or real_ends())
    seg = pcground.make_segmenter("height")
    seg.segment(urban_scan[0])
    assert calls == ["begins", "ends"]
    calls.clear()
    monkeypatch.setitem(rt._pool_state, "after_idle", True)
    with pytest.raises(ValueError, match="shape"):
        seg.segment(np.zeros((5, 7), np.float32))
    assert calls == ["begins", "ends"] and rt.after_idle() is False
    # the CNN's batch of frames is one frame's worth of work: marked once around it
    calls.clear()
    cnn = pcground.make_segmenter("cnn")
    out = cnn.segment_batch([urban_scan[0], urban_scan[0]])
    assert len(out) == 2 and calls[0] == "begins" and calls[-1] == "ends"
    assert calls.count("begins") == calls.count("ends") and rt.after_idle() is False
