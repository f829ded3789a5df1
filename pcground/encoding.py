"""The paper's encoding of a scan into a dense ring x azimuth matrix, and back-projection.

Velas et al., Sec. III-A, in this library's frame (z up):

* bin ``b(r, c)``: ``r`` the ring id, ``c = floor((atan2(y, x) + pi) / (2 pi / C))`` (clamped
  to ``C - 1``), ``C`` columns (paper: 360, one degree);
* each non-empty bin holds the mean over its points of ``[z, d = ||(x, y)||, intensity]``;
* channels are normalised (eq. 7): ``z / H`` (H = 3 m), ``log(d)``, intensity as given (the
  readers of :mod:`pcground.io` rescale 0-255 sensors to [0, 1]);
* empty bins are linearly interpolated from their neighbourhood, along the ring first (the
  +-180 deg seam is continuous), then across rings; ``RangeImage.valid`` marks the bins that
  had points so that training can ignore the others.

Back-projection gives each point the value of its bin. Points without a bin (invalid points,
rings outside the image) get ``fill`` (default ``nan``; the CNN segmenter uses 0, "not
ground").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .cloud import as_cloud
from .rings import rings_of
from .sensors import SensorProfile, get_sensor

__all__ = ["RangeImage", "encode", "encode_batch", "backproject", "CHANNELS", "EXTRA_CHANNELS",
           "HEIGHT_NORM"]

#: Channel names of :attr:`RangeImage.data`.
CHANNELS = ("height", "log_range", "intensity")
#: Channels :func:`encode` can add after :data:`CHANNELS` (``extra=``), each 0 in empty bins:
#: ``valid`` 1 where the bin received points (the others are interpolated), ``z_range`` the
#: height span of the bin's points over H, ``log_count`` log(1 + points in the bin).
EXTRA_CHANNELS = ("valid", "z_range", "log_count")
#: The paper's height normalisation H, metres.
HEIGHT_NORM = 3.0


@dataclass(frozen=True)
class RangeImage:
    """A scan encoded as a dense (channels, rings, columns) matrix.

    Attributes
    ----------
    data : float32 (3 + k, R, C)
        Channels ``[z / H, log(d), intensity]`` (:data:`CHANNELS`), empty bins interpolated,
        then the ``k`` extra channels asked for (:data:`EXTRA_CHANNELS`).
    valid : bool (R, C)
        Bins that received at least one point.
    counts : int32 (R, C)
        Points per bin.
    index : int32 (N,)
        Flat bin ``r * C + c`` of each input point, -1 for points without a bin.
    rings : int32 (N,)
        Ring id used for each point.
    height_norm : float
        H used for the height channel, metres.
    """

    data: np.ndarray
    valid: np.ndarray
    counts: np.ndarray
    index: np.ndarray
    rings: np.ndarray
    height_norm: float = HEIGHT_NORM

    @property
    def shape(self) -> tuple[int, int]:
        """(rings, columns)."""
        return self.valid.shape

    @property
    def n_rings(self) -> int:
        return int(self.valid.shape[0])

    @property
    def columns(self) -> int:
        return int(self.valid.shape[1])


def encode(
    cloud,
    columns: int = 360,
    sensor: str | SensorProfile = "HDL-64E",
    rings: np.ndarray | None = None,
    *,
    n_rings: int | None = None,
    height_norm: float = HEIGHT_NORM,
    height_offset: float = 0.0,
    extra: Sequence[str] = (),
) -> RangeImage:
    """Encode a scan into a :class:`RangeImage`.

    Parameters
    ----------
    cloud : anything :func:`pcground.as_cloud` accepts
    columns : int
        Azimuth bins C (paper 360; e.g. 512, 1024, 2048).
    sensor : str or SensorProfile
        Gives the ring count (rows) and ring recovery when the cloud has no ``ring``.
    rings : int array (N,), optional
        Ring id per point (top beam 0), overriding the cloud's.
    n_rings : int, optional
        Rows R; default the sensor's beam count. Points with ring ids >= R get no bin.
    height_norm : float
        H of eq. 7, metres.
    height_offset : float
        Added to z before normalising (e.g. to simulate another mount height), metres.
    extra : sequence of str
        Channels added after the paper's three, in this order (:data:`EXTRA_CHANNELS`).

    Returns
    -------
    RangeImage
    """
    if not isinstance(columns, (int, np.integer)) or columns < 1 or columns > 1 << 16:
        raise ValueError(f"columns must be an integer in [1, 65536], got {columns!r}")
    if not np.isfinite(height_norm) or height_norm <= 0:
        raise ValueError(f"height_norm must be positive, got {height_norm!r}")
    extra = check_extra(extra)
    from ._kernels import kernel_or_form, kernels

    # (numpy forms while a kernel helper compiles them: the first call of a cold cache)
    bin_points = kernel_or_form("encoding", "bin_points")
    finish_image = kernel_or_form("encoding", "finish_image")

    c = as_cloud(cloud)
    prof = get_sensor(sensor)
    r_count = prof.n_beams if n_rings is None else int(n_rings)
    if r_count < 1:
        raise ValueError(f"n_rings must be >= 1, got {n_rings!r}")
    from . import limits

    limits.check("MAX_RINGS", r_count, "n_rings")
    limits.check("MAX_GRID_CELLS", r_count * int(columns), "range image rings x columns")
    # the azimuth positions (of x and y alone: a height offset leaves them) on a helper thread
    # where one is free, beside the ring recovery, unless a caller started them already
    positions = _positions_beside(c, int(columns))
    rg = rings_of(c, prof, rings) if len(c) else np.zeros(0, np.int32)
    xyz = c.xyz
    if height_offset:
        xyz = np.ascontiguousarray(xyz + np.float32([0.0, 0.0, height_offset]))
    inten = c.intensity if c.intensity is not None else np.zeros(len(c), np.float32)
    valid = np.ascontiguousarray(c.valid, dtype=np.bool_)
    pos, rng = positions.result()
    index, sums, counts = bin_points(xyz, np.ascontiguousarray(inten, np.float32), rg, valid,
                                     r_count, int(columns), pos, rng)
    data = np.empty((3 + len(extra), r_count, int(columns)), dtype=np.float32)
    vmask = np.empty((r_count, int(columns)), dtype=np.bool_)
    finish_image(sums, counts, float(height_norm), data[:3], vmask)
    shape = (r_count, int(columns))
    for k, name in enumerate(extra):
        if name == "valid":
            data[3 + k] = vmask
        elif name == "z_range":
            span = kernels("encoding", "bin_z_range")(xyz, index, r_count * int(columns))
            data[3 + k] = span.reshape(shape) / np.float32(height_norm)
        else:  # log_count
            data[3 + k] = np.log1p(counts.reshape(shape).astype(np.float32))
    return RangeImage(data, vmask, counts.reshape(shape), index, rg, float(height_norm))


#: ``Cloud.meta`` key of azimuth positions computed ahead: ``(xyz, columns, job)``, ``job`` a
#: :func:`pcground.runtime.queue_beside` job of the kernel ``azimuth_positions`` on ``xyz``
#: (the CNN starts it during the sensor detection).
AZIMUTH_AHEAD = "_azimuth"


def _positions_beside(c, columns: int):
    """The fractional columns and horizontal ranges of the points of ``c`` (what
    :func:`encode` bins) as a job whose ``result()`` gives them: the one computed ahead
    (:data:`AZIMUTH_AHEAD`) where it is of this very array and column count, else one started
    now on a helper thread where :func:`pcground.runtime.run_beside` finds a core free (run at
    ``result()`` otherwise)."""
    from ._kernels import kernel_or_form
    from .runtime import run_beside

    ahead = c.meta.get(AZIMUTH_AHEAD)
    if ahead is not None and ahead[0] is c.xyz and ahead[1] == columns:
        return ahead[2]
    return run_beside(len(c), kernel_or_form("encoding", "azimuth_positions"), c.xyz, columns)


def check_extra(extra: Sequence[str]) -> tuple[str, ...]:
    """``extra`` as a tuple of known, distinct :data:`EXTRA_CHANNELS` names.

    Raises
    ------
    ValueError
        An unknown or repeated name (the message lists the valid ones).
    """
    if isinstance(extra, str):
        raise ValueError(f"extra channels must be a sequence of names, got the string {extra!r}")
    out = tuple(str(e) for e in extra)
    bad = [e for e in out if e not in EXTRA_CHANNELS]
    if bad or len(set(out)) != len(out):
        raise ValueError(f"extra channels {list(out)}: each once, out of "
                         f"{', '.join(EXTRA_CHANNELS)}")
    return out


def encode_batch(clouds: Sequence, columns: int = 360, sensor: str | SensorProfile = "HDL-64E",
                 **kwargs) -> tuple[np.ndarray, np.ndarray, list[RangeImage]]:
    """Encode B frames for one network pass.

    Returns
    -------
    data : float32 (B, 3, R, C)
    valid : bool (B, R, C)
    images : list of RangeImage
        Per frame, for back-projection.
    """
    images = [encode(cl, columns, sensor, **kwargs) for cl in clouds]
    if not images:
        prof = get_sensor(sensor)
        r = kwargs.get("n_rings") or prof.n_beams
        return (np.zeros((0, 3, r, columns), np.float32), np.zeros((0, r, columns), bool), [])
    return (np.stack([im.data for im in images]), np.stack([im.valid for im in images]), images)


def backproject(pred_image: np.ndarray, index_map, fill: float = np.nan) -> np.ndarray:
    """Give every point the value of its bin.

    Parameters
    ----------
    pred_image : array (R, C) or (K, R, C)
        Per-bin predictions (e.g. ground probability).
    index_map : RangeImage or int array (N,)
        Flat bin per point (``RangeImage.index``); -1 means no bin.
    fill : float
        Value for points without a bin (invalid points, rings outside the image).

    Returns
    -------
    float32 (N,) or (N, K)
    """
    from ._kernels import kernels
    backproject_1, backproject_k = kernels("encoding", "backproject_1", "backproject_k")

    index = index_map.index if isinstance(index_map, RangeImage) else index_map
    index = np.ascontiguousarray(index, dtype=np.int32)
    if index.ndim != 1:
        raise ValueError(f"index map must be 1-D, got shape {index.shape}")
    pred = np.asarray(pred_image)
    if isinstance(index_map, RangeImage) and pred.shape[-2:] != index_map.shape:
        raise ValueError(f"prediction has shape {pred.shape}, image is {index_map.shape}")
    if pred.ndim == 2:
        return backproject_1(np.ascontiguousarray(pred.reshape(-1), np.float32), index,
                             np.float32(fill))
    if pred.ndim == 3:
        flat = np.ascontiguousarray(pred.reshape(pred.shape[0], -1), np.float32)
        return backproject_k(flat, index, np.float32(fill))
    raise ValueError(f"prediction must be (R, C) or (K, R, C), got shape {pred.shape}")
