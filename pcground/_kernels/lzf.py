"""LZF decompression (the codec of PCD ``DATA binary_compressed``)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def lzf_decompress(src: np.ndarray, out: np.ndarray) -> int:
    """Decompress LZF bytes ``src`` into ``out``.

    Returns the number of bytes written, or -1 for a corrupt stream (a back reference before
    the start, or output/input overrun). Never reads or writes out of bounds.
    """
    ip = 0
    op = 0
    n_in = src.shape[0]
    n_out = out.shape[0]
    while ip < n_in:
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > n_in or op + length > n_out:
                return -1
            for k in range(length):
                out[op + k] = src[ip + k]
            ip += length
            op += length
        else:  # back reference
            length = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if length == 7:
                if ip >= n_in:
                    return -1
                length += np.int64(src[ip])
                ip += 1
            if ip >= n_in:
                return -1
            ref -= np.int64(src[ip])
            ip += 1
            length += 2
            if ref < 0 or op + length > n_out:
                return -1
            for k in range(length):  # byte by byte: source and target may overlap
                out[op + k] = out[ref + k]
            op += length
    return op


@njit(cache=True, nogil=True)
def _flush_literals(src, start, stop, out, op):
    while start < stop:
        run = min(32, stop - start)
        if op + 1 + run > out.shape[0]:
            return -1
        out[op] = run - 1
        op += 1
        for k in range(run):
            out[op + k] = src[start + k]
        op += run
        start += run
    return op


@njit(cache=True, nogil=True)
def lzf_compress(src: np.ndarray, out: np.ndarray) -> int:
    """Compress ``src`` into ``out`` (LZF, hash-chain-free greedy matcher).

    ``out`` must hold at least ``len(src) + len(src) // 32 + 16`` bytes. Returns the number of
    bytes written, or -1 when ``out`` is too small.
    """
    n = src.shape[0]
    table = np.full(1 << 14, -1, dtype=np.int64)
    ip = 0
    lit = 0
    op = 0
    while ip + 2 < n:
        h = ((np.int64(src[ip]) << 16) | (np.int64(src[ip + 1]) << 8) | np.int64(src[ip + 2]))
        h = ((h * 2654435761) >> 10) & ((1 << 14) - 1)
        ref = table[h]
        table[h] = ip
        off = ip - ref - 1
        if (ref >= 0 and off < 8192 and src[ref] == src[ip] and src[ref + 1] == src[ip + 1]
                and src[ref + 2] == src[ip + 2]):
            maxlen = min(264, n - ip)
            length = 3
            while length < maxlen and src[ref + length] == src[ip + length]:
                length += 1
            op = _flush_literals(src, lit, ip, out, op)
            if op < 0 or op + 3 > out.shape[0]:
                return -1
            code = length - 2
            if code < 7:
                out[op] = (code << 5) | (off >> 8)
                op += 1
            else:
                out[op] = (7 << 5) | (off >> 8)
                out[op + 1] = code - 7
                op += 2
            out[op] = off & 0xFF
            op += 1
            ip += length
            lit = ip
        else:
            ip += 1
    return _flush_literals(src, lit, n, out, op)
