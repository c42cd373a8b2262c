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
    heading,
    heading_moments,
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


def _on_the_boundary(q: float) -> float:
    """An ``x`` with ``x * x == q`` exactly in float64 (searched from ``sqrt(q)`` a few ulps
    either way), so that the error ``(x, 0)`` under the identity covariance has the squared
    Mahalanobis distance ``q`` itself."""
    x = math.sqrt(q)
    for _ in range(8):
        for cand in (x, np.nextafter(x, 0.0), np.nextafter(x, 4.0)):
            if float(cand) * float(cand) == q:
                return float(cand)
        x = float(np.nextafter(x, 0.0))
    raise AssertionError(f"no float64 square root of {q!r} found")


def test_points_on_the_ellipse_or_the_radius_count_as_inside() -> None:
    """The ``p`` ellipse is ``{e : e^T S^-1 e <= q(p)}`` (closed) and the confidence is the
    share within ``radius`` (``|e| <= r``): a point exactly on either boundary is inside."""
    eye = np.array([[1.0, 0.0, 1.0]])
    x = _on_the_boundary(chi2_2(0.5))
    err = np.array([[x, 0.0]])
    assert mahalanobis2(err, eye)[0] == chi2_2(0.5)
    assert coverage(err, eye, 0.5) == 1.0
    assert coverage(np.array([[float(np.nextafter(x, 4.0)), 0.0]]), eye, 0.5) == 0.0
    rep = report(np.array([[[0.5, 0.0]], [[0.0, -0.5]], [[0.6, 0.0]]]),
                 np.tile([0.01, 0.0, 0.01], (3, 1, 1)))
    assert rep["within_radius"] == 2 / 3


def test_fit_scale_known_values_float32_empty_and_zero_distances() -> None:
    """The quantile in float64 of float32 distances (1.9 exactly between 1 and 2, not float32's
    1.8999999), 1 without points, and a small scale kept (only zero distances are floored)."""
    np.testing.assert_allclose(fit_scale(np.array([1.0, 2.0], np.float32)), 1.9 / chi2_2(0.9),
                               rtol=1e-15)
    assert fit_scale(np.zeros(0)) == 1.0 and fit_scales(np.zeros((0, 2, 2)),
                                                       np.zeros((0, 2, 3))) == [1.0, 1.0]
    np.testing.assert_allclose(fit_scale(np.full(10, 0.04)), 0.04 / chi2_2(0.9), rtol=1e-12)
    assert fit_scale(np.zeros(5)) == 1e-12 / chi2_2(0.9)


def test_apply_scales_keeps_the_dtype_and_floors_after_scaling() -> None:
    cov = np.array([[[1e-5, 2e-6, 3e-3], [0.5, 0.1, 0.25]]], np.float32)  # [1, 2 steps, 3]
    out = apply_scales(cov, [10.0, 2.0])
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[[1e-4, 2e-5, 3e-2], [1.0, 0.2, 0.5]]], rtol=1e-6)
    np.testing.assert_allclose(cov[0, 0], [1e-5, 2e-6, 3e-3], rtol=1e-6)  # input unchanged


def test_heading_known_values() -> None:
    """The last per-step displacement's direction, away from the origin (a track starting at
    (10, 5)); exactly ``MIN_HEADING_M`` a step has no heading, a little more has one."""
    obs = np.full((4, 3, 2), np.nan)
    obs[0, :] = [[10.6, 4.2], [10.3, 4.6], [10.0, 5.0]]  # (-0.3, 0.4) m a step
    obs[1, 1:] = [[10.0, 5.0], [10.0, 5.0]]  # stands
    obs[2, 1:] = [[0.0, 0.0], [0.01, 0.0]]  # exactly MIN_HEADING_M
    obs[3, 1:] = [[0.0, 0.0], [0.0, -0.0125]]
    cos, sin, moving = heading(obs)
    np.testing.assert_allclose(cos, [-0.6, 1.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sin, [0.8, 0.0, 0.0, -1.0], atol=1e-12)
    assert moving.tolist() == [True, False, False, True]


def test_heading_moments_known_values_and_empty_groups() -> None:
    """One agent heading (0.6, 0.8) with errors (1, 2) then (0, 1): along 2.2 then 0.8, across
    0.4 then 0.6; one standing agent with errors (0.3, 0.4) then (1, 0): per axis 0.125 then
    0.5. A group with no agent gets 1.0 per step."""
    obs = np.zeros((2, 2, 2))
    obs[0, 1] = [0.6, 0.8]
    err = np.array([[[1.0, 2.0], [0.0, 1.0]], [[0.3, 0.4], [1.0, 0.0]]])
    m = heading_moments(obs, err)
    np.testing.assert_allclose(m["along"], [2.2 ** 2, 0.8 ** 2])
    np.testing.assert_allclose(m["across"], [0.4 ** 2, 0.6 ** 2])
    np.testing.assert_allclose(m["still"], [0.125, 0.5])
    assert set(m) == {"along", "across", "still"}
    still_only = heading_moments(obs[1:], err[1:])
    assert still_only["along"] == [1.0, 1.0] and still_only["across"] == [1.0, 1.0]
    np.testing.assert_allclose(still_only["still"], [0.125, 0.5])
    moving_only = heading_moments(obs[:1], err[:1])
    assert moving_only["still"] == [1.0, 1.0]
    np.testing.assert_allclose(moving_only["along"], [2.2 ** 2, 0.8 ** 2])


def test_fit_cv_covariance_block_and_scales_of_millimetre_errors() -> None:
    """The manifest block has exactly its four keys; the scales are fitted to the covariance
    before the variance floor (errors of 3 mm a step are Gaussian at scale 1, although the
    served variances are then raised to the 1 cm floor)."""
    rng = np.random.default_rng(11)
    n = 4000
    obs = np.zeros((n, 8, 2))
    obs[..., 0] = 0.5 * np.arange(8)
    cv = obs[:, -1:] + np.arange(1, 3)[None, :, None] * np.array([0.5, 0.0])
    gt = cv + rng.normal(0, 0.003, (n, 2, 2))
    block = fit_cv_covariance(obs, gt, 2)
    assert set(block) == {"along", "across", "still", "scales"}
    np.testing.assert_allclose(block["scales"], 1.0, rtol=0.1)
    np.testing.assert_allclose(block["along"], 0.003 ** 2, rtol=0.1)


def test_cv_covariance_applies_the_scales_by_default() -> None:
    obs = np.zeros((1, 8, 2))
    obs[0, :, 1] = 0.5 * np.arange(8)  # along +y
    block = {"along": [0.04, 0.09], "across": [0.01, 0.02], "still": [0.5, 0.5],
             "scales": [2.0, 3.0]}
    np.testing.assert_allclose(cv_covariance(obs, block, 2),
                               [[[0.02, 0.0, 0.08], [0.06, 0.0, 0.27]]], atol=1e-15)
    np.testing.assert_allclose(cv_covariance(obs, block, 2, scaled=False),
                               [[[0.01, 0.0, 0.04], [0.02, 0.0, 0.09]]], atol=1e-15)


def test_model_covariance_blends_per_step_and_floors_after_scaling() -> None:
    """``scales_t * (cov + lambda * B)`` with ``B`` the heading-frame covariance of the block
    (here below the variance floor: it is floored only after the blend and the scales), for
    two future steps."""
    obs = np.zeros((1, 8, 2))
    obs[0, :, 0] = 0.5 * np.arange(8)  # along +x
    block = {"lambda": 2.0, "along": [2e-6, 4e-6], "across": [5e-7, 1e-6], "still": [1.0, 1.0],
             "scales": [100.0, 10.0]}
    cov = np.array([[[1e-6, 0.0, 1e-6], [0.0, 0.0, 0.0]]])
    np.testing.assert_allclose(model_covariance(cov, obs, block),
                               [[[5e-4, 0.0, 2e-4], [1e-4, 0.0, 1e-4]]], rtol=1e-12)


def test_model_calibration_scales_a_too_confident_model_of_the_right_shape() -> None:
    """Errors drawn from 9 times the model's covariances (shapes right, all 3x too sure): the
    per-step scales alone fix that (about 9), so nothing is blended in; three future steps.
    The block's val NLL is that of the served covariances on the same errors."""
    rng = np.random.default_rng(12)
    n, steps = 6000, 3
    cov = np.stack([_random_cov(rng, n) for _ in range(steps)], 1)
    err = np.stack([_draw(rng, 9.0 * cov[:, t]) for t in range(steps)], 1)
    obs = _walkers(rng, n)
    block = fit_model_calibration(err, cov, obs)
    assert block["lambda"] == 0.0
    np.testing.assert_allclose(block["scales"], 9.0, rtol=0.08)
    served = model_covariance(cov, obs, block)
    assert block["val_nll"] == float(nll(err, served).mean())


def test_model_calibration_val_nll_is_the_served_covariances_nll() -> None:
    """A blended fit (lambda > 0) with three future steps: the block's val NLL is what
    :func:`model_covariance` serves on the same val errors, and errors of zero (nothing to
    blend in: every lambda gives the same covariances) keep lambda 0."""
    rng = np.random.default_rng(13)
    n, steps = 3000, 3
    obs = _walkers(rng, n)
    err = rng.normal(0, 0.2, (n, steps, 2))
    cov = np.tile([1e-4, 0.0, 1e-4], (n, steps, 1))
    block = fit_model_calibration(err, cov, obs)
    assert block["lambda"] > 0
    served = model_covariance(cov, obs, block)
    np.testing.assert_allclose(block["val_nll"], nll(err, served).mean(), rtol=1e-12)
    assert fit_model_calibration(np.zeros((n, steps, 2)), cov, obs)["lambda"] == 0.0


def test_within_radius_uses_the_determinant_with_the_correlation() -> None:
    cov = np.array([[1.0, 0.6, 1.0], [4.0, -1.0, 1.0]])  # det 0.64 and 3
    want = [1 - math.exp(-0.25 / 1.6), 1 - math.exp(-0.25 / (2 * math.sqrt(3)))]
    np.testing.assert_allclose(within_radius(cov, 0.5), want)


def test_report_keys_and_nll() -> None:
    rng = np.random.default_rng(14)
    cov = _random_cov(rng, 50)[:, None]
    err = rng.normal(size=(50, 1, 2))
    rep = report(err, cov)
    assert set(rep) == {"cover50", "cover90", "nll", "confidence", "within_radius"}
    assert rep["nll"] == float(nll(err, cov).mean())


def test_model_calibration_scales_hold_the_90_ellipse_of_the_unfloored_blend() -> None:
    """The fitted ``scales_t`` hold the 90 % ellipse of ``scales_t * (cov + lambda * B)`` with
    ``B`` the heading-frame covariance itself (what :func:`model_covariance` serves), also where
    ``B`` is below the variance floor: walkers along +x with 10 cm errors along the heading
    and 1 mm across it (``B = diag(mean ex^2, mean ey^2)``, the across part 1e-6 m^2)."""
    rng = np.random.default_rng(15)
    n, steps = 4000, 2
    obs = np.zeros((n, 8, 2))
    obs[..., 0] = 0.5 * np.arange(8)
    k = np.arange(1, steps + 1)
    err = np.stack([rng.normal(0, 0.1, (n, steps)) * k, rng.normal(0, 0.001, (n, steps))], -1)
    cov = np.tile([1e-8, 0.0, 1e-8], (n, steps, 1))
    block = fit_model_calibration(err, cov, obs)
    assert block["lambda"] > 0
    b = np.stack([(err[..., 0] ** 2).mean(0), np.zeros(steps), (err[..., 1] ** 2).mean(0)], -1)
    assert b[0, 2] < 1e-4  # below the floor
    blend = cov + block["lambda"] * b
    for t in range(steps):
        assert abs(coverage(err[:, t], block["scales"][t] * blend[:, t], 0.9) - 0.9) < 0.002
