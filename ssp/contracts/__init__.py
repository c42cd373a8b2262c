"""Layer 2, contracts every model honours: the typed manifest (:mod:`.manifest`) and the
predictor protocol with its staged timing (:mod:`.predictor`).
"""
