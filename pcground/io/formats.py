"""The one table of file formats: suffix -> what the file holds, its reader and its writer.

Detection (:func:`detect`), frame stems (:func:`frame_stem`), folder listing
(:func:`find_frames`), :func:`read_cloud`, :func:`write_cloud` and ground-truth reading
(:func:`read_ground_truth`) are all driven by :data:`FORMATS`; to add a format, add a row.

Roles: ``cloud`` files are frames; ``labels`` files are per-point ground truth of the frame
with the same stem; ``output`` files are what ``pcground segment`` writes (never frames).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..cloud import Cloud, as_cloud
from ..labels import semantickitti_gt
from ._atomic import atomic_open
from .errors import FormatError
from .kitti import read_ann, read_kitti_bin, read_label, read_nuscenes_bin, write_kitti_bin
from .las import read_las
from .npy import read_labels, read_npy
from .pcd import read_pcd, write_pcd
from .ply import read_ply, write_ply
from .text import looks_like_points, read_text

__all__ = ["Format", "FORMATS", "detect", "cloud_format", "frame_stem", "find_frames",
           "read_cloud", "write_cloud", "read_ground_truth", "ground_truth_names",
           "CLOUD_SUFFIXES",
           "LABEL_SUFFIXES"]


@dataclass(frozen=True)
class Format:
    """One row of :data:`FORMATS`.

    Attributes
    ----------
    kind : str
        Short name (``read_cloud(format=...)``).
    suffix : str
        File-name ending, lower case.
    role : {"cloud", "labels", "output"}
    description : str
    read : callable or None
        ``cloud``: ``read(path, xyz_only=..., normalize_intensity=...) -> Cloud``;
        ``labels``: ``read(path, n_points, xyz, protocol, sensor_height) -> int8 (N,)``
        (1 / 0 / -1).
    write : callable or None
        ``cloud``: ``write(path, cloud, protect) -> Path``.
    """

    kind: str
    suffix: str
    role: str
    description: str
    read: Callable[..., Any] | None = None
    write: Callable[..., Path] | None = None


# --- cloud readers and writers ------------------------------------------------------------------

def _read_kitti(path: Path, *, xyz_only: bool | None = None,
                normalize_intensity: bool = True) -> Cloud:
    return as_cloud(read_kitti_bin(path, xyz_only=xyz_only),
                    normalize_intensity=normalize_intensity)


def _read_nuscenes(path: Path, normalize_intensity: bool = True, **_: Any) -> Cloud:
    a = read_nuscenes_bin(path)
    return as_cloud(a[:, :4], ring=a[:, 4], meta={"ring_numbering": "native"},
                    normalize_intensity=normalize_intensity)


def _read_pcd(path: Path, normalize_intensity: bool = True, **_: Any) -> Cloud:
    pts, info = read_pcd(path)
    return as_cloud(pts, meta={"width": info["width"], "height": info["height"]},
                    normalize_intensity=normalize_intensity)


def _read_ply(path: Path, normalize_intensity: bool = True, **_: Any) -> Cloud:
    return as_cloud(read_ply(path), normalize_intensity=normalize_intensity)


def _read_npy(path: Path, normalize_intensity: bool = True, **_: Any) -> Cloud:
    return as_cloud(read_npy(path), normalize_intensity=normalize_intensity)


def _read_las(path: Path, normalize_intensity: bool = True, **_: Any) -> Cloud:
    pts, info = read_las(path)
    # LAS stores 16-bit intensity, but many writers use only 8 bits of it: the one rule of
    # pcground.cloud.intensity_scale decides, as for every other source
    return as_cloud(pts, normalize_intensity=normalize_intensity,
                    meta={"las_point_format": info["point_format"]})


def _read_text(path: Path, normalize_intensity: bool = True, **_: Any) -> Cloud:
    return as_cloud(read_text(path), normalize_intensity=normalize_intensity)


def _structured(c: Cloud) -> np.ndarray:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if c.intensity is not None:
        fields.append(("intensity", "<f4"))
    if c.ring is not None:
        fields.append(("ring", "<u2"))
    if c.time is not None:
        fields.append(("time", "<f8"))
    pts = np.empty(len(c), dtype=fields)
    pts["x"], pts["y"], pts["z"] = c.xyz[:, 0], c.xyz[:, 1], c.xyz[:, 2]
    for name, _ in fields[3:]:
        pts[name] = c.attrs[name]
    return pts


def _write_kitti(path, c: Cloud, protect: tuple = ()) -> Path:
    return write_kitti_bin(path, c.to_numpy(("intensity",)), protect=protect)


def _write_pcd(path, c: Cloud, protect: tuple = ()) -> Path:
    return write_pcd(path, _structured(c), data="binary", protect=protect)


def _write_ply(path, c: Cloud, protect: tuple = ()) -> Path:
    return write_ply(path, _structured(c), protect=protect)


def _write_npy(path, c: Cloud, protect: tuple = ()) -> Path:
    with atomic_open(path, protect=protect) as f:
        np.save(f, _structured(c), allow_pickle=False)
    return Path(path)


# --- ground-truth readers -----------------------------------------------------------------------

def _gt_label(path, n_points, xyz, protocol, sensor_height):
    return semantickitti_gt(read_label(path, n_points), xyz, protocol=protocol,
                            sensor_height=sensor_height)


def _gt_ann(path, n_points, xyz, protocol, sensor_height):
    return read_ann(path, n_points)


def _gt_npy(path, n_points, xyz, protocol, sensor_height):
    return read_labels(path, n_points)


#: Every format, longest suffix first (so ``.pcd.bin`` wins over ``.bin``).
FORMATS: tuple[Format, ...] = (
    Format("nuscenes", ".pcd.bin", "cloud", "nuScenes float32 x 5 (x y z intensity ring)",
           _read_nuscenes),
    Format("gt_npy", ".gt.npy", "labels", "int8 per point: 1 ground, 0 not, -1 ignored",
           _gt_npy),
    Format("scores", ".score.npy", "output", "float32 ground score per point"),
    Format("ann", ".bin.ann", "labels", "the paper's 0/1 per line annotation", _gt_ann),
    Format("kitti", ".bin", "cloud", "KITTI float32 x 4 (or x 3 with xyz_only)",
           _read_kitti, _write_kitti),
    Format("pcd", ".pcd", "cloud", "PCD ascii / binary / binary_compressed", _read_pcd,
           _write_pcd),
    Format("ply", ".ply", "cloud", "PLY ascii / binary, vertex properties", _read_ply,
           _write_ply),
    Format("npy", ".npy", "cloud", "(N, 3..5) numbers or a structured array", _read_npy,
           _write_npy),
    Format("las", ".las", "cloud", "LAS 1.0-1.4 through laspy", _read_las),
    Format("las", ".laz", "cloud", "LAZ through laspy + lazrs", _read_las),
    Format("text", ".xyz", "cloud", "text: x y z [intensity [ring]] or named columns",
           _read_text),
    Format("text", ".txt", "cloud", "text: x y z [intensity [ring]] or named columns",
           _read_text),
    Format("label", ".label", "labels", "SemanticKITTI uint32 (class & 0xFFFF)", _gt_label),
    Format("ann", ".ann", "labels", "the paper's 0/1 per line annotation", _gt_ann),
)

#: File-name endings of point clouds, longest first.
CLOUD_SUFFIXES = tuple(f.suffix for f in FORMATS if f.role == "cloud")
#: File-name endings of ground-truth files, longest first.
LABEL_SUFFIXES = tuple(f.suffix for f in FORMATS if f.role == "labels")


def detect(path: str | os.PathLike, role: str | None = None) -> Format | None:
    """The row of :data:`FORMATS` whose suffix ends the file name (optionally of one role)."""
    name = Path(path).name.lower()
    for f in FORMATS:
        if name.endswith(f.suffix) and len(name) > len(f.suffix):
            return f if role is None or f.role == role else None
    return None


def _by_kind(kind: str, role: str) -> Format:
    for f in FORMATS:
        if f.kind == kind and f.role == role:
            return f
    valid = ", ".join(f.kind for f in FORMATS if f.role == role)
    raise ValueError(f"unknown format {kind!r}; valid: {valid}")


def cloud_format(path: str | os.PathLike) -> str:
    """Name the format of a cloud file from its name: ``'nuscenes'``, ``'kitti'``, ``'pcd'``,
    ``'ply'`` or ``'npy'``.

    Raises
    ------
    ValueError
        For a name that is not a point-cloud file.
    """
    f = detect(path, "cloud")
    if f is None:
        raise ValueError(
            f"{path}: unknown point-cloud file type; expected one of {', '.join(CLOUD_SUFFIXES)}"
        )
    return f.kind


def frame_stem(path: str | os.PathLike) -> str:
    """File name without its format ending (``000001.pcd.bin`` -> ``000001``,
    ``000001.gt.npy`` -> ``000001``); other names lose their last suffix."""
    p = Path(path)
    f = detect(p)
    return p.name[: -len(f.suffix)] if f is not None else p.stem


def ground_truth_names(path: str | os.PathLike) -> list[Path]:
    """Where the ground truth of a frame may lie beside it, in order of preference:
    ``<stem>.label``, ``<file name>.ann``, then ``<stem>`` + every labels suffix of
    :data:`FORMATS`."""
    p = Path(path)
    stem = frame_stem(p)
    names = [p.with_name(stem + ".label"), p.with_name(p.name + ".ann")]
    return names + [p.with_name(stem + s) for s in LABEL_SUFFIXES if s != ".label"]


def find_frames(path: str | os.PathLike) -> list[Path]:
    """List the point-cloud files of a folder (sorted, not recursive), or ``[path]`` for a file.

    Ground-truth, score and hidden files are not frames and are skipped, and so are text
    files that do not start like a point cloud (``calib.txt``, ``times.txt``).
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"no such file or folder: {path}")
    out = []
    for p in sorted(path.iterdir()):
        if not p.is_file() or p.name.startswith("."):
            continue
        fmt = detect(p, "cloud")
        if fmt is None or (fmt.kind == "text" and not looks_like_points(p)):
            continue  # calib.txt, times.txt, notes: not frames
        out.append(p)
    return out


def read_cloud(
    path: str | os.PathLike,
    *,
    format: str | None = None,
    xyz_only: bool | None = None,
    normalize_intensity: bool = True,
) -> Cloud:
    """Read a point-cloud file into a :class:`~pcground.Cloud`.

    Parameters
    ----------
    path : path-like
    format : str, optional
        A ``cloud`` kind of :data:`FORMATS` (``kitti``, ``nuscenes``, ``pcd``, ``ply``,
        ``npy``), overriding the one inferred from the file name.
    xyz_only : bool or None
        KITTI ``.bin`` holding float32 x 3 per point (True), x 4 (False), or detected from
        its size and values (None, the default; an undecidable file is refused with a message
        naming ``xyz_only`` / ``--xyz-only``).
    normalize_intensity : bool
        Rescale 0-255 (or 16-bit) intensities to [0, 1] by the rule of
        :func:`pcground.cloud.intensity_scale` (the same one :func:`~pcground.as_cloud`
        applies); the divisor is kept in ``cloud.meta["intensity_scale"]``.

    Returns
    -------
    Cloud
        With ``meta["path"]`` and ``meta["format"]``, and ``meta["width"]`` /
        ``meta["height"]`` for organised PCD.
    """
    path = Path(path)
    from .bags import is_bag

    if is_bag(path) or path.name.lower().endswith(".pcap"):
        raise ValueError(f"{path} is a recording of many frames: iterate "
                         f"pcground.datasets.Dataset({str(path)!r}), or run 'pcground segment' "
                         "on it")
    _check_file(path, "point-cloud file")
    fmt = _by_kind(format, "cloud") if format else detect(path, "cloud")
    if fmt is None:
        cloud_format(path)  # raises with the list of suffixes
    with _naming(path):
        cloud = fmt.read(path, xyz_only=xyz_only, normalize_intensity=normalize_intensity)
        return as_cloud(cloud, meta={**cloud.meta, "path": str(path), "format": fmt.kind})


def write_cloud(path: str | os.PathLike, cloud, *, protect: tuple = ()) -> Path:
    """Write a cloud in the format named by the file's ending (``.bin``, ``.pcd``, ``.ply``,
    ``.npy``), atomically. Intensity and ring are kept where the format has room for them."""
    fmt = _by_kind(cloud_format(path), "cloud")
    if fmt.write is None:
        raise ValueError(f"cannot write format {fmt.kind!r}")
    return fmt.write(path, as_cloud(cloud), protect)


def read_ground_truth(path: str | os.PathLike, n_points: int, *, xyz=None,
                      protocol: str = "patchworkpp", sensor_height: float = 1.73,
                      format: str | None = None) -> np.ndarray:
    """Read a ground-truth file (``.label``, ``.bin.ann`` / ``.ann``, ``.gt.npy``) as int8 (N,):
    1 ground, 0 not ground, -1 ignored.

    ``format`` names a ``labels`` kind of :data:`FORMATS` (``label``, ``ann``, ``gt_npy``)
    for files whose name does not say it (``pcground label`` writes ``<stem>.npy``).

    Raises
    ------
    ValueError
        Not a ground-truth file name; :class:`~pcground.io.FormatError` for a malformed file.
    """
    fmt = _by_kind(format, "labels") if format else detect(path, "labels")
    if fmt is None:
        raise ValueError(f"{path}: unknown ground-truth file type "
                         f"({', '.join(LABEL_SUFFIXES)})")
    path = Path(path)
    _check_file(path, "ground-truth file")
    with _naming(path):
        return fmt.read(path, n_points, xyz, protocol, sensor_height)


def _check_file(path: Path, what: str) -> None:
    if not path.exists():
        raise FileNotFoundError(f"no such {what}: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a {what} (give a file, or a folder "
                                "to the commands that take one)")
    if not path.is_file():
        raise ValueError(f"{path} is not a regular file (a FIFO, socket or device); "
                         f"pcground reads a {what} only from a regular file")


@contextlib.contextmanager
def _naming(path: Path):
    """Every error from a reader names the file: ValueErrors (and the IndexError /
    OverflowError a hostile header can provoke) become :class:`FormatError`."""
    try:
        yield
    except FormatError:
        raise
    except (ValueError, IndexError, KeyError, TypeError, OverflowError) as err:
        if str(path) in str(err):
            raise FormatError(str(err)) from None
        raise FormatError(f"{path}: {err}") from None

