"""Label values and ground-truth conventions: the one home of every label constant.

=================================  =====================================================
what                               values
=================================  =====================================================
heuristic / annotation labels      int8 ``.npy``: :data:`GROUND` 1, :data:`NOT_GROUND` 0,
(``pcground label``, ``annotate``)  :data:`ABSTAIN` -1
``segment --format npy``           uint8: 1 ground, 0 not ground or invalid
``segment --format label``         SemanticKITTI uint32: :data:`LABEL_GROUND` 49,
                                   :data:`LABEL_NONGROUND` 99, :data:`LABEL_INVALID` 0
SemanticKITTI ground truth         ``label & SEMANTIC_MASK`` is the class;
                                   :data:`SEMANTICKITTI_GROUND` are ground,
                                   :data:`SEMANTICKITTI_IGNORE` never scored,
                                   :data:`VEGETATION` per :data:`PROTOCOLS`
=================================  =====================================================

This module imports numpy only and nothing of the project, so every other module may use it.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "GROUND", "NOT_GROUND", "ABSTAIN", "LABEL_GROUND", "LABEL_NONGROUND", "LABEL_INVALID",
    "SEMANTIC_MASK", "SEMANTICKITTI_GROUND", "SEMANTICKITTI_IGNORE", "VEGETATION", "PROTOCOLS",
    "semantickitti_gt", "to_semantickitti_label",
]

#: Per-point ground-truth / heuristic label values (int8).
GROUND, NOT_GROUND, ABSTAIN = 1, 0, -1

#: SemanticKITTI classes written by ``segment --format label``: road (ground), unlabeled-ish
#: "other" (99, not ground) and 0 (unlabeled) for invalid points.
LABEL_GROUND, LABEL_NONGROUND, LABEL_INVALID = 49, 99, 0

#: ``label & SEMANTIC_MASK`` is the SemanticKITTI semantic class, ``label >> 16`` the instance.
SEMANTIC_MASK = 0xFFFF

#: SemanticKITTI ground classes: road, parking, sidewalk, other-ground, lane-marking, terrain.
SEMANTICKITTI_GROUND = frozenset({40, 44, 48, 49, 60, 72})
#: Never scored: unlabeled, outlier.
SEMANTICKITTI_IGNORE = frozenset({0, 1})
#: Vegetation, treated per protocol.
VEGETATION = 70
#: Ground-truth protocols of :func:`semantickitti_gt`.
PROTOCOLS = ("patchworkpp", "patchwork", "strict")


def semantickitti_gt(
    labels: np.ndarray,
    xyz: np.ndarray | None = None,
    *,
    protocol: str = "patchworkpp",
    sensor_height: float = 1.73,
    class_map: dict[int, int] | None = None,
) -> np.ndarray:
    """Per-point binary ground truth from SemanticKITTI labels.

    Parameters
    ----------
    labels : uint32 (N,)
        Raw ``.label`` values (the semantic class is ``& 0xFFFF``) or semantic ids.
    xyz : (N, 3), optional
        Needed by the ``patchwork`` protocol.
    protocol : {"patchworkpp", "patchwork", "strict"}
        ``patchworkpp``: ground = {40, 44, 48, 49, 60, 72}, vegetation (70) and {0, 1} ignored
        (Patchwork++ paper). ``patchwork``: as above but vegetation counts as ground where
        ``z < -0.75 * sensor_height`` and as not ground elsewhere (Patchwork paper).
        ``strict``: vegetation is not ground.
    sensor_height : float
        Metres, for ``patchwork``.
    class_map : dict, optional
        Custom map from semantic id to 1 (ground), 0 (not ground) or -1 (ignored); ids not in
        the map fall back to the protocol.

    Returns
    -------
    int8 (N,)
        1 ground, 0 not ground, -1 ignored.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}")
    sem = np.asarray(labels).astype(np.int64) & SEMANTIC_MASK
    gt = np.zeros(sem.shape, dtype=np.int8)
    gt[np.isin(sem, list(SEMANTICKITTI_GROUND))] = GROUND
    gt[np.isin(sem, list(SEMANTICKITTI_IGNORE))] = ABSTAIN
    veg = sem == VEGETATION
    if protocol == "patchworkpp":
        gt[veg] = ABSTAIN
    elif protocol == "patchwork":
        if xyz is None:
            raise ValueError("the 'patchwork' protocol needs xyz (vegetation height test)")
        z = np.asarray(xyz)[:, 2]
        gt[veg & (z < -0.75 * sensor_height)] = GROUND
    if class_map:
        for cid, v in class_map.items():
            if v not in (-1, 0, 1):
                raise ValueError(f"class_map values must be -1, 0 or 1, got {v!r} for {cid}")
            gt[sem == int(cid)] = v
    return gt


def to_semantickitti_label(mask: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """SemanticKITTI uint32 labels of a ground mask: 49 ground, 99 not ground, 0 invalid."""
    lab = np.where(np.asarray(mask, dtype=bool), LABEL_GROUND, LABEL_NONGROUND).astype(np.uint32)
    if valid is not None:
        lab[~np.asarray(valid, dtype=bool)] = LABEL_INVALID
    return lab
