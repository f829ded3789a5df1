"""The paper's CNNs (Velas et al., Sec. III-C): models, the ``cnn`` segmenter, training.

``import pcground.cnn`` does not import torch; :mod:`pcground.cnn.models`,
:mod:`pcground.cnn.segmenter` and :mod:`pcground.cnn.train` do.
"""

MODEL_NAMES = ("L05+deconv", "L04-conv-dec", "L03+deconv-inc", "L03+deconv-inc-multich")

__all__ = ["MODEL_NAMES"]
