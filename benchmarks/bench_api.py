"""``segment_ground`` in a loop versus a kept segmenter (the segmenter cache).

Run: ``python benchmarks/bench_api.py [--repeat 5] [--frames 6]``.

For each method: the median ms per frame of ``pcground.segment_ground(frame, method, **p)``
called in a loop, of ``seg.segment(frame)`` with one kept segmenter, and of the uncached path
(``make_segmenter(...).segment(frame)`` per call, what ``segment_ground`` did before it kept
its segmenters), with Patchwork++ measured in the same run as the reference. Target: the loop
costs at most 1.1x the kept segmenter. Real KITTI frames from the shared data folder when
present, else simulated HDL-64E scans.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import DATA, cpu_caps, machine

import pcground


def frames(n: int) -> list[np.ndarray]:
    from pcground import io

    files = sorted((DATA / "semantickitti").glob("*.bin"))[:n]
    if files:
        return [io.read_kitti_bin(f) for f in files]
    from pcground import sim

    return [sim.scan(sim.scenes.urban(seed=s), seed=s)[0].to_numpy(("intensity",))
            for s in range(n)]


def per_frame_ms(fn, clouds, repeat: int) -> float:
    fn(clouds[0])  # warm-up: compilation
    ts = []
    for _ in range(repeat):
        for c in clouds:
            t = time.perf_counter()
            fn(c)
            ts.append((time.perf_counter() - t) * 1e3)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--frames", type=int, default=6)
    args = ap.parse_args()
    clouds = frames(args.frames)
    print(f"machine: {machine()}; CPU: {cpu_caps()}")
    print(f"{len(clouds)} frames, {int(np.mean([len(c) for c in clouds]))} points on average; "
          f"median ms per frame over {args.repeat} passes")
    try:
        import pypatchworkpp  # noqa: F401

        from pcground.peers import PUBLISHED

        pw = per_frame_ms(lambda c: pcground.make_segmenter(
            "patchworkpp", **PUBLISHED["patchworkpp"]).segment(c), clouds, args.repeat)
        print(f"Patchwork++ (reference, same run): {pw:.2f} ms")
    except ImportError:
        pw = float("nan")
        print("Patchwork++ not installed: no reference ratio")
    cases = [("cnn", {"model": "L03+deconv-inc", "threads": 1}),
             ("cnn", {"model": "L05+deconv"}), ("height", {}), ("polar_grid", {})]
    print("| method | params | segment_ground loop | kept segmenter | loop / kept | "
          "uncached / kept | kept / Patchwork++ |")
    print("|---|---|---:|---:|---:|---:|---:|")
    worst = 0.0
    for method, params in cases:
        pcground.clear_segmenter_cache()
        seg = pcground.make_segmenter(method, **params)
        kept = per_frame_ms(seg.segment, clouds, args.repeat)
        loop = per_frame_ms(lambda c, m=method, p=params: pcground.segment_ground(c, m, **p),
                            clouds, args.repeat)
        fresh = per_frame_ms(lambda c, m=method, p=params:
                             pcground.make_segmenter(m, **p).segment(c), clouds,
                             max(1, args.repeat // 2))
        worst = max(worst, loop / kept)
        desc = ", ".join(f"{k}={v}" for k, v in params.items()) or "-"
        print(f"| {method} | {desc} | {loop:.2f} | {kept:.2f} | {loop / kept:.3f} | "
              f"{fresh / kept:.2f} | {kept / pw:.2f} |")
    print(f"worst loop / kept ratio {worst:.3f} (target <= 1.1): "
          f"{'met' if worst <= 1.1 else 'NOT met'}")


if __name__ == "__main__":
    main()
