"""The kernels of the default method's first call avoid numba implementations that every
process compiles on first use (read from the source: nothing is compiled here).

numba caches a kernel's machine code on disk, but not the implementations of the numpy
functions and builtins it calls: a process that compiles a kernel (an empty cache) compiles
each of those too, once per argument types. In a cold first call of the CNN they were 37
compiles, 1.8 s of 9.5 s (docs/speed.md, 2026-12-24): ``np.zeros`` (with its fill), a 2-D
``np.empty``, ``np.empty`` without a dtype, ``np.full``, ``np.argmax`` and the ``min`` /
``max`` / ``int`` builtins. The kernels allocate with a 1-D ``np.empty`` of an explicit dtype
(reshaped where 2-D, zeroed by ``a[:] = 0``), write minima / maxima out as comparisons and
truncate with ``np.int64(x)`` (a cast); squares are products (``x ** 2`` compiles numba's
integer power, 58 ms).

No kernel there is declared ``inline="always"``: numba's own inlining types and lowers the
callee's IR again inside every caller, and LLVM inlines small callees anyway. Without it the
first call's kernels compiled 0.7-1.4 s faster in all (three pairs of cold processes,
docs/speed.md, 2026-12-24 23:50), and ran as fast.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

KERNELS = Path(__file__).resolve().parents[2] / "pcground" / "_kernels"
#: numpy functions whose numba implementation compiles in every process that uses it
AVOIDED_NP = {"zeros", "ones", "full", "zeros_like", "ones_like", "full_like", "argmax",
              "argmin"}


def _first_call_modules() -> set[str]:
    """The kernel modules of the default method's first call (first_call.json)."""
    data = json.loads((KERNELS / "first_call.json").read_text())
    return {entry[0] for entry in data["methods"]["cnn"]}


def _is_njit(dec: ast.expr) -> bool:
    f = dec.func if isinstance(dec, ast.Call) else dec
    return isinstance(f, ast.Name) and f.id == "njit"


def avoided_calls(source: str) -> list[str]:
    """``name:line what`` for every call in an ``@njit`` function of ``source`` that numba
    compiles per process (see the module docstring)."""
    found = []
    for fn in ast.walk(ast.parse(source)):
        if not (isinstance(fn, ast.FunctionDef) and any(map(_is_njit, fn.decorator_list))):
            continue
        for dec in fn.decorator_list:
            if isinstance(dec, ast.Call) and _is_njit(dec) and any(
                    k.arg == "inline" and not (isinstance(k.value, ast.Constant)
                                               and k.value.value == "never")
                    for k in dec.keywords):
                found.append(f"{fn.name}:{dec.lineno} numba inlining")
        for node in ast.walk(fn):
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
                found.append(f"{fn.name}:{node.lineno} the power operator")
                continue
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            what = None
            if isinstance(f, ast.Name) and f.id in ("min", "max", "int"):
                what = f"builtin {f.id}()"
            elif isinstance(f, ast.Attribute) and f.attr == "view":
                what = "an array's view()"
            elif (isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name)
                  and f.value.id == "np"):
                if f.attr in AVOIDED_NP:
                    what = f"np.{f.attr}"
                elif f.attr == "empty":
                    if node.args and isinstance(node.args[0], ast.Tuple):
                        what = "np.empty of a shape tuple"
                    elif len(node.args) < 2 and not any(k.arg == "dtype"
                                                        for k in node.keywords):
                        what = "np.empty without a dtype"
            if what:
                found.append(f"{fn.name}:{node.lineno} {what}")
    return found


def test_the_first_calls_kernels_avoid_per_process_implementations():
    modules = _first_call_modules()
    assert {"cloud", "rings", "mount", "encoding", "refine"} <= modules
    bad = {m: avoided_calls((KERNELS / f"{m}.py").read_text()) for m in sorted(modules)}
    bad = {m: v for m, v in bad.items() if v}
    assert bad == {}, f"calls that numba compiles in every process: {bad}"


def test_the_check_finds_each_kind():
    src = '''
@njit(cache=True)
def k(n, a, b):
    x = np.zeros(n, dtype=np.int64)
    y = np.empty((n, 3), dtype=np.float32)
    z = np.empty(n)
    w = np.full(n, 1.0)
    i = np.argmax(x) + z.view(np.int64)[0]
    return min(a, b) + max(a, b) + int(a) + a ** 2

@njit(cache=True, inline="always")
def inlined(a):
    return a

@njit(inline="never")
def not_inlined(a):
    return a

def not_a_kernel(n):
    return np.zeros(n), min(1, 2)

@njit
def fine(n):
    a = np.empty(n * 3, dtype=np.float32).reshape((n, 3))
    a[:] = 0
    return np.empty(n, np.int64), np.int64(2.5)
'''
    found = sorted(f.split(" ", 1)[1] for f in avoided_calls(src))
    assert found == sorted(["np.zeros", "np.empty of a shape tuple", "np.empty without a dtype",
                            "np.full", "np.argmax", "builtin min()", "builtin max()",
                            "builtin int()", "numba inlining", "the power operator",
                            "an array's view()"])
