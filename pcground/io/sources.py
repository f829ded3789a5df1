"""Multi-frame sources: bags, Velodyne pcap and Ouster pcap, behind one small interface.

:func:`open_source` returns a source for a path that holds many frames (or None for a
single-frame file or a folder); :class:`pcground.datasets.Dataset` wraps it. Every source has

* ``layout`` -- ``"bag"``, ``"velodyne_pcap"`` or ``"ouster_pcap"``;
* ``frames`` -- one record per frame with its ``index`` (and ``topic`` for bags);
* ``stem(frame)`` -- the frame's output name;
* ``iter_clouds(indices)`` -- (index, Cloud or the exception reading it), one pass;
* ``read(index)`` -- one cloud.

Clouds carry ``ring`` numbered top beam = 0, ``time`` per point where the source has it, and
``meta`` with the source, the frame's index and time stamp, the native intensity scale
(``intensity_scale``) and whether a rotation is ``partial``.

=================  ==========================  =============================================
source             package (extra)             notes
=================  ==========================  =============================================
ROS 1 / 2 bag,     ``rosbags`` (``ros``)       ``sensor_msgs/PointCloud2`` of any layout
MCAP                                           (:mod:`pcground.io.bags`); ``topic=`` picks one
Velodyne pcap      ``velodyne-decoder``        model detected from the packets; rotations
                   (``velodyne``)              covering < 90 % of the azimuth are ``partial``
                                               and left out unless ``include_partial``
Ouster pcap        ``ouster-sdk`` (``ouster``)  needs the sensor's metadata ``.json`` beside it
                                               (same stem); first return, reflectivity as
                                               intensity; incomplete scans left out
=================  ==========================  =============================================
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cloud import as_cloud
from .errors import FormatError
from .ouster import ouster_cloud

__all__ = ["open_source", "VelodynePcapSource", "OusterPcapSource", "PcapFrame",
           "SOURCE_SUFFIXES", "ouster_cloud"]

#: File endings of multi-frame sources (bags also come as folders).
SOURCE_SUFFIXES = (".bag", ".mcap", ".db3", ".pcap")


def open_source(path: str | os.PathLike, *, topic: str | None = None,
                include_partial: bool = False):
    """The multi-frame source at ``path``, or None when it is a single-frame file or a plain
    folder.

    Raises
    ------
    ValueError
        The package a source needs is missing (the message names the extra to install), or a
        bag topic problem; :class:`FormatError` for an unreadable recording.
    """
    from .bags import BagSource, is_bag

    p = Path(path)
    if is_bag(p):
        src = BagSource(p, topic)
        src.layout = "bag"
        return src
    if p.is_file() and p.name.lower().endswith(".pcap"):
        meta = _ouster_metadata(p)
        if meta is not None:
            return OusterPcapSource(p, meta)
        return VelodynePcapSource(p, include_partial=include_partial)
    return None


@dataclass(frozen=True)
class PcapFrame:
    """One rotation of a pcap."""

    index: int
    stamp_ns: int
    partial: bool = False


def _ouster_metadata(pcap: Path) -> Path | None:
    for cand in (pcap.with_suffix(".json"), pcap.with_name(pcap.stem + ".metadata.json")):
        if cand.is_file():
            return cand
    return None


class _PcapBase:
    layout = ""
    frames: list[PcapFrame]

    def __len__(self) -> int:
        return len(self.frames)

    def stem(self, frame: PcapFrame) -> str:
        return f"{self.path.stem}_{frame.index:06d}"

    def read(self, index: int):
        for _, got in self.iter_clouds([index]):
            if isinstance(got, Exception):
                raise got
            return got
        raise IndexError(f"{self.path}: no frame {index}")


def _coverage(xyz: np.ndarray) -> float:
    az = np.floor(np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))).astype(np.int64)
    return float(np.unique(az).size) / 360.0 if az.size else 0.0


class VelodynePcapSource(_PcapBase):
    """Rotations of a Velodyne pcap, decoded by ``velodyne-decoder`` (model from the packets).

    Parameters
    ----------
    path : path-like
    include_partial : bool
        Keep rotations that cover less than 90 % of the azimuth (the first and last of a
        recording usually); they are flagged ``meta["partial"]`` either way.
    """

    layout = "velodyne_pcap"
    #: velodyne-decoder's columns: x y z intensity time column ring return_type
    _X, _I, _T, _RING, _RET = 0, 3, 4, 6, 7

    def __init__(self, path: str | os.PathLike, include_partial: bool = False) -> None:
        self.path = Path(path)
        self.include_partial = include_partial
        self._vd = _import("velodyne_decoder", "velodyne", "Velodyne pcap")
        frames = []
        decoded = 0
        for index, (stamp, pts) in enumerate(self._decode()):
            decoded += 1
            partial = _coverage(pts[:, :3]) < 0.9
            if partial and not include_partial:
                continue
            frames.append(PcapFrame(index, int(round(stamp.host * 1e9)), partial))
        if not decoded:
            raise FormatError(
                f"{self.path}: no Velodyne packets in the pcap; an Ouster pcap is read with "
                f"its sensor metadata beside it ({self.path.with_suffix('.json').name} or "
                f"{self.path.stem}.metadata.json)")
        if not frames:
            raise FormatError(f"{self.path}: no complete rotation in the pcap (give "
                              "include_partial=True to read partial ones)")
        self.frames = frames

    def _decode(self):
        try:
            yield from self._vd.read_pcap(str(self.path), self._vd.Config())
        except Exception as err:  # the decoder raises RuntimeError for bad captures
            raise FormatError(f"{self.path}: not a readable Velodyne pcap: "
                              f"{type(err).__name__}: {err}") from None

    def iter_clouds(self, indices: Sequence[int] | None = None) -> Iterator[tuple[int, object]]:
        want = None if indices is None else set(int(i) for i in indices)
        keep = {f.index: f for f in self.frames}
        for index, (stamp, pts) in enumerate(self._decode()):
            if index not in keep or (want is not None and index not in want):
                continue
            ring = pts[:, self._RING].astype(np.int64)
            n_rings = int(ring.max()) + 1 if ring.size else 0
            # the decoder numbers rings from the lowest beam; pcground counts from the top
            top = (n_rings - 1 - ring).astype(np.int32)
            meta = {"source": "velodyne_pcap", "index": index, "n_rings": n_rings,
                    "stamp_ns": keep[index].stamp_ns, "partial": keep[index].partial,
                    "ring_numbering": "top_down", "device_time": float(stamp.device)}
            try:
                cloud = as_cloud(np.ascontiguousarray(pts[:, :3]), intensity=pts[:, self._I],
                                 ring=top, time=pts[:, self._T].astype(np.float64),
                                 attrs={"return_type": pts[:, self._RET].astype(np.uint8)},
                                 meta=meta)
                yield index, cloud
            except ValueError as err:
                yield index, ValueError(f"{self.path} rotation {index}: {err}")


class OusterPcapSource(_PcapBase):
    """Scans of an Ouster pcap with its metadata ``.json``, through ``ouster-sdk``.

    The cloud is organised (``meta["width"]``, ``meta["height"]``): row = beam (top first),
    zero-range pixels kept as invalid all-zero points. Dual-return profiles: the first return.
    """

    layout = "ouster_pcap"

    def __init__(self, path: str | os.PathLike, metadata: str | os.PathLike) -> None:
        self.path = Path(path)
        self.metadata = Path(metadata)
        sdk = _import("ouster.sdk", "ouster", "Ouster pcap")
        self._sdk = sdk
        frames = []
        for index, scan in enumerate(self._scans()):
            if scan is not None and scan.complete():
                frames.append(PcapFrame(index, int(scan.timestamp[0])))
        if not frames:
            raise FormatError(f"{self.path}: no complete scan in the pcap")
        self.frames = frames

    def _scans(self):
        try:
            src = self._sdk.open_source(str(self.path), meta=[str(self.metadata)])
            self._info = src.sensor_info[0]
            for frameset in src:
                yield frameset[0]
        except Exception as err:  # the sdk raises its own types for bad captures
            raise FormatError(f"{self.path}: not a readable Ouster pcap with {self.metadata.name}"
                              f": {type(err).__name__}: {err}") from None

    def iter_clouds(self, indices: Sequence[int] | None = None) -> Iterator[tuple[int, object]]:
        from ouster.sdk import core

        want = None if indices is None else set(int(i) for i in indices)
        keep = {f.index for f in self.frames}
        lut = None
        for index, scan in enumerate(self._scans()):
            if index not in keep or (want is not None and index not in want):
                continue
            if lut is None:
                lut = core.XYZLut(self._info)
            try:
                yield index, ouster_cloud(scan, self._info, lut, index, "ouster_pcap")
            except ValueError as err:
                yield index, ValueError(f"{self.path} scan {index}: {err}")


def _import(module: str, extra: str, what: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ValueError(f"reading a {what} needs {module.split('.')[0].replace('_', '-')}: "
                         f"pip install 'pcground[{extra}]'") from None
