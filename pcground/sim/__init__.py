"""A simulated rotating multi-beam LiDAR with exact per-point ground truth.

>>> from pcground import sim
>>> cloud, ground = sim.scan(sim.scenes.urban(seed=0), sensor="HDL-64E", seed=0)

The embedded default for the demo, most tests and extra training data: the project cannot
ship real frames, so it ray-casts sensor profiles into procedural scenes instead.
"""

from . import scenes
from .scanner import Mount, scan, to_semantickitti, write_dataset
from .scenes import CLASSES, GROUND_CLASSES, Scene, make_scene

__all__ = ["scan", "scenes", "Scene", "Mount", "CLASSES", "GROUND_CLASSES", "make_scene",
           "to_semantickitti", "write_dataset"]
