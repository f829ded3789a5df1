"""Atomic file writing: write to a temporary file in the target folder, fsync, rename."""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def _umask() -> int:
    """The process umask, read without changing it where the system allows."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)  # pragma: no cover - not Linux
    os.umask(old)
    return old


def _final_mode(path: Path) -> int:
    """The mode a replaced file keeps, or the one a plain ``open()`` would give a new one."""
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except OSError:
        return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, *, protect: tuple = ()) -> Iterator[BinaryIO]:
    """Open ``path`` for binary writing so that it appears whole or not at all.

    The file gets the mode a plain ``open()`` would give it (``0o666 & ~umask``), or keeps the
    mode of the file it replaces. An interrupted write leaves at most a hidden
    ``.<name>.<random>.tmp`` beside the target (``--resume`` removes those).

    Parameters
    ----------
    path : path-like
        Destination. Its folder is created when missing.
    protect : tuple of path-like
        Paths that must never be overwritten (e.g. the input a label file belongs to); writing
        to one of them raises ``ValueError``.
    """
    path = Path(path)
    for p in protect:
        if p is not None and Path(p).exists() and path.exists() and path.samefile(p):
            raise ValueError(f"refusing to overwrite input file {p}")
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = _final_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, protect: tuple = ()) -> Path:
    """Write ``data`` to ``path`` atomically; return the path."""
    with atomic_open(path, protect=protect) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, *, protect: tuple = ()) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; return the path."""
    return atomic_write_bytes(path, text.encode("utf-8"), protect=protect)
