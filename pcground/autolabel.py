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

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .cloud import as_cloud
from .datasets import Dataset, Outputs
from .geometry import within_range
from .io import read_labels
from .labels import ABSTAIN, GROUND, NOT_GROUND

__all__ = ["AutoLabelConfig", "AutoLabeler", "ABSTAIN", "read_labels", "label_dataset",
           "DEFAULT_METHODS"]

log = logging.getLogger(__name__)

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
        Passed to every method that takes them (see the baselines' ``MountConfig``); the
        defaults (``"auto"``, None) detect them per frame.
    params : dict
        Per-method extra parameters, e.g. ``{"mrf": {"iterations": 8}}``.
    """

    methods: tuple[str, ...] = DEFAULT_METHODS
    ground_min: float = 0.8
    nonground_max: float = 0.2
    max_range: float | None = None
    sensor: str = "auto"
    sensor_height: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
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
        from .methods import make_segmenter
        from .registry import applicable_params

        mount = {k: getattr(self.config, k) for k in _MOUNT_FIELDS}
        self.segmenters = [
            make_segmenter(name, **{**applicable_params(name, mount),
                                    **self.config.params.get(name, {})})
            for name in self.config.methods]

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
        keep = c.valid & within_range(c.xyz, cfg.max_range)
        out[ground & keep] = GROUND
        out[nonground & keep] = NOT_GROUND
        return out


def _label_one(job: tuple) -> tuple:
    """Worker: label one frame and write it atomically; returns (name, n, ground, abstain,
    error or None). A frame that cannot be read or labelled is reported, not raised."""
    src, dst, cfg_dict, xyz_only, protect = job
    from . import io

    labeler = _worker_labeler(cfg_dict)
    try:
        cloud = io.read_cloud(src, xyz_only=xyz_only)
        lab = labeler.label(cloud)
    except (ValueError, OSError) as err:
        return (str(src), 0, 0, 0, str(err))
    io.write_labels(dst, lab, protect=protect)
    return (str(src), int(lab.size), int((lab == 1).sum()), int((lab == ABSTAIN).sum()), None)


_WORKER: dict = {}


def _worker_labeler(cfg_dict: dict) -> AutoLabeler:
    key = json.dumps(cfg_dict, sort_keys=True, default=str)
    if key not in _WORKER:
        _WORKER.clear()
        _WORKER[key] = AutoLabeler(AutoLabelConfig(**cfg_dict))
    return _WORKER[key]


def label_dataset(
    frames: Dataset | str | Path | Sequence[Path],
    out: Path,
    config: AutoLabelConfig,
    *,
    workers: int = 1,
    resume: bool = False,
    xyz_only: bool | None = None,
    progress: bool = True,
    scheduler: str | None = None,
) -> dict[str, int]:
    """Label many frames into ``out/<stem>.npy``; returns counts of done / skipped frames,
    and ``failed``: (file, reason) of the frames that could not be read or labelled (the others
    are labelled all the same).

    ``frames`` is a :class:`~pcground.datasets.Dataset`, a path, or a list of frame files.
    Frames whose label file exists are skipped with ``resume`` (the output rule of
    :class:`~pcground.datasets.Outputs`). ``workers > 1`` uses a local process pool;
    ``scheduler`` (a Dask distributed address such as ``tcp://10.0.0.5:8786``, or a
    ``distributed.Client``) runs the frames on that cluster instead (``pip install
    'pcground[dask]'``): every worker must see the input and output folders at the same paths
    (a shared file system) and have pcground installed. Frames of a bag or a pcap are labelled
    in this process, in one pass over the recording. Every file is written atomically, and
    never over an input.
    """
    from tqdm import tqdm

    ds = _as_dataset(frames, xyz_only)
    plan = Outputs(ds, out, (".npy",), resume=resume, config_name="label_config.json")
    plan.prepare({})
    jobs, skipped = [], 0
    recorded = []  # frames of recordings (bags, pcaps): labelled here, one pass per recording
    for ref in ds.frames:
        if plan.done(ref):
            skipped += 1
        elif ds.source_of(ref) is not None:
            recorded.append(ref)
        else:
            jobs.append((str(ref.path), str(plan.path(ref, ".npy")), config.to_dict(),
                         ref.xyz_only, plan.protect(ref)))
    stats = {"done": 0, "skipped": skipped, "points": 0, "ground": 0, "abstain": 0,
             "failed": [(str(p), why) for p, why in ds.unopened]}
    bar = tqdm(total=len(jobs) + len(recorded), desc="label", unit="frame",
               disable=not progress)
    if recorded:
        labeler = AutoLabeler(config)
        for _, ref, cloud in ds.select(recorded).stream():
            if isinstance(cloud, Exception):
                _add(stats, (ref.name, 0, 0, 0, str(cloud)))
            else:
                lab = labeler.label(cloud)
                from .io import write_labels

                write_labels(plan.path(ref, ".npy"), lab, protect=plan.protect(ref))
                _add(stats, (ref.name, int(lab.size), int((lab == 1).sum()),
                             int((lab == ABSTAIN).sum()), None))
            bar.update()
    if scheduler is not None and jobs:
        for res in _on_dask(scheduler, jobs):
            _add(stats, res)
            bar.update()
    elif workers > 1 and len(jobs) > 1:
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


def _on_dask(scheduler, jobs: list[tuple]):
    """Results of ``_label_one`` over ``jobs`` on a Dask distributed cluster, as they finish."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ValueError("labelling on a cluster needs dask distributed: "
                         "pip install 'pcground[dask]'") from None
    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler, timeout="30s") if own else scheduler
    except OSError as err:
        raise ValueError(f"cannot reach the Dask scheduler at {scheduler!r}: {err}") from None
    try:
        futures = client.map(_label_one, jobs, pure=False)
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        if own:
            client.close()


def _as_dataset(frames, xyz_only: bool | None) -> Dataset:
    if isinstance(frames, Dataset):
        return frames
    if isinstance(frames, (str, Path)):
        return Dataset(frames, xyz_only=xyz_only)
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to label")
    parts = [Dataset(f, xyz_only=xyz_only) for f in frames]
    ds = parts[0].select([r for p in parts for r in p.frames])
    ds.sources = {k: v for p in parts for k, v in p.sources.items()}
    ds.unopened = [u for p in parts for u in p.unopened]
    ds.source = ds.source if len(parts) == 1 else None
    return ds


def _add(stats: dict, res: tuple) -> None:
    src, n, g, a, err = res
    if err is not None:
        stats["failed"].append((src, err))
        return
    stats["done"] += 1
    stats["points"] += n
    stats["ground"] += g
    stats["abstain"] += a
