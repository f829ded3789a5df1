"""Private numba kernels: pure functions over contiguous arrays.

Wrappers in the public modules validate and cast inputs (float32 xyz, int32 rings, ...) before
calling a kernel, so every kernel compiles once per signature and is cached on disk
(``NUMBA_CACHE_DIR``). Kernels never index out of bounds: every index they write through is
range-checked inside the kernel.
"""
