"""The helper process that compiles a method's kernels from the far end of its path
(pcground._kernels.prewarm): its kernel list matches the code, what it compiles is what the
method then loads from the cache, and it starts only where it can help."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import textwrap

import pytest

from pcground._kernels import prewarm


def _env(**extra: str) -> dict:
    env = dict(os.environ, PCGROUND_AOT="0", PCGROUND_PREWARM="0", **extra)
    env.pop("NUMBA_CPU_NAME", None)
    return env


# the scan the list was recorded on, made in the test process: the child processes run no
# kernel but the method's own (the simulator has kernels of its own)
_SCAN = """
import sys
import numpy as np
points = np.load(sys.argv[2])
"""


@pytest.fixture(scope="module")
def scan_file(tmp_path_factory):
    import numpy as np

    from pcground.warmup import first_call_scan

    path = tmp_path_factory.mktemp("prewarm") / "scan.npy"
    np.save(path, first_call_scan())
    return str(path)


def test_the_list_names_each_methods_first_call_kernels(scan_file):
    """Run each listed method in a fresh process of its own (numba's JIT) and compare the
    kernel signatures it used with its list: a changed kernel signature or path fails here
    until ``python -m pcground.warmup --record-first-call`` writes the list again."""
    listed = prewarm.manifest()
    assert {"cnn", "height", "polar_grid", "mrf"} <= set(listed)
    assert len(listed["cnn"]) >= 10
    code = _SCAN + textwrap.dedent("""
        import json, sys
        from numba.core.registry import CPUDispatcher
        from pcground import make_segmenter
        from pcground._kernels.aot import _type_key

        make_segmenter(sys.argv[1]).segment(points)
        held = []
        for modname, mod in list(sys.modules.items()):
            if mod is None or not modname.startswith("pcground._kernels."):
                continue
            for name, disp in list(vars(mod).items()):
                if (isinstance(disp, CPUDispatcher) and not name.startswith("_")
                        and disp.py_func.__module__ == modname):
                    held += [[modname.rsplit(".", 1)[1], name, [_type_key(t) for t in sig]]
                             for sig in disp.signatures]
        print(json.dumps(held))
    """)
    procs = {m: subprocess.Popen([sys.executable, "-c", code, m, scan_file], env=_env(), text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for m in sorted(listed)}
    fix = "; run python -m pcground.warmup --record-first-call"
    for method, proc in procs.items():
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
        held = {json.dumps(e) for e in json.loads(out.strip().splitlines()[-1])}
        names = [json.dumps(e) for e in listed[method]]
        assert len(set(names)) == len(names), f"{method}: an entry twice"
        missing = set(names) - held
        assert not missing, f"{method} no longer calls {sorted(missing)}{fix}"
        unlisted = held - set(names)
        assert not unlisted, f"{method} calls kernels its list lacks: {sorted(unlisted)}{fix}"


def test_the_helper_compiles_what_the_method_then_loads(tmp_path, scan_file):
    """From an empty cache the helper compiles the list from its end; a second helper stops
    at once (the first kernel it tries is cached); the method itself then loads every listed
    kernel from the cache and compiles none of them."""
    env = _env(NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    listed = prewarm.manifest()["height"]
    run = [sys.executable, "-m", "pcground._kernels.prewarm", "--compile", "height"]
    first = subprocess.run(run, env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    # the list from its end, then the kernels a caller computes in numpy meanwhile
    later = [f"{m}.{n}" for m, n, _ in listed if (m, n) in prewarm.DEFERRED]
    assert later, "the height method's first call has no deferred kernel"
    assert json.loads(first.stdout) == [f"{m}.{n}" for m, n, _ in reversed(listed)
                                        if (m, n) not in prewarm.DEFERRED] + later
    again = subprocess.run(run, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout) == []
    code = _SCAN + textwrap.dedent("""
        import importlib, json, sys
        from pcground import make_segmenter
        make_segmenter("height").segment(points)
        stats = {}
        for module, name, _ in json.loads(sys.argv[1]):
            d = getattr(importlib.import_module("pcground._kernels." + module), name)
            stats[module + "." + name] = [sum(d.stats.cache_hits.values()),
                                          sum(d.stats.cache_misses.values())]
        print(json.dumps(stats))
    """)
    res = subprocess.run([sys.executable, "-c", code, json.dumps(listed), scan_file], env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    stats = json.loads(res.stdout.strip().splitlines()[-1])
    assert all(hits >= 1 and misses == 0 for hits, misses in stats.values()), stats


def test_the_helper_stops_when_its_parent_is_gone():
    assert prewarm.compile_kernels("height", parent=-1) == []
    assert prewarm.compile_kernels("no such method") == []


def test_the_helper_command_runs():
    """The command line that :func:`start` launches (environment and path included) runs to
    its end: with this session's cache it finds the first kernel cached, or fills the cache."""
    proc = prewarm._spawn("height")
    assert proc.wait(timeout=600) == 0


def test_cold_reads_numbas_cache_index(tmp_path, monkeypatch):
    mod = tmp_path / "prewarm_probe_kernel.py"
    mod.write_text("import numba\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    probe = importlib.import_module("prewarm_probe_kernel")
    assert prewarm._cold(probe.twice) is True
    assert probe.twice(3) == 6  # compiled and written to the cache
    assert prewarm._cold(probe.twice) is False
    assert prewarm._cold(object()) is None


class _Proc:
    pid = 12345

    def __init__(self, running: bool = True):
        self.running = running

    def poll(self):
        return None if self.running else 0

    def wait(self):
        return 0


@pytest.fixture
def fake(monkeypatch):
    """start() with everything it asks faked to 'go'; returns the list of spawned methods."""
    from pcground import runtime
    from pcground._kernels import aot

    monkeypatch.setattr(prewarm, "_state", {"checked": set(), "proc": None,
                                            "manifest": prewarm.manifest()})
    monkeypatch.delenv(prewarm.ENV, raising=False)
    monkeypatch.setattr(aot, "status", lambda: {"used": False})
    monkeypatch.setattr(runtime, "available_cores", lambda: 2)
    monkeypatch.setattr(runtime, "_kernel_cap", lambda: 2)
    monkeypatch.setattr(prewarm, "_cold", lambda disp: True)
    spawned: list[str] = []

    def spawn(method):
        spawned.append(method)
        return _Proc(running=False)

    monkeypatch.setattr(prewarm, "_spawn", spawn)
    return monkeypatch, spawned


def test_start_where_it_helps_once_per_method(fake):
    mp, spawned = fake
    assert prewarm.start("cnn") is True
    assert prewarm.start("cnn") is False  # asked once per method
    assert prewarm.start("height") is True
    assert spawned == ["cnn", "height"]
    prewarm._state["proc"] = _Proc(running=True)
    assert prewarm.start("polar_grid") is False  # one helper at a time
    assert spawned == ["cnn", "height"]
    prewarm._state["proc"].running = False      # ... and asked again once it has ended
    assert prewarm.start("polar_grid") is True
    assert spawned == ["cnn", "height", "polar_grid"]


@pytest.mark.parametrize("case", ["env", "aot", "cores", "cap", "warm", "unknown-cache", "method",
                                  "executable", "spawn-fails"])
def test_start_not_where_it_cannot_help(fake, case):
    from pcground import runtime
    from pcground._kernels import aot

    mp, spawned = fake
    method = "cnn"
    if case == "env":
        mp.setenv(prewarm.ENV, "0")
    elif case == "aot":
        mp.setattr(aot, "status", lambda: {"used": True})
    elif case == "cores":
        mp.setattr(runtime, "available_cores", lambda: 1)
    elif case == "cap":
        mp.setattr(runtime, "_kernel_cap", lambda: 1)
    elif case == "warm":
        mp.setattr(prewarm, "_cold", lambda disp: False)
    elif case == "unknown-cache":
        mp.setattr(prewarm, "_cold", lambda disp: None)
    elif case == "method":
        method = "not-a-listed-method"
    elif case == "executable":
        mp.setattr(sys, "executable", "/usr/bin/uwsgi")
    elif case == "spawn-fails":
        def broken(m):
            raise OSError("no such file")

        mp.setattr(prewarm, "_spawn", broken)
    assert prewarm.start(method) is False
    assert spawned == []
    # decided once per method and process (the environment variable is read every time)
    assert (method in prewarm._state["checked"]) == (case != "env")


def test_make_segmenter_starts_the_helper(monkeypatch):
    import pcground

    asked: list[str] = []
    monkeypatch.setattr(prewarm, "start", lambda m: asked.append(m) or False)
    pcground.make_segmenter("height")
    pcground.make_segmenter()
    assert asked == ["height", pcground.default_method()]


def test_recording_gives_the_shipped_list(tmp_path):
    """The recorder (a fresh process with an empty cache) writes, for one method, the entries
    and the order of the shipped list."""
    from pcground.warmup import record_first_call

    path = tmp_path / "first_call.json"
    data = record_first_call(["height"], path=str(path))
    assert json.loads(path.read_text()) == data
    assert data["format"] == prewarm.FORMAT
    assert data["methods"]["height"] == prewarm.manifest()["height"]


def test_one_helper_per_cache_folder(tmp_path):
    """While another process holds the helpers' lock in the cache folder, a helper compiles
    nothing; once the lock is free it compiles."""
    fcntl = pytest.importorskip("fcntl")
    cache = tmp_path / "cache"
    cache.mkdir()
    env = _env(NUMBA_CACHE_DIR=str(cache))
    run = [sys.executable, "-m", "pcground._kernels.prewarm", "--compile", "height"]
    with open(cache / prewarm.LOCK_NAME, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        busy = subprocess.run(run, env=env, capture_output=True, text=True, timeout=600)
    assert busy.returncode == 0, busy.stderr
    assert json.loads(busy.stdout) == []
    assert not list(cache.rglob("*.nbi"))  # nothing compiled into the cache
    free = subprocess.run(run, env=env, capture_output=True, text=True, timeout=600)
    assert free.returncode == 0, free.stderr
    assert len(json.loads(free.stdout)) == len(prewarm.manifest()["height"])


def test_the_helper_imports_what_this_process_imports(monkeypatch, tmp_path):
    """The helper's environment: numba's cache folder of this process, this process's import
    path in its order with this copy of pcground first, and no helper of its own."""
    import pcground

    monkeypatch.syspath_prepend(str(tmp_path))
    env = prewarm._environment()
    path = env["PYTHONPATH"].split(os.pathsep)
    assert path[0] == os.path.dirname(os.path.dirname(pcground.__file__))
    assert path.index(str(tmp_path)) < path.index(os.path.dirname(os.__file__))
    assert len(path) == len(set(path))
    assert env[prewarm.ENV] == "0"
    from numba.core import config

    assert env.get("NUMBA_CACHE_DIR", "") == (str(config.CACHE_DIR) if config.CACHE_DIR
                                              else os.environ.get("NUMBA_CACHE_DIR", ""))


def test_the_caller_waits_for_the_kernel_the_helper_is_compiling(tmp_path, monkeypatch):
    """Where the helper's mark file names a kernel, a caller reaching that kernel waits until
    the helper is past it (or has ended, or the timeout); at another kernel, or with no
    helper, it does not wait."""
    import threading
    import time

    mark = tmp_path / prewarm.MARK_NAME
    monkeypatch.setattr(prewarm, "_mark_path", lambda: str(mark))
    proc = _Proc(running=True)
    monkeypatch.setitem(prewarm._state, "proc", proc)
    assert prewarm.helper_running()
    prewarm._write_mark(str(mark), "encoding.bin_points")
    assert mark.read_text() == f"encoding.bin_points\n{os.getpid()}\n"
    t0 = time.monotonic()
    assert prewarm.wait_for_helper("refine", "gate_scores") is False   # another kernel
    assert time.monotonic() - t0 < 0.05

    def move_on():
        time.sleep(0.15)
        prewarm._write_mark(str(mark), "encoding.finish_image")

    threading.Thread(target=move_on).start()
    t0 = time.monotonic()
    assert prewarm.wait_for_helper("encoding", "bin_points") is True
    assert 0.1 < time.monotonic() - t0 < 2.0
    # the helper ends with the mark still naming the kernel: no wait past its end
    prewarm._write_mark(str(mark), "encoding.bin_points")
    threading.Timer(0.1, lambda: setattr(proc, "running", False)).start()
    t0 = time.monotonic()
    assert prewarm.wait_for_helper("encoding", "bin_points") is True
    assert time.monotonic() - t0 < 2.0
    assert prewarm.wait_for_helper("encoding", "bin_points") is False   # no helper now
    # and never longer than the timeout
    proc.running = True
    t0 = time.monotonic()
    assert prewarm.wait_for_helper("encoding", "bin_points", timeout_s=0.1) is True
    assert time.monotonic() - t0 < 1.0
    prewarm._write_mark(str(mark), None)
    assert not mark.exists()
    prewarm._write_mark(str(mark), None)   # nothing to remove: no error


def test_the_helper_names_each_kernel_while_it_compiles_it(tmp_path, monkeypatch):
    seen = []

    class Disp:
        class stats:
            cache_hits = {"sig": 0}

        def compile(self, sig):
            seen.append(prewarm._read_mark(str(tmp_path / prewarm.MARK_NAME)))

    monkeypatch.setattr(prewarm, "_mark_path", lambda: str(tmp_path / prewarm.MARK_NAME))
    monkeypatch.setattr(prewarm, "_dispatcher", lambda module, name: Disp())
    monkeypatch.setattr(prewarm, "_numba_type", lambda key: key)
    monkeypatch.setitem(prewarm._state, "manifest",
                        {"m": [["a", "one", []], ["b", "two", []]]})
    assert prewarm.compile_kernels("m") == ["b.two", "a.one"]
    assert seen == ["b.two", "a.one"]
    assert not (tmp_path / prewarm.MARK_NAME).exists()   # removed at the end


def test_the_helper_compiles_the_deferred_kernels_after_the_meeting(tmp_path, monkeypatch):
    """The kernels of :data:`prewarm.DEFERRED` are skipped on the way from the end of the
    list and compiled once the helper meets a kernel the caller compiled (or reaches the
    front), in the list's order; none after the parent has gone."""
    compiled, cached = [], {"b.two"}

    class Disp:
        def __init__(self, key):
            self.key = key
            self.stats = type("S", (), {"cache_hits": {"sig": 0}})()

        def compile(self, sig):
            if self.key in cached:
                self.stats.cache_hits["sig"] += 1
            else:
                compiled.append(self.key)

    monkeypatch.setattr(prewarm, "_mark_path", lambda: None)
    monkeypatch.setattr(prewarm, "_dispatcher", lambda module, name: Disp(f"{module}.{name}"))
    monkeypatch.setattr(prewarm, "_numba_type", lambda key: key)
    monkeypatch.setattr(prewarm, "DEFERRED", frozenset({("a", "one"), ("c", "three")}))
    monkeypatch.setitem(prewarm._state, "manifest", {"m": [
        ["a", "one", []], ["b", "two", []], ["c", "three", []], ["d", "four", []]]})
    # from the end: d.four compiled, c.three skipped, b.two cached (the meeting); then the
    # deferred ones in the list's order
    assert prewarm.compile_kernels("m") == ["d.four", "a.one", "c.three"]
    assert compiled == ["d.four", "a.one", "c.three"]
    compiled.clear()
    cached.clear()   # nothing cached: the whole list, the deferred ones last
    assert prewarm.compile_kernels("m") == ["d.four", "b.two", "a.one", "c.three"]
    compiled.clear()
    assert prewarm.compile_kernels("m", parent=-1) == [] and compiled == []   # gone at once
    # the parent gone during the walk (a process that segmented one frame and ended): the
    # walk stops there, and the deferred kernels are compiled all the same (it computed them
    # in numpy; the next process finds them cached)
    real = os.getppid()
    ppids = iter([real, real, -5])   # a fourth question would raise StopIteration
    monkeypatch.setattr(prewarm.os, "getppid", lambda: next(ppids))
    cached.add("b.two")
    compiled.clear()
    assert prewarm.compile_kernels("m", parent=real) == ["d.four", "a.one", "c.three"]


def test_kernels_wait_once_for_the_helper_then_are_the_dispatcher(monkeypatch):
    from pcground._kernels import aot
    from pcground._kernels.encoding import bin_points

    waits = []
    monkeypatch.setattr(aot, "_load", lambda: (None, {}, "off"))
    monkeypatch.setattr(aot, "_handles", {})
    monkeypatch.setattr(aot, "_helper", (lambda: True, lambda m, n: waits.append((m, n))))
    k = aot.kernels("encoding", "bin_points")
    assert isinstance(k, aot._Cold) and k.disp is bin_points
    assert k.py_func is bin_points.py_func             # the dispatcher's attributes
    assert repr(k).startswith("<kernel encoding.bin_points")
    calls = []
    k.disp = lambda *a: calls.append(a) or "done"       # no compile in this test
    assert k(1, 2) == "done" and calls == [(1, 2)]
    assert waits == [("encoding", "bin_points")]
    assert aot.kernels("encoding", "bin_points") is not k    # the dispatcher from now on
    assert k(3) == "done" and waits == [("encoding", "bin_points")]   # waited once
    # no helper running, or none started: the dispatcher itself from the start
    for helper in ((lambda: False, None), None):
        monkeypatch.setattr(aot, "_helper", helper)
        monkeypatch.setattr(aot, "_handles", {})
        assert aot.kernels("encoding", "bin_points") is bin_points


def test_starting_the_helper_hands_its_wait_to_the_kernels(fake):
    from pcground._kernels import aot

    mp, spawned = fake
    mp.setattr(aot, "_helper", None)
    assert prewarm.start("cnn") is True
    assert aot._helper == (prewarm.helper_running, prewarm.wait_for_helper)
