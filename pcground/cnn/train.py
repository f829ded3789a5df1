"""Training the paper's CNNs: pre-training on heuristic labels (and simulated scans),
fine-tuning on human labels, validation on held-out labelled frames.

Samples are augmented at the point level and re-encoded every time (the numba encoding takes
about a millisecond): azimuth rotation (the paper's column roll, exact), left-right mirror,
sensor-height jitter, small roll / pitch tilts, and optional beam sub-sampling (every k-th
ring, for sensors with fewer beams). A bin's target is the majority of the labelled points in
it; bins without labelled points (empty, interpolated, or all abstained) are ignored by the
loss.

Schedules: ``paper`` -- SGD, momentum 0.9, lr 5e-4, weight decay 5e-4, lr x 0.1 at 2/3 of
each phase, batch 4 (the paper: x 0.1 every 100k of 150k iterations); ``fast`` -- AdamW,
lr 2e-3, weight decay 1e-4, one-cycle cosine, batch 4.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..cloud import Cloud, as_cloud
from ..datasets import Dataset
from ..encoding import check_extra, encode
from ..geometry import rotation_rpy
from ..rings import with_rings
from ..sensors import get_sensor
from .inference import FILLS, refill

log = logging.getLogger(__name__)

__all__ = ["TrainConfig", "Frame", "FrameStore", "load_frames", "train", "bin_targets",
           "evaluate_model", "IN_MEMORY_FRAMES"]

IGNORE = -100


@dataclass
class Frame:
    """A training / validation frame: a cloud with rings and per-point labels (1/0/-1).

    ``n_rings`` is the frame's own row count (another sensor, or a beam-subsampled copy);
    None takes the training sensor's. A training step batches frames of one row count.
    """

    name: str
    cloud: Cloud
    labels: np.ndarray
    source: str = ""
    n_rings: int | None = None


@dataclass(frozen=True)
class TrainConfig:
    """Training configuration (every field is recorded next to the outputs).

    Attributes
    ----------
    model : str
        Paper topology name.
    columns : int
        Azimuth bins of the encoding (paper 360).
    sensor : str
        Sensor profile of the training data.
    schedule : {"paper", "fast"}
    pretrain_steps, finetune_steps : int
        Optimiser steps of each phase (a phase with no data is skipped).
    batch : int
        Frames per step (paper 4).
    lr : float or None
        Base learning rate (None: the schedule's).
    eval_every : int
        Validation (and checkpoint) interval in steps.
    seed : int
    augment : bool
    height_jitter : float
        Max sensor-height change, metres.
    tilt_deg : float
        Max roll / pitch, degrees.
    beam_subsample : int
        1: off; k: also train on every k-th ring (with probability 0.25).
    range_weight : float
        Range-aware loss: a bin's loss weighs ``1 + range_weight * min(d, 60 m) / 20 m`` (d its
        horizontal range), so distant ground counts more; 0 (default): every bin alike.
    boundary_weight : float
        Boundary-aware loss: a labelled bin next to a labelled bin of the other class (the row
        above or below, the column left or right, the columns wrapping round: the image is a
        cylinder) weighs ``1 + boundary_weight``, so the net learns where ground meets a
        wall, a fence or a car; 0 (default): every bin alike. It multiplies the range weight.
    fill : {"ring", "column"}
        How empty bins of the range images are filled (:func:`pcground.cnn.inference.
        encode_frame`): ``"ring"`` (default) along the ring, as :func:`pcground.encoding.encode`
        does; ``"column"`` per column across rings only, leading and trailing gaps 0 (the
        authors' convention). Recorded in the weights (``meta["fill"]``), so the segmenter
        encodes the same way.
    ignore_intensity : bool
        Train with the intensity channel zeroed, for data whose intensity does not carry over
        from one source or sensor to another; recorded in the weights
        (``meta["ignore_intensity"]``), so the segmenter zeroes it too. Default False.
    extra_channels : tuple of str
        Input channels after the paper's three (:data:`pcground.encoding.EXTRA_CHANNELS`:
        ``valid``, ``z_range``, ``log_count``), in this order; recorded in the weights
        (``meta["extra_channels"]``, ``meta["in_channels"]``), so the segmenter encodes them
        too. Default none: the paper's input.
    threads : int or None
        torch CPU threads.
    """

    model: str = "L05+deconv"
    columns: int = 360
    sensor: str = "HDL-64E"
    schedule: str = "fast"
    pretrain_steps: int = 600
    finetune_steps: int = 300
    batch: int = 4
    lr: float | None = None
    eval_every: int = 100
    seed: int = 0
    augment: bool = True
    height_jitter: float = 0.15
    tilt_deg: float = 2.0
    beam_subsample: int = 1
    range_weight: float = 0.0
    boundary_weight: float = 0.0
    average_last: float = 0.0
    fill: str = "ring"
    ignore_intensity: bool = False
    extra_channels: tuple[str, ...] = ()
    threads: int | None = None
    notes: dict = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        from . import MODEL_NAMES

        if self.model not in MODEL_NAMES:
            raise ValueError(f"unknown model {self.model!r}; valid: {', '.join(MODEL_NAMES)}")
        if self.schedule not in ("paper", "fast"):
            raise ValueError("schedule must be 'paper' or 'fast'")
        for name in ("pretrain_steps", "finetune_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if self.batch < 1 or self.eval_every < 1 or self.columns < 8:
            raise ValueError("batch, eval_every must be >= 1 and columns >= 8")
        if not 0.0 <= self.range_weight <= 100.0:
            raise ValueError("range_weight must be in [0, 100]")
        if not 0.0 <= self.boundary_weight <= 100.0:
            raise ValueError(f"boundary_weight must be in [0, 100], got {self.boundary_weight!r}")
        if self.beam_subsample < 1:
            raise ValueError("beam_subsample must be >= 1")
        if not 0.0 <= self.average_last < 1.0:
            raise ValueError(f"average_last must be in [0, 1), got {self.average_last!r}")
        if self.fill not in FILLS:
            raise ValueError(f"fill must be 'ring' or 'column', got {self.fill!r}")
        object.__setattr__(self, "extra_channels", check_extra(self.extra_channels))
        get_sensor(self.sensor)

    @property
    def base_lr(self) -> float:
        return float(self.lr if self.lr is not None else (5e-4 if self.schedule == "paper"
                                                          else 2e-3))


# --- data -------------------------------------------------------------------------------------

#: :func:`load_frames` keeps at most this many frames in memory (about 2.7 MB each for a
#: KITTI scan); more are read from disk when a training step draws them (:class:`FrameStore`).
IN_MEMORY_FRAMES = 1000


@dataclass(frozen=True)
class _Stored:
    """Where a frame of a :class:`FrameStore` is read from."""

    dataset: Dataset
    index: int
    name: str
    source: str
    sensor: str

    def read(self) -> Frame:
        smp = self.dataset.sample(self.index)
        return Frame(self.name, with_rings(smp.cloud, self.sensor), smp.gt.astype(np.int8),
                     self.source)


@dataclass(frozen=True)
class _Spilled:
    """A frame of a recording (bag, pcap) that :func:`load_frames` read in its one pass over
    the recording and wrote to a spill folder (:class:`_Spill`), read back when used."""

    path: Path
    name: str
    source: str

    def read(self) -> Frame:
        with np.load(self.path, allow_pickle=False) as z:
            attrs = {k[5:]: z[k] for k in z.files if k.startswith("attr_")}
            meta = json.loads(str(z["meta"]))
            cloud = Cloud(np.ascontiguousarray(z["xyz"]), attrs, np.asarray(z["valid"]), meta)
            labels = np.asarray(z["labels"])
        return Frame(self.name, cloud, labels, self.source)


class _Spill:
    """A temporary folder of spilled recording frames (:class:`_Spilled`), removed when no
    :class:`FrameStore` holds it any more (or at exit)."""

    def __init__(self) -> None:
        import tempfile

        self._dir = tempfile.TemporaryDirectory(prefix="pcground-frames-")
        self.path = Path(self._dir.name)
        self.count = 0

    def write(self, frame: Frame) -> _Spilled:
        from ..io import atomic_open

        c = frame.cloud
        meta = {k: v for k, v in c.meta.items() if isinstance(v, (str, int, float, bool))}
        path = self.path / f"{self.count:07d}.npz"
        self.count += 1
        with atomic_open(path) as fh:
            np.savez(fh, xyz=c.xyz, valid=c.valid, labels=frame.labels,
                     meta=np.array(json.dumps(meta)),
                     **{f"attr_{k}": v for k, v in c.attrs.items()})
        return _Spilled(path, frame.name, frame.source)


class FrameStore(Sequence):
    """Training frames that are read when they are used: a whole sequence of heuristic labels
    (thousands of frames) trains in bounded memory.

    ``store[i]`` reads frame ``i`` from its dataset, or for a frame of a recording from the
    spill folder :func:`load_frames` wrote it to (its cloud with rings and its labels, as
    :func:`load_frames` builds them in memory), and keeps the ``cache`` most recently read;
    frames given as :class:`Frame` objects stay as they are. ``names`` and ``ring_counts``
    answer without reading. ``store + frames`` (a list or another store) concatenates.
    """

    def __init__(self, entries: Sequence[Frame | _Stored | _Spilled], *, cache: int = 64,
                 spills: Sequence[_Spill] = ()) -> None:
        from collections import OrderedDict

        self._entries = list(entries)
        self.cache = int(cache)
        self._cached: OrderedDict[int, Frame] = OrderedDict()
        self._spills = list(spills)  # the folders its spilled frames live in, kept alive

    def __len__(self) -> int:
        return len(self._entries)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return FrameStore(self._entries[i], cache=self.cache, spills=self._spills)
        e = self._entries[i]
        if isinstance(e, Frame):
            return e
        k = i % len(self._entries)
        hit = self._cached.get(k)
        if hit is not None:
            self._cached.move_to_end(k)
            return hit
        fr = e.read()
        self._cached[k] = fr
        while len(self._cached) > self.cache:
            self._cached.popitem(last=False)
        return fr

    @property
    def names(self) -> list[str]:
        """Every frame's name (nothing read)."""
        return [e.name for e in self._entries]

    @property
    def ring_counts(self) -> list[int | None]:
        """Every frame's ``n_rings`` (None: the training sensor's; nothing read)."""
        return [e.n_rings if isinstance(e, Frame) else None for e in self._entries]

    def __add__(self, other):
        more = other._entries if isinstance(other, FrameStore) else list(other)
        spills = self._spills + (other._spills if isinstance(other, FrameStore) else [])
        return FrameStore(self._entries + more, cache=self.cache, spills=spills)

    def __radd__(self, other):
        return FrameStore(list(other) + self._entries, cache=self.cache, spills=self._spills)

    def __repr__(self) -> str:
        stored = sum(not isinstance(e, Frame) for e in self._entries)
        return f"FrameStore({len(self)} frames, {stored} read on use, cache {self.cache})"


def _names(frames: Sequence[Frame]) -> list[str]:
    return frames.names if isinstance(frames, FrameStore) else [f.name for f in frames]


def _ring_counts(frames: Sequence[Frame]) -> list[int | None]:
    return frames.ring_counts if isinstance(frames, FrameStore) else [f.n_rings for f in frames]


def load_frames(paths: Sequence, *, sensor: str = "HDL-64E", protocol: str = "patchworkpp",
                xyz_only: bool | None = None, lazy: bool | None = None,
                ) -> list[Frame] | FrameStore:
    """Frames with labels from files, folders or ``pcground label`` output folders.

    Each path is opened as a :class:`~pcground.datasets.Dataset`: a ``pcground label`` folder
    gives its heuristic labels with the frames they were made from (source ``"heuristic"``);
    a frame, a folder or a SemanticKITTI tree gives the human ground truth of its frames
    (source ``"human"``). Frames without labels are skipped.

    Parameters
    ----------
    lazy : bool or None
        Read each frame file when training draws it (a :class:`FrameStore`) instead of all
        now (a list); None (default): lazily where there are more than
        :data:`IN_MEMORY_FRAMES`. Frames inside recordings (bags, pcaps) are read now, in one
        pass per recording; lazily, each is written to a temporary spill folder as it comes
        (removed with the store) and read from there when used, so a long recording trains
        in bounded memory too.
    """
    entries: list[Frame | _Stored | _Spilled] = []
    pending = []
    for p in paths:
        ds = Dataset(p, xyz_only=xyz_only, protocol=protocol)
        for ref in ds.frames:
            if ref.gt_path is None:
                log.warning("no ground truth for %s: skipped", ref.path)
        labelled = ds.with_ground_truth()
        pending.append((labelled, "human" if ds.has_human_labels else "heuristic"))
    n = sum(len(ds) for ds, _ in pending)
    lazy = n > IN_MEMORY_FRAMES if lazy is None else bool(lazy)
    if lazy:
        log.info("%d labelled frames: read from disk when training draws them", n)
    spill = None
    for ds, source in pending:
        now = ds
        if lazy:  # frame files later; a recording's frames now, in one pass over it
            for i, ref in enumerate(ds.frames):
                if ds.source_of(ref) is None:
                    entries.append(_Stored(ds, i, ref.name, source, sensor))
            now = ds.select([r for r in ds.frames if ds.source_of(r) is not None])
        for smp in now.stream_samples():
            fr = Frame(smp.name, with_rings(smp.cloud, sensor), smp.gt.astype(np.int8), source)
            if lazy:
                spill = spill or _Spill()
                fr = spill.write(fr)
            entries.append(fr)
    if lazy and spill is not None:
        log.info("%d frames of recordings written to %s, read back when used", spill.count,
                 spill.path)
    return FrameStore(entries, spills=[spill] if spill is not None else []) if lazy else entries


def simulated_frames(n: int, *, sensor: str = "HDL-64E", seed: int = 1000) -> list[Frame]:
    """``n`` simulated scans over the scene presets, with exact labels."""
    from .. import sim

    presets = ("urban", "suburban", "hilly", "offroad")
    out = []
    for k in range(n):
        preset = presets[k % len(presets)]
        rng = np.random.default_rng(seed + k)
        mount = sim.Mount(height=float(get_sensor(sensor).mount_height + rng.uniform(-0.1, 0.1)))
        cloud, ground = sim.scan(sim.make_scene(preset, seed=seed + k), sensor=sensor,
                                 seed=seed + k, mount=mount)
        out.append(Frame(f"sim-{preset}-{seed + k}", cloud, ground.astype(np.int8), "sim"))
    return out


def bin_targets(index: np.ndarray, labels: np.ndarray, n_bins: int) -> np.ndarray:
    """Per-bin target: 0 ground, 1 not ground (class ids), IGNORE without a labelled majority."""
    ok = (index >= 0) & (labels >= 0)
    g = np.bincount(index[ok], weights=(labels[ok] == 1), minlength=n_bins)
    n = np.bincount(index[ok], weights=(labels[ok] == 0), minlength=n_bins)
    t = np.full(n_bins, IGNORE, dtype=np.int64)
    t[g > n] = 0
    t[n > g] = 1
    return t


def _augment(frame: Frame, cfg: TrainConfig, rng: np.random.Generator, subsample: int = 1):
    """A randomly rotated / mirrored / tilted / height-shifted copy of the frame (points), with
    every ``subsample``-th ring kept. Returns (cloud, labels)."""
    xyz = frame.cloud.xyz.astype(np.float64)
    rings = frame.cloud.ring
    labels = frame.labels
    inten = None if cfg.ignore_intensity else frame.cloud.intensity
    if cfg.augment:
        rot = rotation_rpy(yaw_deg=np.degrees(rng.uniform(-np.pi, np.pi)))
        if rng.random() < 0.5:
            rot = rot @ np.diag([1.0, -1.0, 1.0])  # left-right mirror
        roll, pitch = rng.uniform(-cfg.tilt_deg, cfg.tilt_deg, 2)
        xyz = xyz @ (rotation_rpy(roll, pitch) @ rot).T
        xyz[:, 2] -= rng.uniform(-cfg.height_jitter, cfg.height_jitter)
    if subsample > 1:
        keep = (rings % subsample) == int(rng.integers(0, subsample))
        xyz, labels, rings = xyz[keep], labels[keep], (rings[keep] // subsample)
        inten = inten[keep] if inten is not None else None
    cloud = as_cloud(xyz.astype(np.float32), ring=rings.astype(np.int32), intensity=inten)
    return cloud, labels


def _sample(frame: Frame, cfg: TrainConfig, rng: np.random.Generator, n_rings: int,
            subsample: int = 1):
    cloud, labels = _augment(frame, cfg, rng, subsample)
    rows = n_rings // subsample
    img = refill(encode(cloud, cfg.columns, sensor=cfg.sensor, n_rings=rows,
                        extra=cfg.extra_channels), cfg.fill)
    t = bin_targets(img.index, labels, rows * cfg.columns).reshape(rows, cfg.columns)
    t[~img.valid] = IGNORE
    return img.data, t


# --- evaluation -------------------------------------------------------------------------------

def evaluate_model(net, frames: Sequence[Frame], cfg: TrainConfig, device,
                   max_range: float | None = None) -> dict:
    """Point-level metrics of ``net`` on ``frames`` (the ``cnn`` segmenter's pipeline,
    :func:`pcground.cnn.inference.ground_scores`, in fp32)."""
    from ..evaluation import Accumulator
    from .inference import Engine, ground_scores

    n_rings = get_sensor(cfg.sensor).n_beams
    engine = Engine(net, device=device, precision="fp32")
    acc = Accumulator()
    for fr in frames:
        sub = fr.cloud if fr.cloud.all_valid else fr.cloud.subset(fr.cloud.valid)
        if cfg.ignore_intensity:   # as the segmenter feeds such weights
            sub = sub.with_attrs(intensity=np.zeros(len(sub), np.float32))
        score = np.zeros(len(fr.cloud), np.float32)
        score[fr.cloud.valid] = ground_scores(engine, [sub], columns=cfg.columns,
                                              n_rings=n_rings, sensor=cfg.sensor,
                                              fill=cfg.fill, extra=cfg.extra_channels)[0]
        acc.add(score >= 0.5, fr.labels, valid=fr.cloud.valid, score=score,
                xyz=fr.cloud.xyz, max_range=max_range)
    return {"mean": acc.mean(), "pooled": acc.pooled(),
            "per_frame": {fr.name: m.f1 for fr, m in zip(frames, acc.frames)}}


# --- training ---------------------------------------------------------------------------------

def class_boundary(target):
    """Labelled bins next to a labelled bin of the other class (bool, the shape of ``target``,
    (B, R, C) class ids with :data:`IGNORE`): the row above or below, the column left or
    right, the columns wrapping round."""
    import torch

    lab = target != IGNORE
    out = torch.zeros_like(lab)
    vert = lab[:, 1:] & lab[:, :-1] & (target[:, 1:] != target[:, :-1])
    out[:, 1:] |= vert
    out[:, :-1] |= vert
    horiz = lab & torch.roll(lab, 1, dims=2) & (target != torch.roll(target, 1, dims=2))
    return out | horiz | torch.roll(horiz, -1, dims=2)


def _loss(loss_fn, logits, target, x, range_weight: float, boundary_weight: float = 0.0):
    """Cross-entropy over labelled bins; with ``range_weight`` each bin weighs
    ``1 + range_weight * min(d, 60) / 20`` (d = exp of the encoded log-range channel), with
    ``boundary_weight`` the bins of :func:`class_boundary` ``1 + boundary_weight`` times
    more."""
    import torch

    if range_weight <= 0 and boundary_weight <= 0:
        return loss_fn(logits, target)
    ce = torch.nn.functional.cross_entropy(logits, target, ignore_index=IGNORE,
                                           reduction="none")
    w = (target != IGNORE).to(ce.dtype)
    if range_weight > 0:
        d = torch.exp(x[:, 1]).clamp(max=60.0)
        w = w * (1.0 + range_weight * d / 20.0)
    if boundary_weight > 0:
        w = w * (1.0 + boundary_weight * class_boundary(target).to(ce.dtype))
    return (ce * w).sum() / w.sum().clamp(min=1e-6)


def _optimizer(net, cfg: TrainConfig, steps: int):
    import torch

    if cfg.schedule == "paper":
        opt = torch.optim.SGD(net.parameters(), lr=cfg.base_lr, momentum=0.9, weight_decay=5e-4)
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, int(steps * 2 / 3)),
                                                gamma=0.1)
    else:
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.base_lr, weight_decay=1e-4)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.base_lr,
                                                    total_steps=max(1, steps), pct_start=0.15)
    return opt, sched


def train(
    cfg: TrainConfig,
    out: Path,
    *,
    pretrain: Sequence[Frame] = (),
    finetune: Sequence[Frame] = (),
    val: Sequence[Frame] = (),
    resume: bool = False,
    progress: bool = True,
    device: str = "auto",
    init: str | Path | None = None,
    threshold: float = 0.5,
) -> dict:
    """Pre-train, fine-tune and validate; write weights, history, curve and config into ``out``.

    ``init`` starts from a weights file of the same topology and ``fill`` (e.g. a shared
    pre-training run, whose frames are then recorded as this run's pre-training frames too);
    ``threshold`` is the decision threshold stored with the weights. Validation frames are
    only recorded (the history, the curve, the final metrics): nothing is chosen on them, and
    the weights are the last step's.

    Returns the final validation metrics (empty without validation frames).
    """
    import torch
    from tqdm import tqdm

    from ..io import atomic_open, atomic_write_text
    from .models import build_model
    from .weights_io import save_weights

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(cfg.seed)
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    n_rings = get_sensor(cfg.sensor).n_beams
    net = build_model(cfg.model, 3 + len(cfg.extra_channels)).to(dev)
    init_training: dict = {}
    if init is not None:
        from .weights_io import load_weights

        blob = load_weights(init)
        if blob["model"] != cfg.model:
            raise ValueError(f"init weights {init} are {blob['model']!r}, not {cfg.model!r}")
        init_fill = str(blob["meta"].get("fill", "ring"))
        if init_fill != cfg.fill:
            raise ValueError(f"init weights {init} were trained on fill={init_fill!r} range "
                             f"images, this run encodes with fill={cfg.fill!r}; train every "
                             "phase with one fill (TrainConfig.fill)")
        init_extra = tuple(blob["meta"].get("extra_channels", ()))
        if init_extra != cfg.extra_channels:
            raise ValueError(f"init weights {init} take the extra input channels "
                             f"{list(init_extra)}, this run {list(cfg.extra_channels)}; train "
                             "every phase with the same channels (TrainConfig.extra_channels)")
        if bool(blob["meta"].get("ignore_intensity", False)) != cfg.ignore_intensity:
            # a transfer (benchmarks/train_anybeam.py starts intensity-free runs from KITTI
            # weights): the weights record this run's choice
            log.info("init weights %s were trained with ignore_intensity=%s; this run trains "
                     "with %s", init, not cfg.ignore_intensity, cfg.ignore_intensity)
        net.load_state_dict(blob["state_dict"])
        init_training = dict(blob["meta"].get("training") or {})
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {threshold!r}")
    phases = [(name, frames, steps) for name, frames, steps in
              (("pretrain", _frames(pretrain), cfg.pretrain_steps),
               ("finetune", _frames(finetune), cfg.finetune_steps))
              if len(frames) and steps > 0]
    if not phases and init is None:
        raise ValueError("nothing to train: give pre-training and/or fine-tuning frames "
                         "and a positive number of steps")
    history: list[dict] = []
    start_phase, start_step = 0, 0
    ckpt_path = out / "checkpoint.pt"
    state = None
    if resume and ckpt_path.is_file():
        try:
            state = torch.load(ckpt_path, map_location=dev, weights_only=True)
            net.load_state_dict(state["model"])
            for key in ("history", "phase", "step", "optimizer", "scheduler", "rng",
                        "torch_rng"):
                state[key]  # noqa: B018 - every key a resume needs
        except Exception as err:  # torch raises several types for corrupt archives
            raise ValueError(f"--resume: {ckpt_path} ({ckpt_path.stat().st_size} bytes) is not "
                             f"a usable checkpoint ({type(err).__name__}: {err}); delete it to "
                             "start over") from None
        history = state["history"]
        start_phase, start_step = state["phase"], state["step"]
        log.info("resuming at phase %d step %d", start_phase, start_step)
    loss_fn = torch.nn.CrossEntropyLoss(ignore_index=IGNORE)
    t_start = time.time()
    for pi, (pname, frames, steps) in enumerate(phases):
        if pi < start_phase:
            continue
        opt, sched = _optimizer(net, cfg, steps)
        first = 0
        rng = np.random.default_rng(cfg.seed * 1000 + pi)
        if state is not None and pi == start_phase:
            opt.load_state_dict(state["optimizer"])
            if state.get("phase_steps") == steps:
                sched.load_state_dict(state["scheduler"])
            else:  # the phase was lengthened or shortened: follow the new schedule from here
                import warnings

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    for _ in range(min(start_step, steps)):
                        sched.step()
            rng.bit_generator.state = state["rng"]
            torch.set_rng_state(state["torch_rng"])
            first = start_step
        bar = tqdm(range(first, steps), desc=f"{cfg.model} {pname}", unit="step",
                   disable=not progress, initial=first, total=steps)
        run_loss = None
        rows = np.array([r or n_rings for r in _ring_counts(frames)])
        # weight averaging: the running mean of the iterates after the steps > avg_from
        avg_from = (steps - int(round(cfg.average_last * steps))
                    if pname == "finetune" and cfg.average_last > 0 else steps)
        average: dict | None = None
        n_avg = 0
        if state is not None and pi == start_phase and state.get("average") is not None:
            average, n_avg = state["average"]["weights"], int(state["average"]["n"])
        for step in bar:
            net.train()
            first_i = int(rng.integers(0, len(frames)))  # one row count per batch
            group = np.flatnonzero(rows == rows[first_i])
            idx = np.r_[first_i, rng.choice(group, cfg.batch - 1)] if cfg.batch > 1 else \
                np.array([first_i])
            r = int(rows[first_i])
            sub = cfg.beam_subsample if (cfg.beam_subsample > 1 and rng.random() < 0.25
                                         and r % cfg.beam_subsample == 0) else 1
            xs, ts = zip(*(_sample(frames[i], cfg, rng, r, sub) for i in idx))
            x = torch.from_numpy(np.stack(xs)).to(dev)
            t = torch.from_numpy(np.stack(ts)).to(dev)
            loss = _loss(loss_fn, net(x), t, x, cfg.range_weight, cfg.boundary_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if step + 1 > avg_from:  # state_dict() tensors are detached already
                n_avg += 1
                if average is None:
                    average = {k: v.clone() for k, v in net.state_dict().items()}
                else:
                    for k, v in net.state_dict().items():
                        average[k] += (v - average[k]) / n_avg
            lv = float(loss.detach())
            run_loss = lv if run_loss is None else 0.95 * run_loss + 0.05 * lv
            bar.set_postfix(loss=f"{run_loss:.4f}")
            done = step + 1
            if done % cfg.eval_every == 0 or done == steps:
                row = {"phase": pname, "step": done, "loss": run_loss,
                       "lr": float(opt.param_groups[0]["lr"]),
                       "elapsed_s": time.time() - t_start}
                if val:
                    ev = evaluate_model(net, val, cfg, dev)
                    row.update(val_f1=ev["mean"]["f1"], val_ap=ev["pooled"]["ap"],
                               val_precision=ev["mean"]["precision"],
                               val_recall=ev["mean"]["recall"])
                    log.info("%s step %d: loss %.4f val F1 %.4f AP %.4f", pname, done,
                             run_loss, row["val_f1"], row["val_ap"])
                history.append(row)
                with atomic_open(ckpt_path) as fh:
                    torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(),
                                "scheduler": sched.state_dict(), "phase": pi, "step": done,
                                "phase_steps": steps,
                                "history": history, "rng": rng.bit_generator.state,
                                "torch_rng": torch.get_rng_state(),
                                "average": None if average is None else
                                {"weights": average, "n": n_avg}}, fh)
        bar.close()
        if average is not None:  # the phase's result is the mean of its last iterates
            net.load_state_dict(average)
            log.info("%s: weights averaged over the last %d steps", pname, n_avg)
        state = None
    final = evaluate_model(net, val, cfg, dev) if val else {}
    final_near = evaluate_model(net, val, cfg, dev, max_range=60.0) if val else {}
    all_rows = sorted({r or n_rings for _, fr, _ in phases for r in _ring_counts(fr)})
    meta = {"in_channels": 3 + len(cfg.extra_channels), "n_rings": n_rings,
            "columns": cfg.columns, "sensor": cfg.sensor,
            "height_norm": 3.0, "threshold": float(threshold), "fill": cfg.fill,
            **({"extra_channels": list(cfg.extra_channels)} if cfg.extra_channels else {}),
            **({"ignore_intensity": True} if cfg.ignore_intensity else {}),
            **({"any_beams": True, "trained_rows": all_rows} if all_rows != [n_rings] else {}),
            "training": {**{k: v for k, v in asdict(cfg).items() if k != "notes"},
                         "notes": cfg.notes,
                         "init": str(init) if init is not None else None,
                         "init_steps": {k: init_training.get(k) for k in
                                        ("pretrain_steps", "finetune_steps")} if init else None,
                         "pretrain_frames": list(init_training.get("pretrain_frames", []))
                         + list(init_training.get("finetune_frames", []))
                         + _names(pretrain),
                         "finetune_frames": _names(finetune),
                         "val_frames": _names(val),
                         "seconds": time.time() - t_start},
            "metrics": {"val": _jsonable(final), "val_60m": _jsonable(final_near)}}
    save_weights(out / "weights.pt", cfg.model, net.state_dict(), meta)
    atomic_write_text(out / "train_config.json", json.dumps(meta["training"], indent=2) + "\n")
    atomic_write_text(out / "metrics.json", json.dumps(meta["metrics"], indent=2) + "\n")
    keys = sorted({k for r in history for k in r})
    lines = [",".join(keys)] + [",".join(str(r.get(k, "")) for k in keys) for r in history]
    atomic_write_text(out / "history.csv", "\n".join(lines) + "\n")
    _plot_curve(history, out / "curve.png", cfg.model)
    return final


def _frames(frames) -> Sequence[Frame]:
    """A phase's frames: a :class:`FrameStore` as it is (read on use), anything else listed."""
    return frames if isinstance(frames, FrameStore) else list(frames)


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, float) and not math.isfinite(d):
        return None
    if isinstance(d, (np.floating, np.integer)):
        return d.item()
    return d


def _plot_curve(history: list[dict], path: Path, title: str) -> None:
    from ..viz import _plt, _save

    if not history:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(1, len(history) + 1)
    ax.plot(x, [r["loss"] for r in history], "o-", label="training loss (smoothed)")
    ax.set_xlabel("evaluation point")
    ax.set_ylabel("loss")
    ticks = [f"{r['phase'][:3]}{r['step']}" for r in history]
    ax.set_xticks(x, ticks, rotation=60, fontsize=7)
    if any("val_f1" in r for r in history):
        ax2 = ax.twinx()
        ax2.plot(x, [r.get("val_f1", np.nan) for r in history], "s-", color="tab:green",
                 label="validation F1")
        ax2.plot(x, [r.get("val_ap", np.nan) for r in history], "^-", color="tab:red",
                 label="validation AP")
        ax2.set_ylabel("validation")
        ax2.legend(loc="lower right", fontsize=8)
    ax.legend(loc="upper center", fontsize=8)
    ax.set_title(title)
    _save(fig, path)
    plt.close(fig)
