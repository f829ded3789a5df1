"""Encoding + back-projection speed and memory against Patchwork++, on real KITTI frames.

Run: ``python benchmarks/bench_encoding.py [--repeat 20]`` (``make bench`` installs the peer).
Prints per frame and in median: ms of encode + backproject at C = 360 and 2048 (rings given by
scan-order recovery beforehand, and with ring recovery included), the Patchwork++ ms on the
same frame in the same run, their ratios, and the peak memory of one encode + back-projection
at C = 360: the growth of the resident set during the call, measured in a child process whose
allocator returns every large block at once (``tracemalloc`` does not see the numba kernels'
allocations, which hold the outputs and most temporaries).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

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
        row["peak_mb"], row["extra_mb"] = peak_memory_mb(f)
        rows.append(row)
        print(f"{f.name:>16} {len(pts):>7} pts | PW++ {pw:6.2f} ms | enc+bp 360 "
              f"{row['enc360']:5.2f} ms ({row['enc360'] / pw:.3f}x) | 2048 {row['enc2048']:5.2f}"
              f" ms ({row['enc2048'] / pw:.3f}x) | +rings 360 {row['full360']:5.2f} ms | "
              f"peak {row['peak_mb']:.1f} MiB (not staying {row['extra_mb']:.1f} MiB)")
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
    print(f"| peak resident growth of one encode + backproject (C = 360, rings known) | "
          f"{med['peak_mb']:.2f} MiB | beyond what stays after it {med['extra_mb']:.2f} MiB |")


_CHILD = """
import json, sys
import numpy as np
from pcground import as_cloud, io
from pcground.encoding import backproject, encode
from pcground.rings import estimate_rings

def status(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024

pts = io.read_kitti_bin(sys.argv[1])
cloud = as_cloud(pts, ring=estimate_rings(as_cloud(pts)))
img = encode(cloud, 360)            # warm-up: kernels loaded, helper thread started
values = backproject(img.data[0], img)
del img, values
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")                     # the resident high-water mark back to the current size
before = status("VmRSS")
img = encode(cloud, 360)
values = backproject(img.data[0], img)
print(json.dumps({"peak": status("VmHWM") - before, "after": status("VmRSS") - before}))
"""


def peak_memory_mb(frame) -> tuple[float, float]:
    """(peak resident growth during one encode + back-projection of ``frame`` at C = 360 with
    its rings known, and that growth less what stays resident after the call: the outputs),
    MiB, measured in a child process whose glibc allocator maps every block of 128 KiB or more
    afresh and unmaps it when freed (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``;
    pcground's allocator tuning then leaves it alone), so that the high-water mark sees every
    array the call holds at once. NaN where ``/proc`` cannot say (not Linux)."""
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="131072", MALLOC_TRIM_THRESHOLD_="131072")
    try:
        out = subprocess.run([sys.executable, "-c", _CHILD, str(frame)], env=env, check=True,
                             capture_output=True, text=True, timeout=300)
        got = json.loads(out.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, OSError, ValueError, IndexError):
        return float("nan"), float("nan")
    return got["peak"] / 2**20, (got["peak"] - got["after"]) / 2**20


def _full(cloud, c):
    """One encode and the back-projection of one channel through its index map."""
    img = encode(cloud, c)
    return backproject(img.data[0], img)


if __name__ == "__main__":
    main()
