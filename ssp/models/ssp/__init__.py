"""The SSP network: composite fields (:mod:`.fields`), rasteriser (:mod:`.raster`), network
(:mod:`.network`), agent read-out (:mod:`.readout`), field decoder (:mod:`.decoder`), training
(:mod:`.train`, :mod:`.train_readout`), the oracle of ``ssp eval`` (:mod:`.oracle`), the served
predictors (:mod:`.predictor`) and the export (:mod:`.export`).
"""
