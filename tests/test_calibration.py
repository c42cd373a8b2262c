"""Calibrated covariances (ssp.core.calibration): known values, the scale fit on samples drawn from
known Gaussians, the constant-velocity covariance's frame."""

from __future__ import annotations

import math

import numpy as np
import torch

from ssp.core.calibration import (
    apply_scales,
    calibration_block,
    chi2_2,
    coverage,
    cv_covariance,
    fit_cv_covariance,
    fit_model_calibration,
    fit_scale,
    fit_scales,
    mahalanobis2,
    model_covariance,
    nll,
    report,
    within_radius,
)


def _draw(rng: np.random.Generator, cov: np.ndarray) -> np.ndarray:
    """One sample per row of ``cov [n, 3]`` from ``N(0, cov)``."""
    m = np.stack([np.stack([cov[:, 0], cov[:, 1]], -1), np.stack([cov[:, 1], cov[:, 2]], -1)], -2)
    chol = np.linalg.cholesky(m)
    return np.einsum("nij,nj->ni", chol, rng.normal(size=(len(cov), 2)))


def _random_cov(rng: np.random.Generator, n: int) -> np.ndarray:
    sa, sb = rng.uniform(0.1, 2.0, n), rng.uniform(0.1, 2.0, n)
    rho = rng.uniform(-0.8, 0.8, n)
    return np.stack([sa * sa, rho * sa * sb, sb * sb], -1)


def test_chi2_quantiles_known_values() -> None:
    assert math.isclose(chi2_2(0.5), 2 * math.log(2))
    assert math.isclose(chi2_2(0.9), 2 * math.log(10))


def test_mahalanobis_and_nll_match_torch() -> None:
    rng = np.random.default_rng(0)
    cov = _random_cov(rng, 50)
    err = rng.normal(size=(50, 2))
    m = np.stack([np.stack([cov[:, 0], cov[:, 1]], -1), np.stack([cov[:, 1], cov[:, 2]], -1)], -2)
    d2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(m), err)
    np.testing.assert_allclose(mahalanobis2(err, cov), d2, rtol=1e-9)
    ref = -torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64),
                                                  torch.from_numpy(m)).log_prob(
        torch.from_numpy(err)).numpy()
    np.testing.assert_allclose(nll(err, cov), ref, rtol=1e-9)


def test_fit_scale_recovers_the_true_factor_and_nominal_coverage() -> None:
    rng = np.random.default_rng(1)
    cov = _random_cov(rng, 20000)
    err = _draw(rng, 3.0 * cov)  # the predicted covariances are 3x too small
    assert coverage(err, cov, 0.5) < 0.3
    s = fit_scale(mahalanobis2(err, cov))
    assert 2.8 < s < 3.2
    assert abs(coverage(err, s * cov, 0.9) - 0.9) < 0.002  # the calibrated ellipse, exactly
    assert abs(coverage(err, s * cov, 0.5) - 0.5) < 0.01  # Gaussian errors: the 50 % one too


def test_fit_scales_per_step() -> None:
    rng = np.random.default_rng(2)
    cov = np.stack([_random_cov(rng, 5000) for _ in range(3)], 1)  # [n, 3 steps, 3]
    factors = [0.5, 1.0, 4.0]
    err = np.stack([_draw(rng, f * cov[:, t]) for t, f in enumerate(factors)], 1)
    got = fit_scales(err, cov)
    np.testing.assert_allclose(got, factors, rtol=0.08)


def test_within_radius_known_value_and_report() -> None:
    cov = np.array([[1.0, 0.0, 1.0], [4.0, 0.0, 1.0]])
    np.testing.assert_allclose(within_radius(cov, 0.5), [1 - math.exp(-0.125),
                                                         1 - math.exp(-0.25 / 4)])
    rng = np.random.default_rng(3)
    c = np.broadcast_to(np.array([0.09, 0.0, 0.09]), (40000, 1, 3))
    err = _draw(rng, c[:, 0])[:, None]
    rep = report(err, c)
    # isotropic sigma 0.3 m: P(|e| < 0.5) = 1 - exp(-0.25 / 0.18), observed alike
    want = 1 - math.exp(-0.25 / 0.18)
    assert abs(rep["confidence"] - want) < 1e-9
    assert abs(rep["within_radius"] - want) < 0.01
    assert abs(rep["cover50"] - 0.5) < 0.01 and abs(rep["cover90"] - 0.9) < 0.01


def test_cv_covariance_along_and_across_the_heading() -> None:
    """Agents walking along +y with along-track noise 0.4 m and across-track noise 0.1 m (per
    step k: times k): the fit finds those variances, and the covariance of an agent walking
    along +y has them on yy and xx."""
    rng = np.random.default_rng(4)
    n, k = 4000, np.arange(1, 4)
    obs = np.zeros((n, 8, 2))
    obs[..., 1] = 0.5 * np.arange(8)  # 0.5 m per step along +y
    cv = obs[:, -1:] + k[None, :, None] * np.array([0.0, 0.5])
    noise = np.stack([rng.normal(0, 0.1, (n, 3)) * k, rng.normal(0, 0.4, (n, 3)) * k], -1)
    block = fit_cv_covariance(obs, cv + noise, 3)
    np.testing.assert_allclose(block["along"], (0.4 * k) ** 2, rtol=0.1)
    np.testing.assert_allclose(block["across"], (0.1 * k) ** 2, rtol=0.1)
    np.testing.assert_allclose(block["scales"], 1.0, rtol=0.1)  # already Gaussian
    cov = cv_covariance(obs[:1], block, 3, scaled=False)
    np.testing.assert_allclose(cov[0, :, 0], block["across"])
    np.testing.assert_allclose(cov[0, :, 2], block["along"])
    np.testing.assert_allclose(cov[0, :, 1], 0.0, atol=1e-12)
    # an agent that stands gets the isotropic "still" variance
    still = cv_covariance(np.zeros((1, 8, 2)), block, 3, scaled=False)
    np.testing.assert_allclose(still[0, :, 0], block["still"])
    np.testing.assert_allclose(still[0, :, 2], block["still"])


def test_heavy_tails_the_90_ellipse_holds_and_the_50_is_conservative() -> None:
    """Errors heavier-tailed than the predicted Gaussians (Student t, 3 degrees of freedom):
    after the fit the 90 % ellipse holds exactly on the fitting points, and the 50 % ellipse
    holds more than 50 % (a factor cannot hold both; the calibration keeps the outer one)."""
    rng = np.random.default_rng(5)
    cov = _random_cov(rng, 20000)
    w = np.sqrt(3.0 / rng.chisquare(3.0, 20000))[:, None]
    err = (_draw(rng, cov) * w)[:, None]
    cal = cov[:, None] * fit_scales(err, cov[:, None])[0]
    assert abs(coverage(err, cal, 0.9) - 0.9) < 0.002
    assert coverage(err, cal, 0.5) > 0.55


def _walkers(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 8, 2]`` tracks: half walk at 1.2 m/step in random directions, half stand."""
    ang = rng.uniform(0, 2 * np.pi, n)
    speed = np.where(np.arange(n) % 2 == 0, 0.5, 0.0)
    vel = np.stack([np.cos(ang), np.sin(ang)], -1) * speed[:, None]
    return np.arange(8)[None, :, None] * vel[:, None, :]


def test_model_calibration_keeps_exact_covariances_unblended() -> None:
    """Errors drawn from the model's own (varied) covariances: adding anything only loses
    likelihood, so lambda is 0 and the scales are about 1."""
    rng = np.random.default_rng(7)
    n, steps = 6000, 2
    cov = np.stack([_random_cov(rng, n) for _ in range(steps)], 1)
    err = np.stack([_draw(rng, cov[:, t]) for t in range(steps)], 1)
    block = fit_model_calibration(err, cov, _walkers(rng, n))
    assert block["lambda"] == 0.0
    np.testing.assert_allclose(block["scales"], 1.0, atol=0.08)
    np.testing.assert_allclose(model_covariance(cov, _walkers(rng, n), block),
                               apply_scales(cov, block["scales"]))


def test_model_calibration_blends_in_the_heading_frame_covariance_of_overconfident_models(
        ) -> None:
    """A model that says 1 cm for everyone while the errors are 0.3 m along the heading and
    0.1 m across it: the blend takes the heading-frame covariance (lambda > 0), which fits far
    better than any rescaling of the model's own, and the served covariance of an agent walking
    along +x is elongated along x."""
    rng = np.random.default_rng(8)
    n = 6000
    obs = _walkers(rng, n)
    moving = np.arange(n) % 2 == 0
    vel = obs[:, -1] - obs[:, -2]
    unit = np.where(moving[:, None], vel / np.maximum(np.linalg.norm(vel, axis=-1,
                                                                     keepdims=True), 1e-9), 0)
    normal = np.stack([-unit[:, 1], unit[:, 0]], -1)
    a, c = rng.normal(0, 0.3, n), rng.normal(0, 0.1, n)
    err = (a[:, None] * unit + c[:, None] * normal)[:, None]
    err[~moving, 0] = rng.normal(0, 0.05, (int((~moving).sum()), 2))
    cov = np.tile([1e-4, 0.0, 1e-4], (n, 1, 1))
    block = fit_model_calibration(err, cov, obs)
    assert block["lambda"] > 0
    scaled_only = apply_scales(cov, [float(np.quantile(mahalanobis2(err, cov), 0.9)
                                           / chi2_2(0.9))])
    served = model_covariance(cov, obs, block)
    assert nll(err, served).mean() < nll(err, scaled_only).mean() - 1.0
    assert abs(coverage(err, served, 0.9) - 0.9) < 0.01
    east = np.zeros((1, 8, 2))
    east[0, :, 0] = 0.5 * np.arange(8)
    xx, xy, yy = model_covariance(cov[:1], east, block)[0, 0]
    assert xx > 4 * yy and abs(xy) < 1e-9


def test_calibration_block_reads_both_manifest_forms() -> None:
    assert calibration_block(None) is None and calibration_block({}) is None
    old = calibration_block({"model_scales": [2.0, 3.0], "cv": {}})
    assert old == {"lambda": 0.0, "scales": [2.0, 3.0]}
    cov = np.full((1, 2, 3), [0.01, 0.0, 0.02])
    np.testing.assert_allclose(model_covariance(cov, np.zeros((1, 8, 2)), old)[0, 1],
                               [0.03, 0.0, 0.06])
    new = {"lambda": 1.0, "along": [1.0], "across": [1.0], "still": [1.0], "scales": [1.0]}
    assert calibration_block({"model": new, "model_scales": [5.0]}) is new
    np.testing.assert_allclose(model_covariance(np.full((1, 1, 3), [1e-6, 0, 1e-6]), None, None),
                               [[[1e-4, 0, 1e-4]]])  # no block: the variance floor only
