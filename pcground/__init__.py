"""pcground: fast ground segmentation of rotating multi-beam LiDAR scans.

>>> import numpy as np, pcground
>>> pts = np.array([[10.0, 0.0, -1.73], [10.0, 0.0, 0.5]], dtype=np.float32)
>>> pcground.segment_ground(pts, method="height").mask.tolist()
[True, False]

``import pcground`` loads numpy only; torch, open3d, scikit-learn and numba are imported by
the functions that need them.
"""

from ._version import __version__
from .cloud import Cloud, as_cloud
from .methods import (
    GroundResult,
    GroundSegmenter,
    clear_segmenter_cache,
    default_method,
    get_method,
    list_methods,
    make_segmenter,
    register_method,
    segment_ground,
)
from .sensors import SensorProfile, custom_sensor, get_sensor, list_sensors

__all__ = [
    "__version__", "Cloud", "as_cloud", "GroundResult", "GroundSegmenter", "segment_ground",
    "make_segmenter", "list_methods", "get_method", "register_method", "default_method",
    "SensorProfile", "get_sensor", "custom_sensor", "list_sensors", "clear_segmenter_cache",
]
