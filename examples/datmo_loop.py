"""A DATMO-style loop: stream frames, remove the ground, cluster the rest into objects.

    python examples/datmo_loop.py [SOURCE] [--method polar_grid] [--count 5]

SOURCE is anything :class:`pcground.datasets.Dataset` opens: a frame file, a folder of frames
and recordings, a SemanticKITTI sequence, a ROS bag, a Velodyne or Ouster pcap. Per frame it
prints the number of objects (DBSCAN clusters of non-ground points within 40 m) and the
milliseconds of each stage. Without SOURCE it streams simulated urban frames.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import pcground
from pcground import sim
from pcground.datasets import Dataset


def frames_from(path, n):
    if path:  # one pass over a recording, a frame read when the loop wants it
        for _, ref, cloud in Dataset(path)[:n].stream():
            if isinstance(cloud, Exception):
                print(f"{ref.name}: skipped ({cloud})")
                continue
            yield ref.name, cloud
    else:
        scene = sim.scenes.urban(seed=21)
        for k in range(n):
            cloud, _ = sim.scan(scene, seed=k)
            yield f"sim-{k}", cloud


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("frames", nargs="?", help="a frame, a folder, a sequence, a bag or a pcap "
                    "(default: simulated frames)")
    ap.add_argument("--method", default=None, help="ground method (default: best available)")
    ap.add_argument("--count", dest="n", type=int, default=5, help="frames to stream")
    ap.add_argument("--eps", type=float, default=0.6, help="DBSCAN radius, metres")
    ap.add_argument("--min-points", type=int, default=10)
    args = ap.parse_args(argv)
    from sklearn.cluster import DBSCAN

    seg = pcground.make_segmenter(args.method)  # kept across frames
    print(f"ground method: {seg.name}")
    for name, cloud in frames_from(args.frames, args.n):
        t0 = time.perf_counter()
        res = seg.segment(cloud)
        t1 = time.perf_counter()
        obstacles = res.select(cloud, invert=True)
        xyz = obstacles.xyz[obstacles.valid]
        near = xyz[np.hypot(xyz[:, 0], xyz[:, 1]) < 40.0]
        t2 = time.perf_counter()
        labels = DBSCAN(eps=args.eps, min_samples=args.min_points).fit_predict(near[:, :2])
        n_obj = int(labels.max()) + 1 if labels.size else 0
        t3 = time.perf_counter()
        print(f"{name}: {len(cloud)} points, {res.n_ground} ground, {n_obj} objects | ground "
              f"{(t1 - t0) * 1e3:.1f} ms, select {(t2 - t1) * 1e3:.1f} ms, "
              f"cluster {(t3 - t2) * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
