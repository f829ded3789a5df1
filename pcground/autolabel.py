"""Heuristic ground labels for unlabelled frames (the paper's pre-training labels).

The paper pre-trains its CNNs on labels made by thresholding simple features of 19k
unlabelled frames. :class:`AutoLabeler` runs several classical baselines on a frame and keeps
a label only where they agree with confidence:

* ground (1) where every method's score is at least ``ground_min``;
* not ground (0) where every method's score is below ``nonground_max``;
* abstain (-1) elsewhere, for invalid points, and beyond ``max_range`` when it is set.

Label files are int8 ``.npy`` per frame (1 ground, 0 not ground, -1 abstain), the format the
CNN training code reads (:func:`read_labels`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .cloud import as_cloud

__all__ = ["AutoLabelConfig", "AutoLabeler", "ABSTAIN", "read_labels", "label_dataset",
           "DEFAULT_METHODS"]

log = logging.getLogger(__name__)

#: Label value of abstained points.
ABSTAIN = -1
#: The baselines combined by default.
DEFAULT_METHODS = ("polar_grid", "ring_breakpoint", "range_diff", "mrf")
_MOUNT_FIELDS = ("sensor", "sensor_height", "roll_deg", "pitch_deg")


@dataclass(frozen=True)
class AutoLabelConfig:
    """Configuration of :class:`AutoLabeler`.

    Attributes
    ----------
    methods : tuple of str
        Registered methods whose scores are combined (default :data:`DEFAULT_METHODS`).
    ground_min : float
        Every method's score must be at least this for a ground label (default 0.8).
    nonground_max : float
        Every method's score must be below this for a not-ground label (default 0.2).
    max_range : float or None
        Abstain beyond this horizontal range, metres (default None: no limit).
    sensor, sensor_height, roll_deg, pitch_deg
        Passed to every method (see the baselines' ``MountConfig``).
    params : dict
        Per-method extra parameters, e.g. ``{"mrf": {"iterations": 8}}``.
    """

    methods: tuple[str, ...] = DEFAULT_METHODS
    ground_min: float = 0.8
    nonground_max: float = 0.2
    max_range: float | None = None
    sensor: str = "HDL-64E"
    sensor_height: float | None = None
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    params: dict = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        if not self.methods:
            raise ValueError("AutoLabelConfig.methods must name at least one method")
        object.__setattr__(self, "methods", tuple(self.methods))
        if not 0.0 < self.nonground_max <= 0.5 <= self.ground_min < 1.0:
            raise ValueError("need 0 < nonground_max <= 0.5 <= ground_min < 1")
        if self.max_range is not None and not (np.isfinite(self.max_range)
                                               and self.max_range > 0):
            raise ValueError(f"max_range must be positive, got {self.max_range!r}")
        unknown = set(self.params) - set(self.methods)
        if unknown:
            raise ValueError(f"params for methods not in use: {sorted(unknown)}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["methods"] = list(self.methods)
        return d


class AutoLabeler:
    """Combine baselines into confident labels with abstention; see the module notes."""

    def __init__(self, config: AutoLabelConfig | None = None, **kwargs: Any) -> None:
        if config is not None and kwargs:
            raise ValueError("pass either a config or keyword arguments")
        self.config = config or AutoLabelConfig(**kwargs)
        from .methods import get_method, make_segmenter

        self.segmenters = []
        for name in self.config.methods:
            cls = get_method(name)
            fields = {f.name for f in dataclasses.fields(cls.Config)}
            mount = {k: getattr(self.config, k) for k in _MOUNT_FIELDS if k in fields}
            self.segmenters.append(make_segmenter(name, **mount,
                                                  **self.config.params.get(name, {})))

    def label(self, cloud) -> np.ndarray:
        """Labels of one frame: int8 (N,), 1 ground, 0 not ground, -1 abstain."""
        c = as_cloud(cloud)
        cfg = self.config
        out = np.full(len(c), ABSTAIN, dtype=np.int8)
        if len(c) == 0:
            return out
        scores = np.stack([s.segment(c).score for s in self.segmenters])
        ground = (scores >= cfg.ground_min).all(axis=0)
        nonground = (scores < cfg.nonground_max).all(axis=0)
        keep = c.valid.copy()
        if cfg.max_range is not None:
            keep &= np.hypot(c.xyz[:, 0], c.xyz[:, 1]) <= cfg.max_range
        out[ground & keep] = 1
        out[nonground & keep] = 0
        return out


def read_labels(path: str | os.PathLike, n_points: int | None = None) -> np.ndarray:
    """Read a heuristic label file (int8 ``.npy``: 1 / 0 / -1), checking its length."""
    from .io import FormatError

    path = Path(path)
    try:
        lab = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise FormatError(f"{path}: not a label .npy file: {err}") from None
    if lab.ndim != 1 or lab.dtype.kind not in "iub":
        raise FormatError(f"{path}: labels of shape {lab.shape} / dtype {lab.dtype}, "
                          "expected (N,) integers")
    if n_points is not None and lab.shape[0] != n_points:
        raise FormatError(f"{path}: {lab.shape[0]} labels for a {n_points}-point frame")
    bad = set(np.unique(lab).tolist()) - {-1, 0, 1}
    if bad:
        raise FormatError(f"{path}: label values must be -1, 0 or 1, found {sorted(bad)[:5]}")
    return lab.astype(np.int8)


def _label_one(job: tuple) -> tuple[str, int, int, int]:
    """Worker: label one frame and write it atomically; returns (name, n, ground, abstain)."""
    src, dst, cfg_dict, xyz_only = job
    from . import io

    labeler = _worker_labeler(cfg_dict)
    cloud = io.read_cloud(src, xyz_only=xyz_only)
    lab = labeler.label(cloud)
    with io.atomic_open(dst, protect=(src,)) as f:
        np.save(f, lab, allow_pickle=False)
    return (Path(src).name, int(lab.size), int((lab == 1).sum()), int((lab == ABSTAIN).sum()))


_WORKER: dict = {}


def _worker_labeler(cfg_dict: dict) -> AutoLabeler:
    key = json.dumps(cfg_dict, sort_keys=True, default=str)
    if key not in _WORKER:
        _WORKER.clear()
        _WORKER[key] = AutoLabeler(AutoLabelConfig(**cfg_dict))
    return _WORKER[key]


def label_dataset(
    frames: Sequence[Path],
    out: Path,
    config: AutoLabelConfig,
    *,
    workers: int = 1,
    resume: bool = False,
    xyz_only: bool = False,
    progress: bool = True,
) -> dict[str, int]:
    """Label many frames into ``out/<stem>.npy``; returns counts of done / skipped frames.

    Frames whose label file exists are skipped with ``resume``. ``workers > 1`` uses a process
    pool. Every file is written atomically, and never over an input.
    """
    from tqdm import tqdm

    from .cli import frame_stem

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    inputs = {Path(f).resolve() for f in frames}
    jobs, skipped = [], 0
    for f in frames:
        dst = out / (frame_stem(Path(f)) + ".npy")
        if dst.resolve() in inputs:
            raise ValueError(f"label file {dst} would overwrite an input frame")
        if resume and dst.exists():
            skipped += 1
            continue
        jobs.append((str(f), str(dst), config.to_dict(), xyz_only))
    stats = {"done": 0, "skipped": skipped, "points": 0, "ground": 0, "abstain": 0}
    bar = tqdm(total=len(jobs), desc="label", unit="frame", disable=not progress)
    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as pool:
            for res in pool.map(_label_one, jobs):
                _add(stats, res)
                bar.update()
    else:
        for job in jobs:
            _add(stats, _label_one(job))
            bar.update()
    bar.close()
    return stats


def _add(stats: dict, res: tuple) -> None:
    _, n, g, a = res
    stats["done"] += 1
    stats["points"] += n
    stats["ground"] += g
    stats["abstain"] += a
