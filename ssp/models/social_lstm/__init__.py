"""The Social-LSTM peer (Alahi et al., CVPR 2016): network (:mod:`.model`), served predictor
(:mod:`.predictor`), training (:mod:`.train`) and export (:mod:`.export`).
"""
