"""Resource caps: what a value in an input may make pcground allocate.

Every cap is a module attribute read at call time, so a program can raise or lower it
(``pcground.limits.MAX_RINGS = 2048``); each also takes its start value from an environment
variable of the same name with a ``PCGROUND_`` prefix (``PCGROUND_MAX_DECODED_BYTES=8e9``).
An input that would pass a cap is refused with a ``ValueError`` (a
:class:`~pcground.io.FormatError` for files) that names the cap, before anything is
allocated.

==========================  ===============  ====================================================
cap                         default          bounds
==========================  ===============  ====================================================
``MAX_RINGS``               1024             ring ids (0 .. MAX_RINGS - 1): rows of every ring
                                             image (no rotating LiDAR has more than 512 beams)
``MAX_COLUMNS``             65536            azimuth bins of an encoding
``MAX_GRID_CELLS``          4194304 (2^22)   cells of a method's grid per frame (rings x columns,
                                             polar or square cells), ~32 MiB per float64 array
``MAX_MRF_STATES``          33554432 (2^25)  MRF cells x height labels (the LBP messages)
``MAX_DECODED_BYTES``       1 GiB            bytes one file may decode to (points x record size,
                                             LZF output, ``.npy`` bodies, ASCII values x 8)
==========================  ===============  ====================================================
"""

from __future__ import annotations

import os

__all__ = ["MAX_RINGS", "MAX_COLUMNS", "MAX_GRID_CELLS", "MAX_MRF_STATES",
           "MAX_DECODED_BYTES", "check"]


def _env(name: str, default: int) -> int:
    raw = os.environ.get(f"PCGROUND_{name}")
    if raw is None:
        return default
    try:
        value = int(float(raw))
    except ValueError:
        raise ValueError(f"PCGROUND_{name}={raw!r} is not a number") from None
    if value < 1:
        raise ValueError(f"PCGROUND_{name}={raw!r} must be >= 1")
    return value


MAX_RINGS = _env("MAX_RINGS", 1024)
MAX_COLUMNS = _env("MAX_COLUMNS", 65536)
MAX_GRID_CELLS = _env("MAX_GRID_CELLS", 1 << 22)
MAX_MRF_STATES = _env("MAX_MRF_STATES", 1 << 25)
MAX_DECODED_BYTES = _env("MAX_DECODED_BYTES", 1 << 30)


def check(name: str, value: float, what: str) -> None:
    """Raise ``ValueError`` when ``value`` exceeds cap ``name`` (e.g. ``"MAX_GRID_CELLS"``)."""
    cap = globals()[name]
    if value > cap:
        raise ValueError(f"{what} is {value:.0f}, above the cap pcground.limits.{name} = {cap} "
                         f"(raise it, or PCGROUND_{name}, if this input is genuine)")
