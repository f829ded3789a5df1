"""Pictures (matplotlib, Agg backend): bird's-eye views and precision-recall plots."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["plot_bev", "plot_pr", "plot_range_image", "plot_show", "prediction_colours",
           "render_open3d"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> Path:
    from .io import atomic_open

    path = Path(path)
    with atomic_open(path) as f:
        fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110, bbox_inches="tight")
    return path


_COLOURS = {"ground": (0.2, 0.65, 0.25), "not ground": (0.55, 0.55, 0.55),
            "false ground": (0.9, 0.1, 0.1), "missed ground": (0.1, 0.3, 0.95)}


def _legend_handles(with_errors: bool) -> list:
    from matplotlib.lines import Line2D

    names = list(_COLOURS) if with_errors else ["ground", "not ground"]
    return [Line2D([], [], marker="o", ls="", color=_COLOURS[n], label=n) for n in names]


def _draw_bev(ax, xyz: np.ndarray, colours: np.ndarray, extent: float, title: str) -> None:
    """Scatter the points within ``extent`` metres, top-down, x forward."""
    near = (np.abs(xyz[:, 0]) < extent) & (np.abs(xyz[:, 1]) < extent)
    ax.scatter(xyz[near, 0], xyz[near, 1], s=0.3, c=colours[near], linewidths=0)
    ax.set_aspect("equal")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_xlabel("x [m] (forward)")
    ax.set_ylabel("y [m] (left)")
    ax.set_title(title)


def plot_bev(
    xyz: np.ndarray,
    pred: np.ndarray,
    gt: np.ndarray | None,
    path: str | os.PathLike,
    *,
    extent: float = 40.0,
    title: str = "",
) -> Path:
    """Bird's-eye view coloured by prediction (and error, when ``gt`` is given).

    Colours: green true ground, grey true non-ground, red false ground (FP), blue missed
    ground (FN). Without ``gt``: green predicted ground, grey the rest.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 7))
    _draw_bev(ax, np.asarray(xyz), prediction_colours(pred, gt), extent, title)
    if gt is not None:
        ax.legend(handles=_legend_handles(True), loc="upper right", fontsize=8)
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_pr(curves: dict, path: str | os.PathLike, *, title: str = "Ground precision-recall",
            points: dict | None = None) -> Path:
    """Precision-recall curves.

    Parameters
    ----------
    curves : dict name -> (precision array, recall array, ap)
    points : dict name -> (precision, recall), optional
        Methods drawn as single operating points (the paper draws Zhang et al. so).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 5))
    for name, (prec, rec, ap) in curves.items():
        ax.plot(rec, prec, lw=1.4, label=f"{name} (AP {ap:.3f})")
    for name, (p, r) in (points or {}).items():
        ax.plot([r], [p], "o", ms=6, label=f"{name} (P {p:.3f}, R {r:.3f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    # zoom on the top-right corner where ground segmenters differ; keep every point visible
    vals = [v for pr in (points or {}).values() for v in pr if np.isfinite(v)]
    lo = min([0.9] + [v - 0.02 for v in vals])
    lo = max(0.0, np.floor(lo * 50) / 50)
    ax.set_xlim(lo, 1.0)
    ax.set_ylim(lo, 1.0)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="lower left", fontsize=8)
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_range_image(image, path: str | os.PathLike, *, title: str = "") -> Path:
    """The paper's Fig. 4 for any frame: the three encoded channels and the validity mask.

    Parameters
    ----------
    image : pcground.encoding.RangeImage
    path : path-like
        PNG to write.
    """
    plt = _plt()
    names = ("height z / H", "log range", "intensity", "bins with points")
    fig, axes = plt.subplots(4, 1, figsize=(12, 7.5), sharex=True)
    layers = [image.data[0], image.data[1], image.data[2], image.valid.astype(np.float32)]
    cmaps = ("viridis", "magma", "gray", "Greys_r")
    for ax, layer, name, cmap in zip(axes, layers, names, cmaps):
        im = ax.imshow(layer, aspect="auto", cmap=cmap, interpolation="nearest",
                       extent=(-180, 180, image.n_rings - 0.5, -0.5))
        ax.set_ylabel("ring")
        ax.set_title(name, fontsize=9, loc="left")
        fig.colorbar(im, ax=ax, fraction=0.02, pad=0.01)
    axes[-1].set_xlabel("azimuth [deg] (column = floor((atan2(y, x) + 180) / (360 / C)))")
    if title:
        fig.suptitle(title)
    out = _save(fig, path)
    plt.close(fig)
    return out


def prediction_colours(pred: np.ndarray, gt: np.ndarray | None) -> np.ndarray:
    """(N, 3) colours: green ground, grey not ground; with ``gt``: red false ground, blue
    missed ground (points whose ground truth is ignored, ``gt < 0``, are drawn light grey)."""
    pred = np.asarray(pred, dtype=bool)
    col = np.empty((pred.shape[0], 3))
    col[:] = _COLOURS["not ground"]
    col[pred] = _COLOURS["ground"]
    if gt is not None:
        gt = np.asarray(gt)
        g = gt > 0
        col[pred & ~g] = _COLOURS["false ground"]
        col[~pred & g] = _COLOURS["missed ground"]
        if gt.dtype != bool:
            col[gt < 0] = (0.85, 0.85, 0.85)
    return col


def plot_show(xyz: np.ndarray, pred: np.ndarray, gt: np.ndarray | None, rings: np.ndarray,
              path: str | os.PathLike, *, title: str = "", extent: float = 40.0) -> Path:
    """Bird's-eye view and range-image view (ring x azimuth) coloured by prediction / error."""
    plt = _plt()
    xyz = np.asarray(xyz)
    col = prediction_colours(pred, gt)
    fig = plt.figure(figsize=(13, 9))
    _draw_bev(fig.add_axes([0.05, 0.32, 0.5, 0.6]), xyz, col, extent, "bird's-eye view")
    fig.legend(handles=_legend_handles(gt is not None), loc="upper right", fontsize=9)
    ax2 = fig.add_axes([0.05, 0.05, 0.9, 0.22])
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    ax2.scatter(az, rings, s=0.4, c=col, linewidths=0, marker="s")
    ax2.set_xlim(180, -180)
    ax2.set_ylim(float(np.max(rings)) + 0.5 if len(rings) else 1, -0.5)
    ax2.set_xlabel("azimuth [deg]")
    ax2.set_ylabel("ring")
    ax2.set_title("range-image view")
    if title:
        fig.suptitle(title)
    out = _save(fig, path)
    plt.close(fig)
    return out


def render_open3d(xyz: np.ndarray, colours: np.ndarray, path: str | os.PathLike,
                  timeout: float = 120.0) -> Path | None:
    """Render with Open3D's offscreen legacy visualiser in a subprocess; None if it fails."""
    import logging
    import subprocess
    import sys
    import tempfile

    path = Path(path)
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "cloud.npz"
        np.savez(npz, xyz=np.asarray(xyz, np.float32), colors=np.asarray(colours, np.float32))
        png = Path(tmp) / "render.png"
        try:
            proc = subprocess.run([sys.executable, "-m", "pcground._o3d_render", str(npz),
                                   str(png)], capture_output=True, text=True, timeout=timeout)
        except (subprocess.TimeoutExpired, OSError) as err:
            logging.getLogger(__name__).warning("Open3D render failed: %s", err)
            return None
        if proc.returncode != 0 or not png.is_file() or png.stat().st_size == 0:
            logging.getLogger(__name__).warning(
                "Open3D render failed (exit %s): %s", proc.returncode, proc.stderr.strip()[-300:])
            return None
        from .io import atomic_write_bytes

        return atomic_write_bytes(path, png.read_bytes())
