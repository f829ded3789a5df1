"""Encoding + back-projection speed and memory against Patchwork++, on real KITTI frames.

Run: ``python benchmarks/bench_encoding.py [--repeat 20]`` (``make bench`` installs the peer).
Prints per frame and in median: ms of encode + backproject at C = 360 and 2048 (rings given by
scan-order recovery beforehand, and with ring recovery included), the Patchwork++ ms on the
same frame in the same run, their ratios, and the peak extra memory of one encode.
"""

from __future__ import annotations

import argparse
import tracemalloc

import numpy as np
from _common import kitti_frames, machine, median_ms, patchworkpp_ms

from pcground import as_cloud, io
from pcground.encoding import backproject, encode
from pcground.rings import estimate_rings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--frames", type=int, default=0, help="limit the number of frames (0: all)")
    args = ap.parse_args()
    frames = kitti_frames()
    if args.frames:
        frames = frames[: args.frames]
    rows = []
    for f in frames:
        pts = io.read_kitti_bin(f)
        cloud = as_cloud(pts)
        rings = estimate_rings(cloud)
        with_rings = as_cloud(pts, ring=rings)
        pw = patchworkpp_ms(pts, args.repeat)
        row = {"frame": f.name, "n": len(pts), "pw": pw}
        for c in (360, 2048):
            row[f"enc{c}"] = median_ms(lambda c=c, w=with_rings: _full(w, c), args.repeat)
            row[f"full{c}"] = median_ms(
                lambda c=c, w=cloud: _full(w, c), args.repeat)
        tracemalloc.start()
        img = encode(with_rings, 360)
        backproject(img.data[0], img)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out_bytes = img.data.nbytes + img.valid.nbytes + img.counts.nbytes + img.index.nbytes
        row["peak_mb"] = peak / 2**20
        row["extra_mb"] = (peak - out_bytes - 4 * len(pts)) / 2**20  # beyond image, map, values
        rows.append(row)
        print(f"{f.name:>16} {len(pts):>7} pts | PW++ {pw:6.2f} ms | enc+bp 360 "
              f"{row['enc360']:5.2f} ms ({row['enc360'] / pw:.3f}x) | 2048 {row['enc2048']:5.2f}"
              f" ms ({row['enc2048'] / pw:.3f}x) | +rings 360 {row['full360']:5.2f} ms | "
              f"peak {row['peak_mb']:.1f} MB (extra {row['extra_mb']:.1f} MB)")
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0] if k not in ("frame",)}
    print()
    print(f"machine: {machine()}; {len(rows)} frames, median of {args.repeat} runs each")
    print("| measure (median over frames) | ms/frame | ratio to Patchwork++ |")
    print("|---|---:|---:|")
    print(f"| Patchwork++ (pypatchworkpp) | {med['pw']:.2f} | 1.000 |")
    for c in (360, 2048):
        print(f"| encode + backproject, C = {c}, rings known | {med[f'enc{c}']:.2f} | "
              f"{med[f'enc{c}'] / med['pw']:.3f} |")
        print(f"| ring recovery + encode + backproject, C = {c} | {med[f'full{c}']:.2f} | "
              f"{med[f'full{c}'] / med['pw']:.3f} |")
    print(f"| peak traced memory of one encode + backproject (C = 360) | "
          f"{med['peak_mb']:.2f} MB | extra beyond outputs {med['extra_mb']:.2f} MB |")


def _full(cloud, c):
    """One encode and the back-projection of one channel through its index map."""
    img = encode(cloud, c)
    return backproject(img.data[0], img)


if __name__ == "__main__":
    main()
