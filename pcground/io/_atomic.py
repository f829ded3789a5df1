"""Atomic file writing: write to a temporary file in the target folder, fsync, rename."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, *, protect: tuple = ()) -> Iterator[BinaryIO]:
    """Open ``path`` for binary writing so that it appears whole or not at all.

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
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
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
