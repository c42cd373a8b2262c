"""Layer 3, the model-agnostic training loop (:mod:`.loop`: resume, checkpoints, model selection)
and its wall-clock budget (:mod:`.budget`), used by every trainer of :mod:`ssp.models`.
"""
