"""Draw the paper's Fig. 4 (the encoded range image) for a frame or a simulated scan.

    python examples/range_image.py [FRAME] [--columns 360] [-o range_image.png]
"""

from __future__ import annotations

import argparse

from pcground import io, sim
from pcground.encoding import encode
from pcground.viz import plot_range_image


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("frame", nargs="?", help="a point-cloud file (default: simulated urban scan)")
    ap.add_argument("--columns", type=int, default=360)
    ap.add_argument("--sensor", default="HDL-64E")
    ap.add_argument("-o", "--out", default="range_image.png")
    args = ap.parse_args()
    if args.frame:
        cloud, name = io.read_cloud(args.frame), args.frame
    else:
        cloud, _ = sim.scan(sim.scenes.urban(seed=0), sensor=args.sensor, seed=0)
        name = "simulated urban scene (seed 0)"
    img = encode(cloud, args.columns, sensor=args.sensor)
    plot_range_image(img, args.out, title=f"{name}: {img.n_rings} x {img.columns}, "
                                          f"{img.valid.mean():.1%} bins with points")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
