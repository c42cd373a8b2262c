"""The constant-velocity mixture the fallback agents' modes come from (numpy; metres).

A fallback agent (one observed point, a lost chain, a non-finite output) has no model modes. Its
``K`` modes are a *scale mixture* of the calibrated constant-velocity Gaussian
(:func:`ssp.core.calibration.cv_covariance`): every component has the fallback's own positions
as its mean and the CV covariance times a factor ``f_j`` of :data:`CV_FACTORS` as its covariance;
the weights ``w_j`` are fitted on val (:func:`fit_cv_mixture`: EM on the weights alone, the CV
errors of the val protocol agents). A scale mixture has the heavy tails of walkers who mostly
keep going and sometimes turn or stop, which one Gaussian cannot hold. :func:`cv_modes` serves
the ``K`` heaviest components, renormalised, heaviest first.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ssp.core.calibration import cv_covariance, mahalanobis2

CV_FACTORS = tuple(float(f) for f in np.round(2.0 ** np.linspace(-3.0, 3.0, 20), 4))
EM_ITERS = 100


def fit_cv_mixture(obs: np.ndarray, gt: np.ndarray, cv_block: dict[str, Any],
                   pred_steps: int) -> dict[str, Any]:
    """The manifest's ``cv_modes`` block ``{"factors", "weights"}`` fitted on val: ``obs
    [n, T_obs, 2]``, ``gt [n, T, 2]`` metres, ``cv_block`` the calibrated CV covariance."""
    from ssp.core.baselines import constant_velocity

    err = (gt - constant_velocity(obs, pred_steps)).reshape(-1, 2)
    cov = cv_covariance(obs, cv_block, pred_steps).reshape(-1, 3)
    det = np.maximum(cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2, 1e-18)
    d2 = mahalanobis2(err, cov)
    f = np.asarray(CV_FACTORS)[None, :]
    # log N(e; 0, f C) = -d2 / (2 f) - log det / 2 - log f - log 2 pi
    logp = -d2[:, None] / (2 * f) - 0.5 * np.log(det)[:, None] - np.log(f) - math.log(2 * np.pi)
    w = np.full(len(CV_FACTORS), 1.0 / len(CV_FACTORS))
    for _ in range(EM_ITERS):
        lw = logp + np.log(np.maximum(w, 1e-300))
        lw -= lw.max(1, keepdims=True)
        r = np.exp(lw)
        r /= r.sum(1, keepdims=True)
        w = r.mean(0)
    return {"factors": list(CV_FACTORS), "weights": w.tolist()}


def cv_modes(positions: np.ndarray, cov: np.ndarray, block: dict[str, Any], k: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fallbacks' ``k`` modes: ``(probability [N, k], positions [N, k, T, 2], covariance
    [N, k, T, 3])`` from their positions ``[N, T, 2]`` and CV covariance ``[N, T, 3]``."""
    w = np.asarray(block["weights"], np.float64)
    f = np.asarray(block["factors"], np.float64)
    top = np.argsort(-w, kind="stable")[:k]
    p = w[top] / w[top].sum()
    n = len(positions)
    prob = np.broadcast_to(p, (n, len(top))).copy()
    pos = np.repeat(positions[:, None], len(top), axis=1)
    mcov = cov[:, None] * f[top][None, :, None, None]
    return prob, pos, mcov
