"""Layer 3, model-agnostic evaluation: ADE/FDE on the ETH/UCY leave-one-out splits of any
method or :class:`ssp.contracts.predictor.StagedPredictor` (:mod:`.benchmark`).
"""
