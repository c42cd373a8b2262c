"""Layer 0, basics: the protocol constants, geometry (raster windows, square symmetries),
track helpers, the constant-velocity and linear baselines, uncertainty calibration, errors.
Imports nothing of the project.
"""
