"""Pictures and the detection table of docs/sensors.md: every method with ``sensor="auto"`` on
every frame of ``../shared/data/other_sensors`` and every complete scan of
``../shared/data/recordings``, and on simulated scans of each built-in profile.

Run: ``python docs/gen_sensors.py [--out docs/img/sensors] [--sim-only]``.

Simulated pictures (``sim_<profile>.png``) are the project's own and are committed, and so
are the pictures of the recordings (``rec_<scan>.png``: test captures that their projects
publish under permissive licences -- rust-lidar-utils, MIT; ouster-sdk, BSD-3-Clause; nebula,
Apache-2.0 -- see ``../shared/data/MANIFEST.tsv``). The pictures of the frames of
``other_sensors/`` (``real_<frame>.png``: KITTI-family, nuScenes, RELLIS-3D and Argoverse 2
data, non-commercial licences) stay on the machine that made them
(``docs/img/sensors/real_*`` is git-ignored). The table (``sensors.md`` next to the
pictures) is printed too.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

import pcground
from pcground import io

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PCGROUND_DATA", ROOT.parent / "shared" / "data"))
METHODS = ("cnn", "polar_grid", "mrf", "ring_breakpoint", "range_diff", "height")
SIM_PROFILES = ("HDL-64E", "HDL-32E", "VLP-16", "VLP-32C", "OS1-64", "OS-128")


#: The recordings (``../shared/data/recordings``) drawn, one complete scan each.
RECORDINGS = ("velodyne_hdl32e_rlu_a.pcap", "velodyne_vlp16_rlu.pcap", "nebula_vlp32c",
              "ouster/OS-1-128_v2.3.0_1024x10_lb_n3.pcap",
              "ouster/OS-0-32-U1_v2.2.0_1024x10.pcap", "ouster/OS-1-32-G_v2.1.1_1024x10.pcap")


def real_frames():
    """(name, cloud) of every frame of ``other_sensors/``."""
    out = []
    for p in sorted((DATA / "other_sensors").iterdir()):
        if p.suffix == ".label":
            continue
        out.append((p.name, io.read_cloud(p)))
    return out


def recording_frames():
    """(name, cloud) of the first complete scan of each of :data:`RECORDINGS`."""
    from pcground.io.sources import open_source

    out = []
    for rel in RECORDINGS:
        src = open_source(DATA / "recordings" / rel)
        for i, c in src.iter_clouds():
            if not c.meta.get("partial"):
                out.append((f"{Path(rel).name}#{i}", c))
                break  # one complete scan per recording
    return out


def sim_frames():
    from pcground import sim

    return [(f"simulated {p}", sim.scan(sim.scenes.suburban(seed=21), sensor=p, seed=21)[0])
            for p in SIM_PROFILES]


def picture(name: str, cloud, path: Path) -> list[str]:
    from pcground.viz import _plt, _save

    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(12, 8))
    v = np.flatnonzero(cloud.valid)
    show = v[:: max(1, v.size // 40000)]
    # a square around the scan that holds 98 % of its points (a room: metres; a street: 40 m)
    half = float(np.clip(np.percentile(np.abs(cloud.xyz[show, :2]), 98) * 1.1, 5.0, 40.0))
    rows = []
    for ax, m in zip(axes.ravel(), METHODS):
        res = pcground.segment_ground(cloud, method=m)
        det = res.params["detected"]
        used = res.params.get("fallback_used")
        anyb = res.params.get("weights_used")
        tag = (f" -> {used['method']}" if used else "") + (" (any-beam weights)" if anyb
                                                            else "")
        g = res.mask[show]
        xy = cloud.xyz[show]
        ax.scatter(xy[~g, 0], xy[~g, 1], s=0.3, c="0.6", linewidths=0)
        ax.scatter(xy[g, 0], xy[g, 1], s=0.3, c="tab:green", linewidths=0)
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{m}{tag}: {res.mask[cloud.valid].mean():.0%} ground", fontsize=9)
        rows.append(f"{m}{tag} {res.mask[cloud.valid].mean():.2f}")
    fig.suptitle(f"{name}: {det['sensor']} at {det['sensor_height']:.2f} m, roll "
                 f"{det['roll_deg']:+.1f}, pitch {det['pitch_deg']:+.1f} deg"
                 + (f", optical centre z {det['origin_z']:+.2f} m" if det["origin_z"] else "")
                 + (f", x/y {det['origin_xy'][0]:+.2f} / {det['origin_xy'][1]:+.2f} m"
                    if det.get("origin_xy") else "") + f" (view +-{half:.0f} m)",
                 fontsize=11)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "sensors"))
    ap.add_argument("--sim-only", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = [("sim", n, c) for n, c in sim_frames()]
    if not args.sim_only:
        if not (DATA / "other_sensors").is_dir():
            sys.exit(f"no real frames under {DATA} (set PCGROUND_DATA); use --sim-only")
        frames += [("real", n, c) for n, c in real_frames()]
        frames += [("rec", n, c) for n, c in recording_frames()]
    from pcground.autodetect import detect_setup

    lines = ["| frame | detected | source | height m | roll / pitch deg | optical centre x / y / z "
             "m | default method |", "|---|---|---|---:|---:|---:|---|"]
    for kind, name, cloud in frames:
        stem = name.replace("simulated ", "").replace("#", "_").replace("/", "_")
        rows = picture(name, cloud, out / f"{kind}_{stem}.png")
        s = detect_setup(cloud)
        lines.append(f"| {name} | {s.sensor.name} ({s.sensor.n_beams}) | {s.sources['sensor']} "
                     f"| {s.height:.2f} | {s.roll_deg:+.1f} / {s.pitch_deg:+.1f} | "
                     f"{s.origin_xy[0]:+.2f} / {s.origin_xy[1]:+.2f} / {s.origin_z:+.2f} | "
                     f"{rows[0].rsplit(' ', 1)[0]} |")
        print(f"{name}: " + "; ".join(rows), flush=True)
    table = "\n".join(lines)
    print(table)
    (out / "sensors.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
