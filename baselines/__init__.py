"""Classical ground-segmentation baselines (paper Sec. II), registered into pcground.

Each module holds one method: a frozen config dataclass and a
:class:`pcground.GroundSegmenter` subclass, registered under the ``pcground.methods``
entry-point group in ``setup.cfg``.
"""
