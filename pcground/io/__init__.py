"""Reading and writing point clouds and labels.

=====================  ==============================================  =======================
kind                   reader / writer                                 notes
=====================  ==============================================  =======================
KITTI ``.bin``         :func:`read_kitti_bin` / :func:`write_kitti_bin`  float32 x 4, or x 3 with
                                                                       ``xyz_only=True``
nuScenes ``.pcd.bin``  :func:`read_nuscenes_bin`                       float32 x 5 with ring
SemanticKITTI          :func:`read_label` / :func:`write_label`        uint32; ``& 0xFFFF``
``.label``
paper ``.bin.ann``     :func:`read_ann` / :func:`write_ann`            0/1 per line, first
                                                                       64*floor(N/64) points
PCD                    :func:`read_pcd` / :func:`write_pcd`            ascii, binary,
                                                                       binary_compressed (LZF)
PLY                    :func:`read_ply` / :func:`write_ply`            vertex properties kept
``.npy``               :func:`read_npy`                                (N,3..5) or structured
``.gt.npy`` / labels   :func:`read_labels` / :func:`write_labels`      int8 1 / 0 / -1
=====================  ==============================================  =======================

The table that drives detection, stems, :func:`read_cloud`, :func:`write_cloud` and
:func:`read_ground_truth` is :data:`FORMATS` (:mod:`pcground.io.formats`). Every writer is
atomic (temporary file, then rename) and refuses to overwrite the paths given in ``protect``.
Malformed, truncated or wrong-size files raise :class:`FormatError` naming the file, its size
and what was expected.
"""

from __future__ import annotations

from ..labels import SEMANTIC_MASK
from ._atomic import atomic_open, atomic_write_bytes, atomic_write_text
from .errors import FormatError
from .formats import (
    CLOUD_SUFFIXES,
    FORMATS,
    LABEL_SUFFIXES,
    Format,
    cloud_format,
    detect,
    find_frames,
    frame_stem,
    ground_truth_names,
    read_cloud,
    read_ground_truth,
    write_cloud,
)
from .kitti import (
    read_ann,
    read_kitti_bin,
    read_label,
    read_nuscenes_bin,
    write_ann,
    write_kitti_bin,
    write_label,
)
from .npy import read_labels, read_npy, write_labels
from .pcd import read_pcd, write_pcd
from .ply import read_ply, write_ply

__all__ = [
    "FormatError", "read_cloud", "write_cloud", "read_npy", "cloud_format", "find_frames",
    "frame_stem", "detect", "Format", "FORMATS", "CLOUD_SUFFIXES", "LABEL_SUFFIXES",
    "read_ground_truth", "ground_truth_names", "read_labels", "write_labels",
    "read_kitti_bin", "write_kitti_bin", "read_label", "write_label",
    "read_ann", "write_ann", "read_nuscenes_bin", "read_pcd", "write_pcd", "read_ply",
    "write_ply", "atomic_open", "atomic_write_bytes", "atomic_write_text", "SEMANTIC_MASK",
]
