"""Calibrated 2-D Gaussian uncertainty of predicted positions (numpy; metres).

A covariance is stored per agent and step as ``(xx, xy, yy)`` in m^2. Its ``p`` ellipse is
``{e : e^T S^-1 e <= q(p)}`` with ``q(p) = -2 ln(1 - p)`` (the chi-square quantile with two degrees
of freedom), so a calibrated predictor has a share ``p`` of the ground-truth points inside it.

* :func:`fit_scales` chooses, per future step, the factor that makes the **90 % ellipse** of a
  predictor's covariances hold exactly on the *val* files (the 0.9 quantile of the squared
  Mahalanobis distances). One factor cannot also hold the 50 % ellipse when the errors are
  heavier-tailed than the Gaussians say (most walkers move almost exactly as predicted, a few
  turn: measured on every split's val files, docs/accuracy.md); the 50 % ellipse then holds
  more than 50 %, i.e. it is conservative (``scripts/calibration_tails.py`` measures how far
  the models' errors are from that). The model's learned covariances and the
  constant-velocity ones are both calibrated this way at export.
* :func:`fit_model_calibration` first adds to a model's learned covariances a weighted
  heading-frame covariance of its own val errors, the weight chosen for the lowest val NLL;
  :func:`model_covariance` serves the result.
* :func:`cv_covariance` is the covariance of the constant-velocity fallback: per step, variances
  along and across each agent's heading, fitted on val errors (isotropic for agents that stand).
* :func:`within_radius` turns a covariance into the ``confidence`` the service returns: the
  probability that the agent is within ``radius`` metres of the returned position.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ssp.core.tracks import last_two

# The ellipse the calibration holds exactly on the val files.
CALIBRATED_P = 0.9
# The weights of the heading-frame covariance added to a model's own (fit_model_calibration).
BLEND_LAMBDAS = (0.0, 0.1, 0.3, 1.0, 2.0, 4.0, 10.0)
# The confidence radius (metres): about a pedestrian's personal space.
CONFIDENCE_RADIUS_M = 0.5
# The smallest variance returned along x and y (m^2): 1 cm standard deviation, below the
# precision of the tracks themselves.
VAR_FLOOR_M2 = 1e-4
# At or below this speed (metres per step) an agent has no heading: the CV covariance is
# isotropic, and the agent read-out keeps the world axes (ssp.models.ssp.readout).
MIN_HEADING_M = 0.01


def chi2_2(p: float) -> float:
    """The ``p`` quantile of the chi-square distribution with 2 degrees of freedom."""
    return -2.0 * math.log(1.0 - p)


def mahalanobis2(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of ``err [..., 2]`` under ``cov [..., 3]``."""
    xx, xy, yy = cov[..., 0], cov[..., 1], cov[..., 2]
    det = np.maximum(xx * yy - xy * xy, 1e-18)
    ex, ey = err[..., 0], err[..., 1]
    return (yy * ex * ex - 2.0 * xy * ex * ey + xx * ey * ey) / det


def nll(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per-point negative log-likelihood (nats) of ``err`` under ``N(0, cov)``."""
    det = np.maximum(cov[..., 0] * cov[..., 2] - cov[..., 1] ** 2, 1e-18)
    return 0.5 * mahalanobis2(err, cov) + 0.5 * np.log(det) + math.log(2.0 * math.pi)


def coverage(err: np.ndarray, cov: np.ndarray, p: float) -> float:
    """Share of ``err`` inside the ``p`` ellipse of ``cov`` (over all leading dimensions)."""
    return float((mahalanobis2(err, cov) <= chi2_2(p)).mean())


def fit_scale(d2: np.ndarray, p: float = CALIBRATED_P) -> float:
    """The factor ``s`` (covariance -> ``s`` covariance) whose ``p`` ellipse holds exactly a
    share ``p`` of the points with squared Mahalanobis distances ``d2`` (1 when empty)."""
    d2 = np.asarray(d2, dtype=np.float64).ravel()
    if not len(d2):
        return 1.0
    return float(max(np.quantile(d2, p), 1e-12) / chi2_2(p))


def fit_scales(err: np.ndarray, cov: np.ndarray) -> list[float]:
    """Per-step :func:`fit_scale` for ``err [n, T, 2]``, ``cov [n, T, 3]``."""
    d2 = mahalanobis2(err, cov)
    return [fit_scale(d2[:, t]) for t in range(err.shape[1])]


def apply_scales(cov: np.ndarray, scales: list[float] | np.ndarray | None) -> np.ndarray:
    """``cov [..., T, 3]`` times the per-step factors (none when ``scales`` is None), with the
    variances along x and y raised to at least :data:`VAR_FLOOR_M2` (adding a non-negative
    diagonal keeps the matrix positive definite)."""
    if scales is None:
        out = cov.copy()
    else:  # the factors as a [T, 3] array: a broadcast over the last axis of 3 is slow
        s = np.asarray(scales, dtype=cov.dtype)
        out = cov * np.repeat(s, cov.shape[-1]).reshape(len(s), cov.shape[-1])
    np.maximum(out[..., 0], VAR_FLOOR_M2, out=out[..., 0])
    np.maximum(out[..., 2], VAR_FLOOR_M2, out=out[..., 2])
    return out


def heading(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(cos, sin, moving)`` ``[N]`` of each agent's last per-step displacement of
    ``obs [N, T, 2]`` (metres, NaN gaps; :func:`ssp.core.tracks.last_two`, the velocity of
    :func:`ssp.core.baselines.constant_velocity`; 0 with fewer than two observations)."""
    last, prev = last_two(obs)
    vel = np.nan_to_num(last - prev)
    speed = np.linalg.norm(vel, axis=-1)
    moving = speed > MIN_HEADING_M
    safe = np.where(moving, speed, 1.0)
    return np.where(moving, vel[:, 0] / safe, 1.0), np.where(moving, vel[:, 1] / safe, 0.0), moving


def rotate(aa: np.ndarray, cc: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Diagonal heading-frame covariances (``aa`` along, ``cc`` across; ``[N, T]``) -> world
    ``(xx, xy, yy)`` ``[N, T, 3]``."""
    c, s = cos[:, None], sin[:, None]
    return np.stack([c * c * aa + s * s * cc, c * s * (aa - cc), s * s * aa + c * c * cc], -1)


def heading_moments(obs: np.ndarray, err: np.ndarray) -> dict[str, list[float]]:
    """Per step, the mean squared error ``err [n, T, 2]`` along and across each agent's heading
    (moving agents) and per axis (standing agents, isotropic): ``{"along", "across", "still"}``
    in m^2 (1.0 where a group is empty)."""
    pred_steps = err.shape[1]
    cos, sin, moving = heading(obs)
    along = cos[:, None] * err[..., 0] + sin[:, None] * err[..., 1]
    across = -sin[:, None] * err[..., 0] + cos[:, None] * err[..., 1]
    return {
        "along": (along[moving] ** 2).mean(0).tolist() if moving.any() else [1.0] * pred_steps,
        "across": (across[moving] ** 2).mean(0).tolist() if moving.any() else [1.0] * pred_steps,
        "still": ((err[~moving] ** 2).sum(-1).mean(0) / 2).tolist() if (~moving).any()
        else [1.0] * pred_steps,
    }


def fit_cv_covariance(obs: np.ndarray, gt: np.ndarray, pred_steps: int) -> dict[str, Any]:
    """Fit the constant-velocity covariance on val: :func:`heading_moments` of the constant-
    velocity errors, then per-step scales (:func:`fit_scales`). Returns the manifest block
    ``{"along", "across", "still", "scales"}`` (m^2 per step, factors)."""
    from ssp.core.baselines import constant_velocity

    err = gt - constant_velocity(obs, pred_steps)
    block: dict[str, Any] = {**heading_moments(obs, err), "scales": None}
    block["scales"] = fit_scales(err, cv_covariance(obs, block, pred_steps, scaled=False))
    return block


def fit_model_calibration(err: np.ndarray, cov: np.ndarray, obs: np.ndarray
                          ) -> dict[str, Any]:
    """Fit on val how a model's covariances ``cov [n, T, 3]`` are served: ``scales_t * (cov +
    lambda * B)``, where ``B`` is a heading-frame covariance of the same model's val errors
    ``err [n, T, 2]`` (:func:`heading_moments`, agents of ``obs [n, T_obs, 2]``). ``lambda``
    (of :data:`BLEND_LAMBDAS`) gives the lowest val NLL once the per-step scales hold the 90 %
    ellipse (:func:`fit_scales`): the learned covariances alone are too sure of the agents that
    then turn or start walking (their NLL is dominated by those). Returns the manifest block
    ``{"lambda", "along", "across", "still", "scales", "val_nll"}``."""
    shape = heading_moments(obs, err)
    base = cv_covariance(obs, {**shape, "scales": None}, err.shape[1], scaled=False)
    return {**shape, **best_blend(err, cov, base)}


def best_blend(err: np.ndarray, cov: np.ndarray, base: np.ndarray) -> dict[str, Any]:
    """The weight ``lambda`` of :data:`BLEND_LAMBDAS` whose ``cov + lambda * base`` (``[n, T,
    3]``), scaled per step to hold the 90 % ellipse of ``err`` (:func:`fit_scales`), has the
    lowest mean NLL: ``{"lambda", "scales", "val_nll"}``."""
    best: dict[str, Any] | None = None
    for lam in BLEND_LAMBDAS:
        blended = cov + lam * base
        scales = fit_scales(err, blended)
        score = float(nll(err, apply_scales(blended, scales)).mean())
        if best is None or score < best["val_nll"]:
            best = {"lambda": lam, "scales": scales, "val_nll": score}
    assert best is not None
    return best


def calibration_block(calibration: dict[str, Any] | None) -> dict[str, Any] | None:
    """The ``model`` block of a manifest's ``calibration`` for :func:`model_covariance`; a
    manifest of the per-step scales alone (``model_scales``, before the blend) as a block with
    ``lambda`` 0; None without calibration."""
    if not calibration:
        return None
    if "model" in calibration:
        return calibration["model"]
    if calibration.get("model_scales") is not None:
        return {"lambda": 0.0, "scales": calibration["model_scales"]}
    return None


def model_covariance(cov: np.ndarray, obs: np.ndarray, block: dict[str, Any] | None
                     ) -> np.ndarray:
    """A model's served covariances: ``cov [N, T, 3]`` m^2 calibrated by the manifest's
    ``calibration.model`` block of :func:`fit_model_calibration` for agents ``obs [N, T_obs, 2]``
    (metres); only the variance floor without a block (an uncalibrated model)."""
    if block is None:
        return apply_scales(cov, None)
    blended = cov
    if block["lambda"]:
        base = cv_covariance(obs, {**block, "scales": None}, cov.shape[1], scaled=False)
        blended = cov + block["lambda"] * base
    return apply_scales(blended, block["scales"])


def cv_covariance(obs: np.ndarray, block: dict[str, Any], pred_steps: int,
                  scaled: bool = True) -> np.ndarray:
    """``[N, pred_steps, 3]`` m^2: the constant-velocity covariance of :func:`fit_cv_covariance`'s
    ``block`` for ``obs [N, T, 2]``."""
    cos, sin, moving = heading(obs)
    n = len(obs)
    aa = np.broadcast_to(np.asarray(block["along"], np.float64), (n, pred_steps))
    cc = np.broadcast_to(np.asarray(block["across"], np.float64), (n, pred_steps))
    st = np.broadcast_to(np.asarray(block["still"], np.float64), (n, pred_steps))
    aa = np.where(moving[:, None], aa, st)
    cc = np.where(moving[:, None], cc, st)
    cov = rotate(aa, cc, cos, sin)
    return apply_scales(cov, block.get("scales")) if scaled else cov


# within_radius's exponent floor: exp(-40) = 4.2e-18 < 2**-54, 1 - exp rounds to 1.0 below it
_EXP_FLOOR = -40.0


def within_radius(cov: np.ndarray, radius: float = CONFIDENCE_RADIUS_M) -> np.ndarray:
    """Probability that a 2-D Gaussian point lies within ``radius`` of its mean, with the
    covariance ``cov [..., 3]`` taken as isotropic of the same determinant (its geometric-mean
    variance ``sqrt(det)``): ``1 - exp(-r^2 / (2 sqrt(det)))``.

    The exponent is raised to at least :data:`_EXP_FLOOR` first: below it ``exp`` is under
    ``2**-54``, so ``1 - exp`` is 1.0 either way (in float32 too), and numpy's ``exp`` takes a
    slow path (~15x per element) for results that underflow, which confident predictions (a
    small determinant) are."""
    det = np.maximum(cov[..., 0] * cov[..., 2] - cov[..., 1] ** 2, 1e-18)
    return 1.0 - np.exp(np.maximum(-(radius ** 2) / (2.0 * np.sqrt(det)), _EXP_FLOOR))


def report(err: np.ndarray, cov: np.ndarray) -> dict[str, float]:
    """Calibration of ``cov`` for ``err`` (``[n, T, 2]`` / ``[n, T, 3]``): coverage of the 50 %
    and 90 % ellipses, mean NLL (nats per point), and the mean confidence
    (:func:`within_radius`) beside the observed share within that radius."""
    inside_r = np.linalg.norm(err, axis=-1) <= CONFIDENCE_RADIUS_M
    return {"cover50": coverage(err, cov, 0.5), "cover90": coverage(err, cov, 0.9),
            "nll": float(nll(err, cov).mean()),
            "confidence": float(within_radius(cov).mean()),
            "within_radius": float(inside_r.mean())}
