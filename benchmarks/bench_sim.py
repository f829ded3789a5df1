"""Simulator speed (target <= 1 s per HDL-64E frame) and statistics beside real KITTI frames.

Run: ``python benchmarks/bench_sim.py``. Prints the median scan time per preset and a table of
points per frame, points per ring, elevation range and range percentiles for the simulated
scans next to the real HDL-64E frames of the shared data folder.
"""

from __future__ import annotations

import time

import numpy as np
from _common import DATA, machine

from pcground import io, sim
from pcground.rings import elevation_deg, estimate_rings


def stats(clouds):
    n = [len(c) for c in clouds]
    per_ring = [np.median(np.bincount(estimate_rings(c))) for c in clouds]
    el = np.concatenate([elevation_deg(c.xyz) for c in clouds])
    d = np.concatenate([np.hypot(c.xyz[:, 0], c.xyz[:, 1]) for c in clouds])
    return (np.median(n), np.median(per_ring), *np.percentile(el, [1, 99]),
            *np.percentile(d, [10, 50, 90]))


def main() -> None:
    sim.scan(sim.scenes.flat(), seed=0)  # compile
    print(f"machine: {machine()}")
    print("| preset | scene build s | scan s (median of 5 seeds) | points |")
    print("|---|---:|---:|---:|")
    simulated = []
    for preset in ("urban", "suburban", "hilly", "offroad"):
        tb, ts, ns = [], [], []
        for seed in range(5):
            t = time.perf_counter()
            scene = sim.make_scene(preset, seed=seed)
            tb.append(time.perf_counter() - t)
            t = time.perf_counter()
            cloud, _ = sim.scan(scene, seed=seed)
            ts.append(time.perf_counter() - t)
            ns.append(len(cloud))
            if preset in ("urban", "suburban"):
                simulated.append(cloud)
        print(f"| {preset} | {np.median(tb):.2f} | {np.median(ts):.2f} | {int(np.median(ns))} |")
    real = [io.read_cloud(p) for p in sorted((DATA / "semantickitti").glob("*.bin"))]
    print()
    print("| statistic | simulated urban+suburban (10 scans) | real KITTI (6 frames) |")
    print("|---|---:|---:|")
    names = ("points per frame", "points per ring (median)", "elevation 1st pct [deg]",
             "elevation 99th pct [deg]", "range 10th pct [m]", "range median [m]",
             "range 90th pct [m]")
    s, r = stats(simulated), stats(real) if real else [float("nan")] * 7
    for name, a, b in zip(names, s, r):
        print(f"| {name} | {a:.1f} | {b:.1f} |")


if __name__ == "__main__":
    main()
