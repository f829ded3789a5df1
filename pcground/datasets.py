"""Datasets: a folder or a sequence of frames, each with its ground truth where there is one.

:class:`Dataset` is the one place that finds the frames of a path, pairs them with their ground
truth and names their outputs; ``segment``, ``label``, ``compare``, ``eval`` and ``train`` all
go through it. Layouts (detected from the path):

=================  ======================================  ==================================
layout             frames                                  ground truth
=================  ======================================  ==================================
``file``           the file                                beside it (:func:`find_gt`)
``folder``         the folder's point-cloud files and the  beside each frame (:func:`find_gt`)
                   frames of its recordings (pcap, bag,
                   MCAP files, ROS 2 bag folders)
``semantickitti``  ``sequences/XX/velodyne/*``             ``sequences/XX/labels/<stem>.label``
                   (the ``sequences`` folder, one ``XX``
                   folder or its ``velodyne`` folder)
``labels``         a ``pcground label`` output folder:     its ``<stem>.npy`` heuristic labels
                   the frames it was made from
=================  ======================================  ==================================

``len(ds)``, iteration and ``ds[i]`` give :class:`Sample` objects (cloud, ground truth or
None, and the frame's :class:`FrameRef`). :class:`Outputs` plans the per-frame output files of
a run over a dataset: unique names, the resume rule, and never over an input.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import io
from .cloud import Cloud

__all__ = ["Dataset", "FrameRef", "Sample", "Outputs", "find_gt", "gt_files", "LAYOUTS"]

log = logging.getLogger(__name__)

LAYOUTS = ("file", "folder", "semantickitti", "labels", "bag", "velodyne_pcap", "ouster_pcap")
#: The file ``pcground label`` writes into its output folder.
LABEL_CONFIG = "label_config.json"


@dataclass(frozen=True)
class FrameRef:
    """Where one frame of a dataset lives.

    Attributes
    ----------
    path : Path
        The point-cloud file.
    stem : str
        Its name without the format ending (the base of its output names).
    gt_path : Path or None
        Its ground-truth file.
    sequence : str or None
        SemanticKITTI sequence id (``"00"``), None for other layouts.
    xyz_only : bool or None
        A ``.bin`` file with float32 x 3 per point (None: detected, see
        :func:`pcground.io.kitti.kitti_bin_layout`).
    gt_format : str or None
        The ground-truth file's kind in :data:`pcground.io.FORMATS` where its name does not
        say it (``"gt_npy"`` for the ``<stem>.npy`` files of a ``pcground label`` folder).
    index : int or None
        Position of the frame inside a multi-frame source (a bag message, a pcap rotation).
    topic : str or None
        The bag topic of the frame.
    """

    path: Path
    stem: str
    gt_path: Path | None = None
    sequence: str | None = None
    xyz_only: bool | None = None
    gt_format: str | None = None
    index: int | None = None
    topic: str | None = None

    @property
    def name(self) -> str:
        """The file name (``sequences/XX/`` prefixed for SemanticKITTI, ``#index`` appended
        for a frame inside a bag or a pcap)."""
        if self.index is not None:
            return f"{self.path.name}#{self.index}"
        return f"{self.sequence}/{self.path.name}" if self.sequence else self.path.name


@dataclass
class Sample:
    """One frame read from a dataset: ``cloud``, ``gt`` (int8 (N,) 1 / 0 / -1, or None) and
    ``ref``; unpacks as ``cloud, gt = sample``."""

    ref: FrameRef
    cloud: Cloud
    gt: np.ndarray | None

    def __iter__(self):
        return iter((self.cloud, self.gt))

    @property
    def name(self) -> str:
        return self.ref.name


def find_gt(frame: str | os.PathLike) -> Path | None:
    """Ground-truth file beside a frame: ``<stem>.label`` (SemanticKITTI), ``<file>.ann`` /
    ``<stem>.bin.ann`` (the paper's binary labels) or ``<stem>.gt.npy`` (int8 1/0/-1); for a
    frame in a SemanticKITTI ``velodyne/`` folder, ``../labels/<stem>.label``. None if absent."""
    frame = Path(frame)
    cands = io.ground_truth_names(frame)
    if frame.parent.name == "velodyne":
        cands.insert(0, frame.parent.parent / "labels" / (io.frame_stem(frame) + ".label"))
    for cand in cands:
        if cand.is_file():
            return cand
    return None


def _recordings(folder: Path, topic: str | None
                ) -> tuple[dict[Path, Any], list[tuple[Path, str]], int]:
    """The multi-frame sources directly inside ``folder`` (pcap / bag / MCAP files and ROS 2
    bag folders): those opened, by path; those that cannot be opened (a missing package, an
    unreadable file, a topic the bag lacks) with the reason; and how many of them are bags."""
    from .io import sources
    from .io.bags import is_bag

    found: dict[Path, Any] = {}
    unopened: list[tuple[Path, str]] = []
    bags = 0
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_dir():
            if not is_bag(p):
                continue
        elif not p.name.lower().endswith(sources.SOURCE_SUFFIXES) or \
                (p.name.lower().endswith(".db3") and is_bag(p.parent)):
            continue
        bag = is_bag(p)
        bags += bag
        try:
            src = sources.open_source(p, topic=topic if bag else None)
        except (ValueError, OSError) as err:
            reason = str(err).removeprefix(f"{p}: ")
            log.warning("%s: not read (%s); the folder's other frames are", p, reason)
            unopened.append((p, f"recording not read: {reason}"))
            continue
        if src is not None:
            found[p] = src
    return found, unopened, bags


def gt_files(folder: str | os.PathLike) -> dict[str, Path]:
    """Ground-truth files of a folder by frame stem (the first in :data:`io.LABEL_SUFFIXES`
    order where several share a stem)."""
    out: dict[str, Path] = {}
    for p in sorted(Path(folder).iterdir()):
        if p.is_file() and io.detect(p, "labels") is not None:
            out.setdefault(io.frame_stem(p), p)
    return out


def _is_sequence_dir(p: Path) -> bool:
    return (p / "velodyne").is_dir()


def _semantickitti_frames(path: Path, xyz_only: bool | None) -> list[FrameRef] | None:
    if path.name == "velodyne" and path.is_dir():
        seqs = [path.parent]
    elif _is_sequence_dir(path):
        seqs = [path]
    else:
        seqs = [p for p in sorted(path.iterdir()) if p.is_dir() and _is_sequence_dir(p)] \
            if path.is_dir() else []
        if not seqs:
            return None
    out = []
    for seq in seqs:
        labels = seq / "labels"
        for f in io.find_frames(seq / "velodyne"):
            stem = io.frame_stem(f)
            g = labels / (stem + ".label")
            out.append(FrameRef(f, stem, g if g.is_file() else None, seq.name, xyz_only))
    return out


def _label_folder_frames(path: Path):
    """The frames a ``pcground label`` folder was made from, with its labels as ground truth;
    the multi-frame sources they come from, by path; and the one source of a bag / pcap
    input (None otherwise)."""
    try:
        info = json.loads((path / LABEL_CONFIG).read_text())
        src = Path(info["input"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path / LABEL_CONFIG}: not a pcground label configuration "
                         f"({type(err).__name__}: {err})") from None
    if not src.is_absolute() and not src.exists():
        src = (path / src).resolve()
    inner = Dataset(src, xyz_only=info.get("xyz_only"), topic=info.get("topic"))
    out = []
    for ref in inner.frames:
        lab = path / (ref.stem + ".npy")
        out.append(replace(ref, gt_path=lab if lab.is_file() else None,
                           gt_format="gt_npy"))
    return out, inner.sources, inner.source


class Dataset(Sequence):
    """The frames of a path, with ground truth; see the module notes for the layouts.

    Parameters
    ----------
    path : path-like
        A point-cloud file, a folder of them, a SemanticKITTI ``sequences`` tree (or one
        sequence), or a ``pcground label`` output folder.
    xyz_only : bool or None
        ``.bin`` files hold float32 x 3 per point (True), x 4 (False), or either, detected
        per file (None, the default).
    protocol : str
        SemanticKITTI ground-truth protocol (:data:`pcground.labels.PROTOCOLS`).
    sensor_height : float
        Metres, for the ``patchwork`` protocol.
    gt_dir : path-like, optional
        Take the ground truth from this folder (matched by stem) instead of beside the frames.

    Raises
    ------
    FileNotFoundError
        No such file or folder.
    """

    def __init__(self, path: str | os.PathLike, *, xyz_only: bool | None = None,
                 protocol: str = "patchworkpp", sensor_height: float = 1.73,
                 gt_dir: str | os.PathLike | None = None, topic: str | None = None) -> None:
        self.path = Path(path)
        self.xyz_only = None if xyz_only is None else bool(xyz_only)
        self.protocol = protocol
        self.sensor_height = float(sensor_height)
        self.source = None
        #: The multi-frame sources the frames come from, by path (a bag or pcap given, or the
        #: recordings inside a folder); ``source`` is the one source of a bag / pcap layout.
        self.sources: dict[Path, Any] = {}
        #: Recordings of a folder that could not be opened, with the reason (the rest of the
        #: folder is read; folder runs list these among their failures).
        self.unopened: list[tuple[Path, str]] = []
        if not self.path.exists():
            raise FileNotFoundError(f"no such file or folder: {self.path}")
        from .io import sources

        multi = sources.open_source(self.path, topic=topic)
        if multi is not None:
            self.layout = multi.layout
            self.source = multi
            self.sources = {self.path: multi}
            self.frames = [FrameRef(self.path, multi.stem(f), None, None, None, None,
                                    f.index, getattr(f, "topic", None)) for f in multi.frames]
        elif topic is not None and not self.path.is_dir():
            raise ValueError(f"--topic / topic= applies to bags; {self.path} is not one")
        elif self.path.is_file():
            self.layout = "file"
            f = self.path
            self.frames = [FrameRef(f, io.frame_stem(f), find_gt(f), None, self.xyz_only)]
        elif (self.path / LABEL_CONFIG).is_file():
            self.layout = "labels"
            self.frames, self.sources, self.source = _label_folder_frames(self.path)
        else:
            sk = _semantickitti_frames(self.path, self.xyz_only)
            if sk is not None and topic is not None:
                raise ValueError(f"--topic / topic= applies to bags; {self.path} is a "
                                 "SemanticKITTI folder")
            if sk is not None:
                self.layout = "semantickitti"
                self.frames = sk
            else:
                self.layout = "folder"
                frames = [FrameRef(f, io.frame_stem(f), find_gt(f), None, self.xyz_only)
                          for f in io.find_frames(self.path)]
                self.sources, self.unopened, bags = _recordings(self.path, topic)
                if topic is not None and not bags:
                    raise ValueError(f"--topic / topic= applies to bags; {self.path} holds "
                                     "none")
                for rec, src in self.sources.items():
                    # a bag's frames are named by topic: the bag's name first, since two
                    # bags of one car share their topics (a pcap's names start with its own)
                    pre = "" if getattr(src, "layout", "") != "bag" else \
                        f"{io.frame_stem(rec) if rec.is_file() else rec.name}_"
                    frames += [FrameRef(rec, pre + src.stem(f), None, None, None, None,
                                        f.index, getattr(f, "topic", None))
                               for f in src.frames]
                # the folder's order: by file name, a recording's frames in their order
                self.frames = sorted(frames, key=lambda r: (r.path.name, r.index or 0))
        if gt_dir is not None:
            gts = gt_files(gt_dir)
            self.frames = [replace(r, gt_path=gts.get(r.stem), gt_format=None)
                           for r in self.frames]

    def select(self, frames: Sequence[FrameRef]) -> Dataset:
        """The same dataset (layout, source, settings) restricted to ``frames``."""
        ds = type(self).__new__(type(self))
        ds.__dict__.update(self.__dict__)
        ds.frames = list(frames)
        return ds

    # --- sequence protocol ----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return self.select(self.frames[i])
        return self.sample(i)

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self.sample(i)

    def __repr__(self) -> str:
        n_gt = sum(r.gt_path is not None for r in self.frames)
        return f"Dataset({str(self.path)!r}, layout={self.layout!r}, frames={len(self)}, " \
               f"with_gt={n_gt})"

    # --- reading --------------------------------------------------------------------------------
    @property
    def has_human_labels(self) -> bool:
        """False for a ``pcground label`` folder (heuristic labels), True otherwise."""
        return self.layout != "labels"

    def source_of(self, ref: FrameRef):
        """The multi-frame source that frame ``ref`` comes from, or None for a file."""
        return self.sources.get(ref.path) if ref.index is not None else None

    def read_cloud(self, i: int) -> Cloud:
        """The cloud of frame ``i``."""
        ref = self.frames[i]
        src = self.source_of(ref)
        if src is not None:
            return src.read(ref.index)
        return io.read_cloud(ref.path, xyz_only=ref.xyz_only)

    def stream(self) -> Iterator[tuple[int, FrameRef, Cloud | Exception]]:
        """(i, frame, cloud) for every frame in order, reading each source once; a frame that
        cannot be read gives the exception in place of its cloud (folder runs list those and
        go on)."""
        k = 0
        while k < len(self.frames):
            ref = self.frames[k]
            src = self.source_of(ref)
            if src is None:
                try:
                    yield k, ref, io.read_cloud(ref.path, xyz_only=ref.xyz_only)
                except (ValueError, OSError) as err:
                    yield k, ref, err
                k += 1
                continue
            # the run of frames from this recording: one pass over it
            end = k
            while end < len(self.frames) and self.frames[end].path == ref.path and \
                    self.frames[end].index is not None:
                end += 1
            pos = {self.frames[j].index: j for j in range(k, end)}
            for index, got in src.iter_clouds([self.frames[j].index for j in range(k, end)]):
                j = pos[index]
                yield j, self.frames[j], got
            k = end

    def stream_samples(self) -> Iterator[Sample]:
        """Every frame as a :class:`Sample` (its cloud and ground truth), in order, reading
        each recording once.

        Raises
        ------
        ValueError
            A frame cannot be read (the message names it).
        """
        for i, ref, cloud in self.stream():
            if isinstance(cloud, Exception):
                raise ValueError(f"{ref.name}: {cloud}") from cloud
            yield Sample(ref, cloud, self.ground_truth(i, cloud))

    def ground_truth(self, i: int, cloud: Cloud | None = None) -> np.ndarray | None:
        """Ground truth of frame ``i`` as int8 (N,) 1 / 0 / -1, or None without a file."""
        ref = self.frames[i]
        if ref.gt_path is None:
            return None
        if cloud is None:
            cloud = self.read_cloud(i)
        return io.read_ground_truth(ref.gt_path, len(cloud), xyz=cloud.xyz,
                                    protocol=self.protocol, sensor_height=self.sensor_height,
                                    format=ref.gt_format)

    def sample(self, i: int) -> Sample:
        """Frame ``i`` read: its cloud and ground truth."""
        cloud = self.read_cloud(i)
        return Sample(self.frames[i], cloud, self.ground_truth(i, cloud))

    # --- selections -----------------------------------------------------------------------------
    def with_ground_truth(self) -> Dataset:
        """The frames that have ground truth."""
        return self.select([r for r in self.frames if r.gt_path is not None])

    def shard(self, index: int, count: int) -> Dataset:
        """Every ``count``-th frame from ``index`` (for splitting work between machines)."""
        if not (isinstance(index, int) and isinstance(count, int) and 0 <= index < count):
            raise ValueError(f"shard {index}/{count}: need integers 0 <= index < count")
        return self.select(self.frames[index::count])

    def by_stem(self) -> dict[str, FrameRef]:
        """Frames by stem."""
        return {r.stem: r for r in self.frames}


_TMP = re.compile(r"^\..+\.[A-Za-z0-9_]+\.tmp$")


class Outputs:
    """The per-frame output files of a run over a dataset.

    Frame ``ref``'s outputs are ``out/<stem><suffix>`` for each suffix (SemanticKITTI input:
    ``out/sequences/XX/predictions/<stem><suffix>``). Names must be unique: two input files
    that would give the same output name (``a.bin`` and ``a.pcd``) are refused before any work.
    No output may be one of the inputs.

    Resume rule: with ``resume`` a frame is skipped when all its outputs exist; the run's
    configuration file must then exist and agree on ``config_keys`` (a different method or
    parameters is refused), and stale temporary files of interrupted writes are removed.

    Parameters
    ----------
    dataset : Dataset
    out : path-like
        Output folder (created).
    suffixes : sequence of str
        E.g. ``(".npy",)``, ``(".npy", ".label")``.
    resume : bool
    config_name : str
        The run's configuration file in ``out``.
    """

    def __init__(self, dataset: Dataset, out: str | os.PathLike, suffixes: Sequence[str], *,
                 resume: bool = False, config_name: str = "config.json") -> None:
        self.dataset = dataset
        self.out = Path(out)
        self.suffixes = tuple(suffixes)
        self.resume = bool(resume)
        self.config_name = config_name
        if dataset.path.is_dir() and self.out.resolve() == dataset.path.resolve():
            raise ValueError(f"the output folder {self.out} is the input folder: its outputs "
                             "would be read as frames next time; choose another output folder")
        inputs = {r.path.resolve() for r in dataset.frames}
        inputs |= {r.gt_path.resolve() for r in dataset.frames if r.gt_path is not None}
        seen: dict[Path, Path] = {}
        for ref in dataset.frames:
            for t in self.targets(ref):
                key = t.resolve()
                if key in inputs:
                    raise ValueError(f"output {t} would overwrite an input; choose another "
                                     "output folder")
                if key in seen and seen[key] != ref.path:
                    raise ValueError(f"{seen[key]} and {ref.path} would both write {t}: "
                                     "rename one of them or process them separately")
                seen[key] = ref.path
        self.inputs = inputs

    def folder(self, ref: FrameRef) -> Path:
        """The folder of frame ``ref``'s outputs."""
        if ref.sequence is not None:
            return self.out / "sequences" / ref.sequence / "predictions"
        return self.out

    def targets(self, ref: FrameRef) -> list[Path]:
        """Frame ``ref``'s output paths, one per suffix."""
        d = self.folder(ref)
        return [d / (ref.stem + s) for s in self.suffixes]

    def path(self, ref: FrameRef, suffix: str) -> Path:
        """Frame ``ref``'s output with ``suffix``."""
        return self.folder(ref) / (ref.stem + suffix)

    def done(self, ref: FrameRef) -> bool:
        """True when resuming and every output of ``ref`` exists."""
        return self.resume and all(t.is_file() for t in self.targets(ref))

    def protect(self, ref: FrameRef) -> tuple[Path, ...]:
        """Paths a writer of ``ref``'s outputs must never replace."""
        return tuple(p for p in (ref.path, ref.gt_path) if p is not None)

    def prepare(self, config: dict[str, Any], config_keys: Sequence[str] = ()) -> None:
        """Create the output folder and, when resuming, check the stored configuration and
        remove stale temporary files. Call before any work; then write the configuration."""
        self.out.mkdir(parents=True, exist_ok=True)
        if not self.resume:
            return
        stored = self.out / self.config_name
        if stored.is_file() and config_keys:
            try:
                old = json.loads(stored.read_text())
            except (OSError, ValueError) as err:
                raise ValueError(f"--resume: cannot read {stored}: {err}") from None
            for k in config_keys:
                a = json.loads(json.dumps(old.get(k), default=str))
                b = json.loads(json.dumps(config.get(k), default=str))
                if a != b:
                    raise ValueError(f"--resume: {stored} records {k} = {a!r}, this run has "
                                     f"{b!r}; use another output folder or drop --resume")
        folders = {self.folder(r) for r in self.dataset.frames} | {self.out}
        for d in folders:
            if d.is_dir():
                for p in d.iterdir():
                    if _TMP.match(p.name) and p.is_file():
                        log.info("removing stale temporary file %s", p)
                        p.unlink(missing_ok=True)
