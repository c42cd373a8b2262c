"""ssp-serve HTTP service: FastAPI app around the predictors of :mod:`ssp.registry`.

Layout (FastAPI "bigger applications"): :mod:`app.main` builds the app, :mod:`app.routers` holds
one router per concern, :mod:`app.batching` the dynamic-batching worker, :mod:`app.tiling` the
pure functions that turn request tracks into raster windows.
"""
