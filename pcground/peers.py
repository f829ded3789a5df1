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
ransac         (none)                 one plane by seeded RANSAC (Open3D ``segment_plane``'s
                                      algorithm, run sequentially so it is reproducible)
=============  =====================  ==========================================================

**The mounting is detected by default**, as for every other method: Patchwork(++) and
LineFit take ``sensor_height="auto"`` and RANSAC ``frame="auto"`` (the cloud is levelled and
its optical centre moved to the origin by :func:`pcground.autodetect.detect_setup`, its own
heading kept, and the detected values go to ``params["detected"]``). The packages' own
published behaviour -- a KITTI sensor at 1.723 m (Patchwork), linefit's compiled-in
configuration, RANSAC in the cloud's own frame -- is :data:`PUBLISHED`
(``make_segmenter(name, **PUBLISHED[name])``): the benchmarks use it where a peer is the
reference.

Patchwork(++) and LineFit return a set of ground points, no confidence: their ``score`` is the
mask as 0/1 (the PR plots draw them as single operating points, as the paper draws Zhang et
al.). RANSAC's score is the logistic of the distance margin to the plane. Open3D's
``segment_plane`` is multithreaded and not reproducible even when seeded (its hypotheses
depend on thread timing; on a degenerate 54-point cloud under CPU load two different masks
came out of 1000 calls), so the hypotheses here are drawn and scored sequentially from the
seed -- Open3D's algorithm (3-point planes, most inliers wins) -- and the winner is refined by
least squares on its inliers to a fixed point.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from .cloud import Cloud
from .methods import GroundSegmenter, MethodConfig

__all__ = ["available_peers", "PatchworkppSegmenter", "PatchworkSegmenter", "RansacSegmenter",
           "LinefitSegmenter", "PUBLISHED", "LINEFIT_BUILTIN_HEIGHT",
           "RANSAC_REFERENCE_HEIGHT"]

#: The sensor height of linefit's compiled-in (KITTI) configuration, metres: with
#: ``sensor_height="auto"`` the cloud is levelled and shifted so that its detected ground lies
#: this far below the sensor. (Probed on a simulated HDL-64E scan: the built-in configuration
#: segments it equally well with the ground 1.6-1.8 m below, not at 1.4 or 1.9 m;
#: ``tests/test_peers.py`` checks the plateau.)
LINEFIT_BUILTIN_HEIGHT = 1.73

#: The sensor height (metres) that RANSAC's ``max_height`` default assumes (KITTI's): with
#: ``frame="auto"`` the levelled cloud is shifted so that its detected ground lies this far
#: below the sensor.
RANSAC_REFERENCE_HEIGHT = 1.73

#: Each peer's parameters for its package's own published behaviour (no detection): the
#: reference configuration of the benchmarks and the cross-validation tables.
PUBLISHED: dict[str, dict] = {
    "patchworkpp": {"sensor_height": 1.723},
    "patchwork": {"sensor_height": 1.723},
    "linefit": {"sensor_height": None},
    "ransac": {"frame": "cloud"},
}

def available_peers() -> dict[str, str]:
    """Peer method name -> import path, for the peers whose package is installed (from the
    one method table, :data:`pcground.registry.BUILTIN_METHODS`)."""
    from .registry import BUILTIN_METHODS, _available

    return {name: b.target for name, b in BUILTIN_METHODS.items()
            if b.target.startswith(__name__ + ":") and _available(b.requires)}


def _detected_setup(seg: GroundSegmenter, cloud: Cloud):
    """The setup :meth:`GroundSegmenter.segment` resolved on the whole cloud when ``seg``
    detects its mounting (``seg.detects_sensor``), else None."""
    if not seg.detects_sensor:
        return None
    from .autodetect import detect_setup

    return detect_setup(cloud, need_rings=False)


def _outputs(mask: np.ndarray, setup, score: np.ndarray | None = None) -> tuple:
    """A peer's ``_segment`` result: (score, mask), plus ``{"detected": ...}`` when the
    mounting was detected. ``score`` defaults to the mask as 0/1."""
    score = mask.astype(np.float32) if score is None else score
    if setup is None:
        return score, mask
    return score, mask, {"detected": setup.to_dict()}


#: Serialises :func:`_quiet_stdout`: two threads swapping file descriptor 1 at once could
#: each save the other's /dev/null and leave the process's stdout silenced for good.
_STDOUT_LOCK = threading.RLock()


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C++ code that prints to file descriptor 1 (Patchwork++'s constructor does).

    The descriptor is the process's: whatever another thread writes to it meanwhile is lost
    too, so keep the block short (a constructor)."""
    with _STDOUT_LOCK:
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


class _PeerConfig(MethodConfig):
    """Shared checks of the peer configs: tuples for list fields, types of the rest."""

    _tuples: tuple[str, ...] = ()

    def _auto_height(self) -> bool:
        return isinstance(getattr(self, "sensor_height", None), str) and \
            self.sensor_height.lower() == "auto"

    def _normalise(self) -> None:
        if isinstance(getattr(self, "sensor_height", None), str) and not self._auto_height():
            raise ValueError(f"{type(self).__name__}.sensor_height = {self.sensor_height!r}: "
                             "must be a height in metres or 'auto'")
        for name in self._tuples:
            v = getattr(self, name)
            if not isinstance(v, (list, tuple)) or not v:
                raise ValueError(f"{type(self).__name__}.{name} = {v!r}: must be a non-empty "
                                 "list of numbers")
            object.__setattr__(self, name, tuple(v))
            for x in v:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
                    raise ValueError(f"{type(self).__name__}.{name} = {v!r}: must hold finite "
                                     "numbers")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in self._tuples or (f.name == "sensor_height" and self._auto_height()):
                continue
            if isinstance(f.default, bool):
                self._check(f.name, isinstance(v, bool), "must be True or False")
            elif isinstance(f.default, int):
                self._check(f.name, isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                            "must be a non-negative integer")
            elif isinstance(f.default, float):
                self._check_finite(f.name)


@dataclass(frozen=True)
class PatchworkppConfig(_PeerConfig):
    """Configuration of the Patchwork++ wrapper: every parameter of ``pypatchworkpp.Parameters``
    with the package's own defaults (units: metres, degrees where named so).

    Attributes
    ----------
    sensor_height : float or "auto"
        ``"auto"`` (default): detected per frame (:mod:`pcground.autodetect`; the cloud is
        levelled and its optical centre moved to the origin first, and ``params["detected"]``
        says what was used). A number: the sensor height above the ground, metres, with the
        cloud as it is (1.723, KITTI, is the package's own default: :data:`PUBLISHED`).
    sequence : bool
        Keep one instance across ``segment`` calls (adaptive thresholds of a sequence);
        default False: a fresh instance per frame, as for unrelated frames.
    num_iter, num_lpr, num_min_pts : int
        Plane-fit iterations, lowest points for the seeds, minimum points of a patch.
    th_seeds, th_dist : float
        Seed and plane-distance thresholds, metres.
    th_seeds_v, th_dist_v : float
        The same for vertical structures (RVPF), metres.
    max_range, min_range : float
        Range of the concentric zone model, metres.
    uprightness_thr : float
        Smallest normal z component of a ground patch.
    adaptive_seed_selection_margin : float
        Seed-selection margin, in units of the sensor height.
    RNR_ver_angle_thr, RNR_intensity_thr : float
        Reflected-noise removal: vertical angle (degrees) and intensity thresholds.
    max_flatness_storage, max_elevation_storage : int
        Adaptive-threshold history lengths.
    elevation_thr, flatness_thr : list of float
        Initial adaptive thresholds per ring of interest.
    num_zones, num_rings_of_interest : int
    num_sectors_each_zone, num_rings_each_zone : list of int
        The concentric zone model.
    enable_RNR, enable_RVPF, enable_TGR : bool
        Reflected-noise removal, region-wise vertical plane fitting, temporal ground revert.
    """

    _tuples = ("elevation_thr", "flatness_thr", "num_sectors_each_zone", "num_rings_each_zone")

    sensor_height: float | str = "auto"
    sequence: bool = False
    num_iter: int = 3
    num_lpr: int = 20
    num_min_pts: int = 10
    th_seeds: float = 0.125
    th_dist: float = 0.125
    th_seeds_v: float = 0.25
    th_dist_v: float = 0.1
    max_range: float = 80.0
    min_range: float = 2.7
    uprightness_thr: float = 0.707
    adaptive_seed_selection_margin: float = -1.2
    RNR_ver_angle_thr: float = -15.0  # noqa: N815 - the binding's name
    RNR_intensity_thr: float = 0.2  # noqa: N815
    max_flatness_storage: int = 1000
    max_elevation_storage: int = 1000
    elevation_thr: tuple = (0.0, 0.0, 0.0, 0.0)
    flatness_thr: tuple = (0.0, 0.0, 0.0, 0.0)
    num_zones: int = 4
    num_rings_of_interest: int = 4
    num_sectors_each_zone: tuple = (16, 32, 54, 32)
    num_rings_each_zone: tuple = (2, 4, 4, 4)
    enable_RNR: bool = True  # noqa: N815
    enable_RVPF: bool = True  # noqa: N815
    enable_TGR: bool = True  # noqa: N815

    def __post_init__(self) -> None:
        self._normalise()
        if not self._auto_height():
            self._check_positive("sensor_height")
        self._check_positive("max_range", "th_dist", "num_iter", "num_lpr",
                             "num_zones")
        self._check("min_range", 0 <= self.min_range < self.max_range, "must be in [0, max_range)")
        self._check("num_sectors_each_zone", len(self.num_sectors_each_zone) == self.num_zones,
                    "needs one entry per zone")
        self._check("num_rings_each_zone", len(self.num_rings_each_zone) == self.num_zones,
                    "needs one entry per zone")


@dataclass(frozen=True)
class PatchworkOriginalConfig(_PeerConfig):
    """Configuration of the Patchwork (original) wrapper: every parameter of
    ``pypatchworkpp.PatchworkParams`` with the package's own defaults (metres).

    Attributes
    ----------
    sensor_height : float or "auto"
        ``"auto"`` (default): detected per frame (:mod:`pcground.autodetect`; the cloud is
        levelled and its optical centre moved to the origin first, and ``params["detected"]``
        says what was used). A number: the sensor height above the ground, metres, with the
        cloud as it is (1.723, KITTI, is the package's own default: :data:`PUBLISHED`).
    sequence : bool
        Keep one instance across ``segment`` calls (see :class:`PatchworkppConfig`).
    ATAT_ON, max_h_for_ATAT, num_sectors_for_ATAT, noise_bound : see Patchwork's paper
        All-terrain automatic thresholding.
    using_global_thr, global_elevation_thr : bool, float
    num_iter, num_lpr, num_min_pts, th_seeds, th_dist, max_range, min_range,
    uprightness_thr, adaptive_seed_selection_margin
        As in :class:`PatchworkppConfig`.
    elevation_thr, flatness_thr, min_ranges : list of float
    num_zones : int
    num_sectors_each_zone, num_rings_each_zone : list of int
    """

    _tuples = ("elevation_thr", "flatness_thr", "min_ranges", "num_sectors_each_zone",
               "num_rings_each_zone")

    sensor_height: float | str = "auto"
    sequence: bool = False
    ATAT_ON: bool = True  # noqa: N815 - the binding's name
    max_h_for_ATAT: float = 0.3  # noqa: N815
    num_sectors_for_ATAT: int = 20  # noqa: N815
    noise_bound: float = 0.2
    using_global_thr: bool = True
    global_elevation_thr: float = 0.0
    num_iter: int = 3
    num_lpr: int = 20
    num_min_pts: int = 10
    th_seeds: float = 0.5
    th_dist: float = 0.125
    max_range: float = 80.0
    min_range: float = 2.7
    uprightness_thr: float = 0.5
    adaptive_seed_selection_margin: float = -1.1
    elevation_thr: tuple = (0.523, 0.746, 0.879, 1.125)
    flatness_thr: tuple = (0.0005, 0.000725, 0.001, 0.001)
    min_ranges: tuple = (2.7, 12.3625, 22.025, 41.35)
    num_zones: int = 4
    num_sectors_each_zone: tuple = (16, 32, 54, 32)
    num_rings_each_zone: tuple = (2, 4, 4, 4)

    def __post_init__(self) -> None:
        self._normalise()
        if not self._auto_height():
            self._check_positive("sensor_height")
        self._check_positive("max_range", "th_dist", "num_iter", "num_lpr",
                             "num_zones")
        self._check("min_range", 0 <= self.min_range < self.max_range, "must be in [0, max_range)")
        for name in ("num_sectors_each_zone", "num_rings_each_zone", "min_ranges"):
            self._check(name, len(getattr(self, name)) == self.num_zones,
                        "needs one entry per zone")


#: Deprecated name of :class:`PatchworkppConfig`.
PatchworkConfig = PatchworkppConfig


class _PatchworkBase(GroundSegmenter):
    Config: type = PatchworkppConfig
    uses_intensity = True  # Patchwork++'s reflected-noise removal reads intensity
    _cls = ""
    _params = ""

    def __init__(self, config=None, **params) -> None:
        super().__init__(config, **params)
        self._instance = None  # the instance a sequence carries from frame to frame
        # one frame at a time through the sequence's instance (its state is the frames')
        self._sequence_lock = threading.Lock()
        # sensor_height="auto": GroundSegmenter.segment resolves the setup on the whole cloud
        self.detects_sensor = self.config._auto_height()

    @property
    def cacheable(self) -> bool:
        return not self.config.sequence

    def _new(self, height: float | None = None):
        import pypatchworkpp

        p = getattr(pypatchworkpp, self._params)()
        p.verbose = False
        for f in dataclasses.fields(self.config):
            if f.name != "sequence":
                v = getattr(self.config, f.name)
                if f.name == "sensor_height" and height is not None:
                    v = float(height)
                setattr(p, f.name, list(v) if isinstance(v, tuple) else v)
        with _quiet_stdout():
            return getattr(pypatchworkpp, self._cls)(p)

    def _segment(self, cloud: Cloud, timings):
        t0 = time.perf_counter()
        setup = _detected_setup(self, cloud)
        pts = np.zeros((len(cloud), 4), dtype=np.float32)
        # levelled, the cloud's own heading kept (the zone model's sectors stay where the
        # published configuration puts them)
        pts[:, :3] = cloud.xyz if setup is None else setup.levelled_xyz(cloud.xyz, turn=False)
        if cloud.intensity is not None:
            pts[:, 3] = cloud.intensity
        height = setup.height if setup is not None else None
        if self.config.sequence:
            with self._sequence_lock:
                if self._instance is None or setup is not None:
                    self._instance = self._new(height)
                idx = _ground_indices(self._instance, pts)
        else:  # an instance of this call's own: threads sharing the segmenter never meet
            idx = _ground_indices(self._new(height), pts)
        mask = np.zeros(len(cloud), dtype=bool)
        idx = idx[(idx >= 0) & (idx < len(cloud))]
        mask[idx] = True
        timings["peer"] = (time.perf_counter() - t0) * 1e3
        return _outputs(mask, setup)


def _ground_indices(instance, pts: np.ndarray) -> np.ndarray:
    """The ground point indices a Patchwork(++) instance finds in ``pts`` (int64)."""
    instance.estimateGround(pts)
    return np.asarray(instance.getGroundIndices(), dtype=np.int64).ravel()


class PatchworkppSegmenter(_PatchworkBase):
    """Patchwork++ (``pypatchworkpp.patchworkpp``); see :class:`PatchworkppConfig`."""

    name = "patchworkpp"
    Config = PatchworkppConfig
    _cls = "patchworkpp"
    _params = "Parameters"


class PatchworkSegmenter(_PatchworkBase):
    """Patchwork (``pypatchworkpp.patchwork``); see :class:`PatchworkOriginalConfig`."""

    name = "patchwork"
    Config = PatchworkOriginalConfig
    _cls = "patchwork"
    _params = "PatchworkParams"


@dataclass(frozen=True)
class LinefitConfig(MethodConfig):
    """Configuration of :class:`LinefitSegmenter`: every key of linefit's TOML file.

    With every other field None (the default) linefit runs its built-in configuration (the
    package's KITTI defaults, compiled in). Any other field set -- or ``config_path`` -- makes
    linefit read a TOML file; keys a file leaves out take linefit's *file* defaults, which
    differ from the built-in ones (e.g. a sensor height of 0.4 m). Fields given here override
    the same keys of ``config_path``.

    Attributes
    ----------
    config_path : str or None
        linefit's TOML configuration file.
    sensor_height : "auto", float or None
        ``"auto"`` (default): the mounting is detected per frame (:mod:`pcground.autodetect`)
        and the cloud levelled and shifted so that its ground lies as far below the sensor as
        the configuration in force expects (:data:`LINEFIT_BUILTIN_HEIGHT` for the built-in
        one, the file's ``[important] height`` for a TOML file that sets it);
        ``params["detected"]`` says what was found. A number: the sensor height, metres (TOML
        ``[important] height``), with the cloud as it is. None: the configuration's own
        height, the cloud as it is (the package's published behaviour: :data:`PUBLISHED`).
    r_min, r_max : float or None
        Range of the segmentation, metres (``[segments]``).
    n_bins, n_segments : int or None
        Radial bins and angular segments (``[segments]``).
    min_slope, max_slope : float or None
        Slope range of a ground line (``[ground]``).
    max_fit_error : float or None
        Largest error of a point in a line fit, metres (``[ground]``).
    long_threshold, max_long_height, max_start_height : float or None
        Metres (``[ground]``).
    max_dist_to_line : float or None
        Largest vertical distance of a ground point to its line, metres (``[ground]``).
    line_search_angle : float or None
        Angular search range for a line, radians (``[ground]``).
    n_threads : int or None
        Threads (``[general]``); 1 makes linefit deterministic.
    """

    config_path: str | None = None
    sensor_height: float | str | None = "auto"
    r_min: float | None = None
    r_max: float | None = None
    n_bins: int | None = None
    n_segments: int | None = None
    min_slope: float | None = None
    max_slope: float | None = None
    max_fit_error: float | None = None
    long_threshold: float | None = None
    max_long_height: float | None = None
    max_start_height: float | None = None
    max_dist_to_line: float | None = None
    line_search_angle: float | None = None
    n_threads: int | None = None

    #: field -> (TOML section, key)
    TOML_KEYS = {
        "sensor_height": ("important", "height"), "r_min": ("segments", "r_min"),
        "r_max": ("segments", "r_max"), "n_bins": ("segments", "n_bins"),
        "n_segments": ("segments", "n_segments"), "min_slope": ("ground", "min_slope"),
        "max_slope": ("ground", "max_slope"), "max_fit_error": ("ground", "max_fit_error"),
        "long_threshold": ("ground", "long_threshold"),
        "max_long_height": ("ground", "max_long_height"),
        "max_start_height": ("ground", "max_start_height"),
        "max_dist_to_line": ("ground", "max_dist_to_line"),
        "line_search_angle": ("ground", "line_search_angle"),
        "n_threads": ("general", "n_threads"),
    }

    def __post_init__(self) -> None:
        if self.config_path is not None and not os.path.isfile(self.config_path):
            raise ValueError(f"LinefitConfig.config_path: no such file {self.config_path!r}")
        if isinstance(self.sensor_height, str) and self.sensor_height.lower() != "auto":
            raise ValueError(f"LinefitConfig.sensor_height = {self.sensor_height!r}: must be "
                             "a height in metres, 'auto' or None")
        for name in self.TOML_KEYS:
            v = getattr(self, name)
            if v is None or (name == "sensor_height" and self.auto_height):
                continue
            if name in ("n_bins", "n_segments", "n_threads"):
                self._check(name, isinstance(v, int) and not isinstance(v, bool) and
                            1 <= v <= 100_000, "must be an integer in [1, 100000]")
            else:
                self._check_finite(name)

    @property
    def auto_height(self) -> bool:
        """Whether the mounting is detected per frame (``sensor_height="auto"``)."""
        return isinstance(self.sensor_height, str)

    def toml(self) -> str | None:
        """The TOML text linefit reads, or None for its built-in configuration. With
        ``sensor_height="auto"`` a file that sets no height gets
        :data:`LINEFIT_BUILTIN_HEIGHT` (the cloud is shifted to it)."""
        sections = self.sections()
        if sections is None:
            return None
        lines = []
        for sec, vals in sections.items():
            lines.append(f"[{sec}]")
            for key, v in vals.items():
                lines.append(f"{key} = {str(v).lower() if isinstance(v, bool) else repr(v)}")
        return "\n".join(lines) + "\n"

    def sections(self) -> dict[str, dict[str, object]] | None:
        """The TOML file linefit reads, as ``{section: {key: value}}`` (``config_path``'s
        keys, then this config's), or None for its built-in configuration."""
        given = {k: getattr(self, k) for k in self.TOML_KEYS
                 if getattr(self, k) is not None and not (k == "sensor_height"
                                                         and self.auto_height)}
        if not given and self.config_path is None:
            return None
        sections: dict[str, dict[str, object]] = {}
        if self.config_path is not None:
            try:
                import tomllib
            except ImportError:  # pragma: no cover - Python 3.10
                import tomli as tomllib

            with open(self.config_path, "rb") as f:
                try:
                    for sec, vals in tomllib.load(f).items():
                        if isinstance(vals, dict):
                            sections.setdefault(sec, {}).update(vals)
                except tomllib.TOMLDecodeError as err:
                    raise ValueError(f"{self.config_path}: not valid TOML: {err}") from None
        for k, v in given.items():
            sec, key = self.TOML_KEYS[k]
            sections.setdefault(sec, {})[key] = v
        if self.auto_height:
            sections.setdefault("important", {}).setdefault("height", LINEFIT_BUILTIN_HEIGHT)
        sections.setdefault("general", {})["verbose"] = False
        return sections


class LinefitSegmenter(GroundSegmenter):
    """LineFit (``linefit.ground_seg``).

    Not bit-for-bit deterministic: linefit 1.1 labels points from several threads into one
    shared ``std::vector<bool>`` (bit-packed, so neighbouring labels share a word), and a few
    labels (about 1e-4 of the points, measured on a simulated HDL-64E scan) differ from run
    to run. ``n_threads=1`` makes it deterministic (and then linefit reads a TOML file: see
    :class:`LinefitConfig` for what that changes).
    """

    name = "linefit"
    Config = LinefitConfig

    def __init__(self, config=None, **params) -> None:
        super().__init__(config, **params)
        import tempfile

        from linefit import ground_seg

        text = self.config.toml()
        #: the height below the sensor at which linefit's configuration expects the ground
        self.reference_height = LINEFIT_BUILTIN_HEIGHT
        if text is not None:
            h = self.config.sections().get("important", {}).get("height")
            self.reference_height = float(h) if isinstance(h, (int, float)) else None
        # sensor_height="auto": GroundSegmenter.segment resolves the setup on the whole cloud
        self.detects_sensor = self.config.auto_height
        if self.detects_sensor and not (self.reference_height and self.reference_height > 0):
            raise ValueError(f"LinefitConfig: the TOML height {self.reference_height!r} is not a "
                             "positive number: sensor_height='auto' needs one to shift to")
        self._lock = threading.Lock()
        with _quiet_stdout():
            if text is None:
                self._fn = ground_seg()
            else:
                with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
                    f.write(text)
                try:
                    self._fn = ground_seg(f.name)
                finally:
                    os.unlink(f.name)

    @property
    def deterministic(self) -> bool:  # type: ignore[override]
        return self.config.n_threads == 1

    def _segment(self, cloud: Cloud, timings):
        t0 = time.perf_counter()
        setup = _detected_setup(self, cloud)
        xyz = cloud.xyz if setup is None else setup.levelled_xyz(
            cloud.xyz, turn=False, ground_below=self.reference_height)
        with self._lock:  # linefit's segmenter keeps each call's bins in its members
            lab = np.asarray(self._fn.run(np.ascontiguousarray(xyz, dtype=np.float32))).ravel()
        if lab.shape[0] != len(cloud):
            raise RuntimeError(f"linefit returned {lab.shape[0]} labels for {len(cloud)} points")
        mask = lab.astype(bool)
        timings["peer"] = (time.perf_counter() - t0) * 1e3
        return _outputs(mask, setup)


@dataclass(frozen=True)
class RansacConfig(MethodConfig):
    """Configuration of :class:`RansacSegmenter` (seeded RANSAC of one ground plane).

    Attributes
    ----------
    distance : float
        Inlier distance to the plane, metres (default 0.2).
    iterations : int
        RANSAC iterations (default 200).
    seed : int
        Random seed of the hypotheses (the same seed gives the same plane, always).
    max_height : float
        Only points lower than this (z, metres, sensor frame) take part in the fit
        (default -1.0: 0.73 m above the ground of a sensor mounted at 1.73 m, as in KITTI).
        With ``frame="auto"`` the levelled cloud is shifted so that its detected ground lies
        :data:`RANSAC_REFERENCE_HEIGHT` below the sensor, so ``max_height`` keeps that meaning
        on any mounting.
    softness : float
        Logistic scale of the score, metres (default 0.05).
    frame : {"auto", "cloud"}
        ``"auto"`` (default): the detected sensor frame
        (:func:`pcground.autodetect.detect_setup`: optical centre at the origin, levelled), so
        a cloud whose ground is at z = 0 or a tilted sensor works; the detected values go to
        ``params["detected"]``. ``"cloud"`` (the reference behaviour, :data:`PUBLISHED`): the
        cloud's own frame, which ``max_height`` assumes to be the sensor's.
    """

    distance: float = 0.2
    iterations: int = 200
    seed: int = 0
    max_height: float = -1.0
    softness: float = 0.05
    frame: str = "auto"

    def __post_init__(self) -> None:
        self._check_positive("distance", "softness")
        self._check_finite("max_height")
        self._check("frame", self.frame in ("cloud", "auto"), "must be 'cloud' or 'auto'")
        self._check("iterations", isinstance(self.iterations, int) and self.iterations > 0,
                    "must be a positive integer")
        self._check("seed", isinstance(self.seed, int), "must be an integer")


def _ransac_plane(pts: np.ndarray, distance: float, iterations: int, seed: int,
                  max_score_points: int = 20000) -> np.ndarray | None:
    """Best of ``iterations`` seeded 3-point plane hypotheses (most inliers; the first on a
    tie), as (a, b, c, d) with unit normal, c >= 0; None when every hypothesis is degenerate.

    Sequential and without BLAS reductions, so the result depends on the seed only. Inliers
    are counted on at most ``max_score_points`` evenly spaced points."""
    rng = np.random.default_rng(seed)
    m = pts.shape[0]
    trip = rng.integers(0, m, size=(iterations, 3))
    a, b, c = pts[trip[:, 0]], pts[trip[:, 1]], pts[trip[:, 2]]
    nrm = np.cross(b - a, c - a)
    length = np.sqrt((nrm * nrm).sum(axis=1))
    ok = length > 1e-9
    if not ok.any():
        return None
    nrm = np.where(ok[:, None], nrm / np.maximum(length, 1e-12)[:, None], 0.0)
    off = -(nrm * a).sum(axis=1)
    q = np.ascontiguousarray(pts[:: max(1, m // max_score_points)].T, dtype=np.float32)
    counts = np.full(iterations, -1, dtype=np.int64)
    buf = np.empty(q.shape[1], dtype=np.float32)
    tmp = np.empty_like(buf)
    dist = np.float32(distance)
    for k in np.flatnonzero(ok):  # elementwise, in place (no BLAS reduction): reproducible
        np.multiply(q[0], np.float32(nrm[k, 0]), out=buf)
        buf += np.multiply(q[1], np.float32(nrm[k, 1]), out=tmp)
        buf += np.multiply(q[2], np.float32(nrm[k, 2]), out=tmp)
        buf += np.float32(off[k])
        np.abs(buf, out=buf)
        counts[k] = np.count_nonzero(buf <= dist)
    best = int(np.argmax(counts))  # the first of the best on a tie
    plane = np.array([*nrm[best], off[best]])
    return plane if plane[2] >= 0 else -plane


def _refine_plane(pts: np.ndarray, plane: np.ndarray, distance: float,
                  iterations: int = 10) -> np.ndarray:
    """Least-squares refinement of a RANSAC plane on its inliers, to a fixed point (the
    inlier set stops changing)."""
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
        d = q - c
        # the 3 x 3 scatter by pairwise sums (no threaded BLAS): the normal is its smallest
        # eigenvector
        cov = np.empty((3, 3))
        for i in range(3):
            for j in range(i, 3):
                cov[i, j] = cov[j, i] = np.sum(d[:, i] * d[:, j])
        _, vec = np.linalg.eigh(cov)
        n = vec[:, 0] if vec[2, 0] >= 0 else -vec[:, 0]
        off = -float(n @ c)
    return np.array([*n, off])


class RansacSegmenter(GroundSegmenter):
    """One ground plane by seeded RANSAC, refined by least squares on its inliers; see
    :class:`RansacConfig`."""

    name = "ransac"
    Config = RansacConfig

    def __init__(self, config=None, **params) -> None:
        super().__init__(config, **params)
        # frame="auto": GroundSegmenter.segment resolves the setup on the whole cloud
        self.detects_sensor = self.config.frame == "auto"

    def _segment(self, cloud: Cloud, timings):
        cfg: RansacConfig = self.config
        t0 = time.perf_counter()
        setup = _detected_setup(self, cloud)
        if setup is None:
            xyz = cloud.xyz.astype(np.float64)
        else:
            xyz = setup.levelled_xyz(cloud.xyz, turn=False).astype(np.float64)
            xyz[:, 2] += setup.height - RANSAC_REFERENCE_HEIGHT
        low = np.flatnonzero(xyz[:, 2] < cfg.max_height)
        if low.size < 3:
            low = np.arange(len(xyz))
        plane = None
        if low.size >= 3:
            plane = _ransac_plane(xyz[low], float(cfg.distance), int(cfg.iterations),
                                  int(cfg.seed))
        if plane is None:
            d = np.full(len(xyz), np.inf)
        else:
            plane = _refine_plane(xyz[low], plane, cfg.distance)
            d = np.abs(xyz @ plane[:3] + plane[3])
        margin = cfg.distance - d
        score = 1.0 / (1.0 + np.exp(-np.clip(margin / cfg.softness, -60, 60)))
        timings["peer"] = (time.perf_counter() - t0) * 1e3
        return _outputs(margin >= 0, setup, score.astype(np.float32))
