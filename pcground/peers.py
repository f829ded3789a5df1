"""Peer methods from other packages, wrapped as pcground segmenters.

Registered only when their package can be imported (``pip install pcground[peers]``):

=============  =====================  ==========================================================
method         package                notes
=============  =====================  ==========================================================
patchworkpp    ``pypatchworkpp``      Patchwork++; a fresh instance per frame unless
                                      ``sequence=True`` (then the adaptive state is kept)
patchwork      ``pypatchworkpp``      Patchwork (the original); same
linefit        ``linefit``            Himmelsbach et al.'s line fit; KITTI default config or
                                      ``config_path`` to its TOML file
ransac         ``open3d``             one plane by ``segment_plane``, seeded
=============  =====================  ==========================================================

Patchwork(++) and LineFit return a set of ground points, no confidence: their ``score`` is the
mask as 0/1 (the PR plots draw them as single operating points, as the paper draws Zhang et
al.). RANSAC's score is the logistic of the distance margin to the plane; because Open3D's
multithreaded ``segment_plane`` is not reproducible even when seeded, its plane is refined by
least squares on its inliers to a fixed point, which makes the result deterministic.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass

import numpy as np

from .cloud import Cloud
from .methods import GroundSegmenter, MethodConfig

__all__ = ["available_peers", "PatchworkppSegmenter", "PatchworkSegmenter", "RansacSegmenter",
           "LinefitSegmenter"]

def available_peers() -> dict[str, str]:
    """Peer method name -> import path, for the peers whose package is installed (from the
    one method table, :data:`pcground.registry.BUILTIN_METHODS`)."""
    from .registry import BUILTIN_METHODS, _available

    return {name: b.target for name, b in BUILTIN_METHODS.items()
            if b.requires is not None and _available(b.requires)}


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C++ code that prints to file descriptor 1 (Patchwork++'s constructor does)."""
    try:
        fd = os.dup(1)
    except OSError:  # pragma: no cover - no stdout
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


@dataclass(frozen=True)
class PatchworkConfig(MethodConfig):
    """Configuration of the Patchwork / Patchwork++ wrappers.

    Attributes
    ----------
    sensor_height : float
        Sensor height above the ground, metres (default 1.723, the packages' KITTI value).
    sequence : bool
        Keep one instance across ``segment`` calls (adaptive thresholds of a sequence);
        default False: a fresh instance per frame, as for unrelated frames.
    """

    sensor_height: float = 1.723
    sequence: bool = False

    def __post_init__(self) -> None:
        self._check_positive("sensor_height")
        self._check("sequence", isinstance(self.sequence, bool), "must be True or False")


class _PatchworkBase(GroundSegmenter):
    Config = PatchworkConfig
    uses_intensity = True  # Patchwork++'s reflected-noise removal reads intensity
    _cls = ""
    _params = ""

    def __init__(self, config=None, **params) -> None:
        super().__init__(config, **params)
        self._instance = None

    @property
    def cacheable(self) -> bool:
        return not self.config.sequence

    def _new(self):
        import pypatchworkpp

        p = getattr(pypatchworkpp, self._params)()
        p.verbose = False
        p.sensor_height = float(self.config.sensor_height)
        with _quiet_stdout():
            return getattr(pypatchworkpp, self._cls)(p)

    def _segment(self, cloud: Cloud, timings):
        t0 = time.perf_counter()
        if self._instance is None or not self.config.sequence:
            self._instance = self._new()
        pts = np.zeros((len(cloud), 4), dtype=np.float32)
        pts[:, :3] = cloud.xyz
        if cloud.intensity is not None:
            pts[:, 3] = cloud.intensity
        self._instance.estimateGround(pts)
        idx = np.asarray(self._instance.getGroundIndices(), dtype=np.int64).ravel()
        mask = np.zeros(len(cloud), dtype=bool)
        idx = idx[(idx >= 0) & (idx < len(cloud))]
        mask[idx] = True
        timings["peer"] = (time.perf_counter() - t0) * 1e3
        return mask.astype(np.float32), mask


class PatchworkppSegmenter(_PatchworkBase):
    """Patchwork++ (``pypatchworkpp.patchworkpp``)."""

    name = "patchworkpp"
    _cls = "patchworkpp"
    _params = "Parameters"


class PatchworkSegmenter(_PatchworkBase):
    """Patchwork (``pypatchworkpp.patchwork``)."""

    name = "patchwork"
    _cls = "patchwork"
    _params = "PatchworkParams"


@dataclass(frozen=True)
class LinefitConfig(MethodConfig):
    """Configuration of :class:`LinefitSegmenter`.

    Attributes
    ----------
    config_path : str or None
        linefit's TOML configuration (``sensor_height`` etc.); None uses its KITTI defaults.
    """

    config_path: str | None = None

    def __post_init__(self) -> None:
        if self.config_path is not None and not os.path.isfile(self.config_path):
            raise ValueError(f"LinefitConfig.config_path: no such file {self.config_path!r}")


class LinefitSegmenter(GroundSegmenter):
    """LineFit (``linefit.ground_seg``).

    Not bit-for-bit deterministic: linefit 1.1 labels points from several threads into one
    shared ``std::vector<bool>`` (bit-packed, so neighbouring labels share a word), and a few
    labels (about 1e-4 of the points, measured on a simulated HDL-64E scan) differ from run
    to run. Its thread count is not reachable without replacing every other default.
    """

    name = "linefit"
    Config = LinefitConfig
    deterministic = False

    def __init__(self, config=None, **params) -> None:
        super().__init__(config, **params)
        from linefit import ground_seg

        with _quiet_stdout():
            self._fn = (ground_seg(self.config.config_path) if self.config.config_path
                        else ground_seg())

    def _segment(self, cloud: Cloud, timings):
        t0 = time.perf_counter()
        lab = np.asarray(self._fn.run(np.ascontiguousarray(cloud.xyz))).ravel()
        if lab.shape[0] != len(cloud):
            raise RuntimeError(f"linefit returned {lab.shape[0]} labels for {len(cloud)} points")
        mask = lab.astype(bool)
        timings["peer"] = (time.perf_counter() - t0) * 1e3
        return mask.astype(np.float32), mask


@dataclass(frozen=True)
class RansacConfig(MethodConfig):
    """Configuration of :class:`RansacSegmenter` (Open3D ``segment_plane``).

    Attributes
    ----------
    distance : float
        Inlier distance to the plane, metres (default 0.2).
    iterations : int
        RANSAC iterations (default 200).
    seed : int
        Random seed (Open3D's global generator is seeded before each fit).
    max_height : float
        Only points lower than this (z, metres, sensor frame) take part in the fit
        (default -1.0: below the sensor).
    softness : float
        Logistic scale of the score, metres (default 0.05).
    """

    distance: float = 0.2
    iterations: int = 200
    seed: int = 0
    max_height: float = -1.0
    softness: float = 0.05

    def __post_init__(self) -> None:
        self._check_positive("distance", "softness")
        self._check_finite("max_height")
        self._check("iterations", isinstance(self.iterations, int) and self.iterations > 0,
                    "must be a positive integer")
        self._check("seed", isinstance(self.seed, int), "must be an integer")


def _refine_plane(pts: np.ndarray, plane: np.ndarray, distance: float,
                  iterations: int = 10) -> np.ndarray:
    """Least-squares refinement of a RANSAC plane on its inliers, to a fixed point.

    Open3D's multithreaded ``segment_plane`` is not reproducible even with a seed (its
    hypotheses depend on thread timing); refitting the plane to its inliers until the inlier
    set stops changing makes the result independent of which good hypothesis won.
    """
    n = plane[:3] / max(np.linalg.norm(plane[:3]), 1e-12)
    off = plane[3] / max(np.linalg.norm(plane[:3]), 1e-12)
    prev = None
    for _ in range(iterations):
        inl = np.abs(pts @ n + off) <= distance
        if inl.sum() < 3 or (prev is not None and np.array_equal(inl, prev)):
            break
        prev = inl
        q = pts[inl]
        c = q.mean(axis=0)
        _, _, vt = np.linalg.svd(q - c, full_matrices=False)
        n = vt[-1] if vt[-1][2] >= 0 else -vt[-1]
        off = -float(n @ c)
    return np.array([*n, off])


class RansacSegmenter(GroundSegmenter):
    """One ground plane by RANSAC (Open3D), refined by least squares on its inliers; see
    :class:`RansacConfig`."""

    name = "ransac"
    Config = RansacConfig

    def _segment(self, cloud: Cloud, timings):
        import open3d as o3d

        cfg: RansacConfig = self.config
        t0 = time.perf_counter()
        xyz = cloud.xyz.astype(np.float64)
        low = np.flatnonzero(xyz[:, 2] < cfg.max_height)
        if low.size < 3:
            low = np.arange(len(xyz))
        if low.size < 3:
            d = np.full(len(xyz), np.inf)
        else:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz[low]))
            o3d.utility.random.seed(int(cfg.seed))
            plane, _ = pc.segment_plane(float(cfg.distance), 3, int(cfg.iterations))
            plane = _refine_plane(xyz[low], np.asarray(plane, np.float64), cfg.distance)
            d = np.abs(xyz @ plane[:3] + plane[3])
        margin = cfg.distance - d
        score = 1.0 / (1.0 + np.exp(-np.clip(margin / cfg.softness, -60, 60)))
        timings["peer"] = (time.perf_counter() - t0) * 1e3
        return score.astype(np.float32), margin >= 0
