"""Offscreen Open3D render of a coloured cloud; run as a subprocess by ``pcground show``.

``python -m pcground._o3d_render IN.npz OUT.png [WIDTH HEIGHT]`` -- IN.npz holds ``xyz``
(N, 3) and ``colors`` (N, 3) in [0, 1]. Rendering failures can abort the process, so the
caller runs it in a subprocess and falls back to matplotlib.
"""

from __future__ import annotations

import sys

import numpy as np


def render(npz: str, png: str, width: int = 1280, height: int = 720) -> None:
    import open3d as o3d

    data = np.load(npz)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(data["xyz"].astype(np.float64)))
    pc.colors = o3d.utility.Vector3dVector(data["colors"].astype(np.float64))
    vis = o3d.visualization.Visualizer()
    if not vis.create_window(visible=False, width=width, height=height):
        raise RuntimeError("Open3D could not create an offscreen window")
    vis.add_geometry(pc)
    ctr = vis.get_view_control()
    ctr.set_front([-1.0, -0.3, 0.8])
    ctr.set_up([0.0, 0.0, 1.0])
    ctr.set_lookat([8.0, 0.0, -1.5])
    ctr.set_zoom(0.12)
    vis.get_render_option().point_size = 1.5
    vis.poll_events()
    vis.update_renderer()
    vis.capture_screen_image(png, do_render=True)
    vis.destroy_window()
    import os

    if not os.path.isfile(png) or os.path.getsize(png) == 0:
        raise RuntimeError("Open3D capture_screen_image wrote nothing")


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) not in (2, 4):
        sys.exit("usage: python -m pcground._o3d_render IN.npz OUT.png [WIDTH HEIGHT]")
    render(args[0], args[1], *(int(a) for a in args[2:]))
