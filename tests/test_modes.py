"""The mode head (ssp.models.ssp.modes), its predictor and the multimodal scores: the plain
forward unchanged to the bit, forward_modes against an eager numpy reference, batches that mix
windows with and without modes against each window alone, and the scores on known values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssp.contracts.predictor import WindowInput
from ssp.core.geometry import Window
from ssp.core.mixture import CV_FACTORS, cv_modes, fit_cv_mixture
from ssp.evaluation import multimodal as mm
from ssp.models.ssp.modes import ModesConfig, ModesNet
from ssp.models.ssp.modes_predictor import ModesPredictor
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet
from ssp.models.ssp.train_modes import initialise, mode_loss, validate_rows

CFG = NetConfig(variant="i3", enc_channels=4, dec_channels=4, nl_channels=4, head_channels=4)
RCFG = ReadoutConfig(context_channels=2, patch=3, hidden=16)


def build(seed: int = 0, components: int = 5, rank: int = 3) -> ModesNet:
    torch.manual_seed(seed)
    net = ModesNet(CFG, RCFG, ModesConfig(components=components, rank=rank))
    with torch.no_grad():  # a read-out that is not constant velocity, a head that is not zero
        net.agent_head.mlp[4].weight.normal_(0.0, 0.05)
        for p in net.mode_head.parameters():
            p.normal_(0.0, 0.3)
    return net.eval()


def inputs(seed: int = 1, n: int = 7) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    occ = (torch.rand(2, 8, 256, 256, generator=g) > 0.99).float()
    sem = torch.zeros(2, 5, 256, 256)
    start = torch.rand(2, n, 1, 2, generator=g) * 150 + 50
    vel = torch.randn(2, n, 1, 2, generator=g) * 3
    tracks = start + vel * torch.arange(8, dtype=torch.float32).view(1, 1, -1, 1)
    tracks[:, 0, :5] = float("nan")  # a short history
    return occ, sem, tracks


def test_forward_is_the_readouts_to_the_bit() -> None:
    net = build()
    ref = ReadoutNet(CFG, RCFG)
    ref.load_state_dict({k: v for k, v in net.state_dict().items() if k in ref.state_dict()})
    args = inputs()
    with torch.inference_mode():
        a = torch.jit.script(ref.eval())(*args)
        b = torch.jit.script(net)(*args)
        c = torch.jit.script(net).forward_modes(*args, 3, 1.0, torch.ones(12))
    for x, y, z in zip(a, b, c[:2], strict=True):
        assert torch.equal(x, y) and torch.equal(x, z)


def _reference(net: ModesNet, args: tuple[torch.Tensor, ...], k: int, temp: float,
               scales: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """forward_modes recomputed from the eager components, in float64 numpy."""
    head = net.agent_head
    with torch.no_grad():
        h, last, speed, cos, sin = head.hidden(net.features(args[0], args[1]), args[2])
        _, mx, my = head.local_out(h, speed)
        logits, mean, la, lc = net.mode_head.components(h, mx, my)
    lg = logits.double().numpy() / temp
    p = np.exp(lg - lg.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    order = np.argsort(-p, axis=-1, kind="stable")[..., :k]
    prob = np.take_along_axis(p, order, -1)
    prob /= prob.sum(-1, keepdims=True)
    mean = np.take_along_axis(mean.double().numpy(), order[..., None, None], 2)
    sa2 = np.exp(2 * np.take_along_axis(la.double().numpy(), order[..., None], 2)) * scales
    sc2 = np.exp(2 * np.take_along_axis(lc.double().numpy(), order[..., None], 2)) * scales
    c = cos.double().numpy()[:, :, None, None]
    s = sin.double().numpy()[:, :, None, None]
    px = head.px_m
    wx = last.double().numpy()[:, :, None, None, 0] + (c * mean[..., 0] - s * mean[..., 1]) / px
    wy = last.double().numpy()[:, :, None, None, 1] + (s * mean[..., 0] + c * mean[..., 1]) / px
    xx = np.maximum(c * c * sa2 + s * s * sc2, 1e-4)  # m^2, floored
    xy = c * s * (sa2 - sc2)
    yy = np.maximum(s * s * sa2 + c * c * sc2, 1e-4)
    return prob, np.stack([wx, wy], -1), np.stack([xx, xy, yy], -1)


@pytest.mark.parametrize("k", [1, 3, 5])
def test_forward_modes_against_the_eager_reference(k: int) -> None:
    net = build()
    args = inputs()
    scales = np.linspace(0.5, 2.0, 12)
    with torch.inference_mode():
        _, _, prob, pos, cov = torch.jit.script(net).forward_modes(
            *args, k, 1.7, torch.tensor(scales, dtype=torch.float32))
    rp, rpos, rcov = _reference(net, args, k, 1.7, scales)
    assert prob.shape == (2, 7, k) and pos.shape == (2, 7, k, 12, 2)
    np.testing.assert_allclose(prob.numpy(), rp, rtol=1e-5, atol=1e-6)
    assert (np.diff(prob.numpy(), axis=-1) <= 1e-7).all()  # most probable first
    np.testing.assert_allclose(pos.numpy(), rpos, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(cov.numpy(), rcov, rtol=1e-4, atol=1e-6)


def _manifest(components: int) -> dict:
    from ssp.core.geometry import RasterSpec

    return {"name": "m", "version": "t", "kind": "ssp", "readout": "agent", "variant": "i3",
            "obs_steps": 8, "pred_steps": 12, "step_s": 0.4, "raster": RasterSpec().to_dict(),
            "uses_semantics": False,
            "calibration": {"model_scales": [1.0] * 12, "cv": {
                "along": [0.01] * 12, "across": [0.01] * 12, "still": [0.01] * 12,
                "scales": [1.0] * 12}},
            "modes": {"components": components, "calibration": {
                "temperature": 1.3, "scales": [1.5] * 12,
                "temperatures": [1.0 + 0.2 * k for k in range(components)]}}}


def _items(modes: list[int]) -> list[WindowInput]:
    rng = np.random.default_rng(0)
    out = []
    for i, k in enumerate(modes):
        n = 3 + 2 * i
        start = rng.uniform(5, 20, (n, 1, 2))
        tracks = start + rng.normal(0, 0.3, (n, 1, 2)) * np.arange(8)[None, :, None]
        out.append(WindowInput(Window(0.0, 0.0), tracks, modes=k))
    return out


def test_predictor_mixed_batches_equal_each_window_alone() -> None:
    pred = ModesPredictor(torch.jit.script(build(components=6)), _manifest(6))
    assert pred.max_modes == 6
    items = _items([0, 4, 2, 0])
    together = pred.predict(items).windows
    for it, got in zip(items, together, strict=True):
        alone = pred.predict([it]).windows[0]  # another batch shape: float32 rounding apart
        np.testing.assert_allclose(got.positions_m, alone.positions_m, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.covariance_m2, alone.covariance_m2, rtol=1e-4, atol=1e-6)
        if it.modes == 0:
            assert got.modes is None and alone.modes is None
            continue
        assert got.modes is not None and alone.modes is not None
        assert got.modes.probability.shape == (len(it.tracks_m), it.modes)
        np.testing.assert_allclose(got.modes.probability.sum(-1), 1.0, atol=1e-6)
        np.testing.assert_allclose(got.modes.probability, alone.modes.probability, atol=1e-6)
        np.testing.assert_allclose(got.modes.positions_m, alone.modes.positions_m, atol=1e-5)
        np.testing.assert_allclose(got.modes.covariance_m2, alone.modes.covariance_m2,
                                   rtol=1e-4, atol=1e-5)
    plain = ReadoutNet(CFG, RCFG)  # a batch without modes is the read-out's, to the bit
    plain.load_state_dict({k: v for k, v in build(components=6).state_dict().items()
                           if k in plain.state_dict()})
    from ssp.models.ssp.predictor import ReadoutPredictor

    base = ReadoutPredictor(torch.jit.script(plain.eval()), _manifest(6))
    for a, b in zip(pred.predict([items[0], items[3]]).windows,
                    base.predict([items[0], items[3]]).windows, strict=True):
        np.testing.assert_array_equal(a.positions_m, b.positions_m)
        np.testing.assert_array_equal(a.covariance_m2, b.covariance_m2)
        np.testing.assert_array_equal(a.confidence, b.confidence)


def test_retemper_is_the_smaller_k_at_its_own_temperature() -> None:
    logits = np.array([[2.0, 1.0, 0.5, -1.0], [0.0, 0.3, -0.2, 0.1]])

    def soft(t: float, k: int) -> np.ndarray:
        lg = np.sort(logits, -1)[:, ::-1][:, :k] / t
        e = np.exp(lg - lg.max(-1, keepdims=True))
        return e / e.sum(-1, keepdims=True)

    np.testing.assert_allclose(mm.retemper(soft(1.7, 4), 1.7, 0.6, 2), soft(0.6, 2))
    np.testing.assert_allclose(mm.retemper(soft(1.0, 4), 1.0, 1.0, 4), soft(1.0, 4))


def test_cv_modes_and_the_fitted_scale_mixture() -> None:
    rng = np.random.default_rng(0)
    n = 4000
    obs = np.cumsum(np.full((n, 8, 2), [0.4, 0.0]), 1)
    block = {"along": [0.01] * 12, "across": [0.01] * 12, "still": [0.01] * 12,
             "scales": [1.0] * 12}
    wide = rng.random(n) < 0.3  # 30 % of the errors 4x the variance (factor 4 = 2^2)
    err = rng.normal(0, 0.1, (n, 12, 2)) * np.where(wide, 2.0, 0.5)[:, None, None]
    from ssp.core.baselines import constant_velocity

    gt = constant_velocity(obs, 12) + err
    fit = fit_cv_mixture(obs, gt, block, 12)
    w, f = np.asarray(fit["weights"]), np.asarray(fit["factors"])
    assert abs(w.sum() - 1) < 1e-9 and len(f) == len(CV_FACTORS)
    assert abs(w[f > 1.5].sum() - 0.3) < 0.05  # the wide share, recovered
    pos = np.zeros((2, 12, 2))
    cov = np.tile([1.0, 0.0, 1.0], (2, 12, 1))
    prob, mpos, mcov = cv_modes(pos, cov, fit, 3)
    assert prob.shape == (2, 3) and np.allclose(prob.sum(1), 1.0)
    assert (np.diff(prob[0]) <= 0).all() and (mpos == 0).all()
    np.testing.assert_allclose(mcov[0, :, 0, 0], f[np.argsort(-w, kind="stable")[:3]])


def test_scores_on_known_values() -> None:
    gt = np.zeros((2, 12, 2))
    pos = np.zeros((2, 3, 12, 2))
    pos[:, 0, :, 0] = 1.0  # mode 0: 1 m off at every step
    pos[:, 1, :, 1] = 0.5  # mode 1: 0.5 m off
    pos[1, 2] = 0.0  # agent 1, mode 2: exact
    pos[0, 2, :, 0] = 3.0
    prob = np.array([[0.5, 0.3, 0.2], [0.6, 0.3, 0.1]])
    ade1, fde1 = mm.best_of(pos, gt, 1)
    np.testing.assert_allclose(ade1, [1.0, 1.0])
    ade3, _ = mm.best_of(pos, gt, 3)
    np.testing.assert_allclose(ade3, [0.5, 0.0])
    np.testing.assert_allclose(mm.brier_fde(prob, pos, gt, 3),
                               [0.5 + (1 - 0.3) ** 2, 0.0 + (1 - 0.1) ** 2])
    closest = mm.closest_mode(pos, gt, 3)
    assert list(closest) == [1, 2]
    ece, rows = mm.top_mode_ece(prob, closest, 3)
    assert ece == pytest.approx(0.55) and sum(r["n"] for r in rows) == 2  # |0-0.5|, |0-0.6|
    cov = np.tile([0.04, 0.0, 0.04], (2, 3, 12, 1))
    one = mm.mixture_nll(np.ones((2, 1)), pos[:, 1:2], cov[:, 1:2], gt)
    expect = 0.5 * 0.25 / 0.04 + 0.5 * math.log(0.04 ** 2) + math.log(2 * math.pi)
    np.testing.assert_allclose(one, expect)
    p = np.array([[0.7, 0.2, 0.1]])
    lg = np.log(p) / 2.0
    np.testing.assert_allclose(mm.temper(p, 2.0), np.exp(lg) / np.exp(lg).sum())


def test_hdr_of_one_gaussian_is_its_ellipse() -> None:
    rng = np.random.default_rng(0)
    a = 400
    cov = np.tile([0.09, 0.03, 0.04], (a, 1, 12, 1))
    pos = rng.normal(0, 1, (a, 1, 12, 2))
    gt = pos[:, 0] + rng.normal(0, 0.25, (a, 12, 2))
    u = mm.hdr_levels(np.ones((a, 1)), pos, cov, gt, samples=512)
    from ssp.core.calibration import mahalanobis2

    exact = 1.0 - np.exp(-mahalanobis2(gt - pos[:, 0], cov[:, 0]) / 2)  # chi2_2 cdf
    assert np.abs(u - exact).mean() < 0.02 and np.abs(u - exact).max() < 0.12  # 512 draws
    cal = mm.hdr_levels(np.ones((a, 1)), pos, cov, pos[:, 0] + rng.multivariate_normal(
        [0, 0], [[0.09, 0.03], [0.03, 0.04]], (a, 12)), samples=256)
    assert np.abs(np.array(mm.hdr_coverage(cal)) - np.array(mm.LEVELS)).max() < 0.03


def test_training_step_and_init_on_synthetic_rows() -> None:
    torch.manual_seed(0)
    a = 600
    turn = (torch.randint(0, 3, (a, 1, 1)) - 1).float()
    mean = torch.cumsum(torch.full((a, 12, 2), 0.4) * torch.tensor([1.0, 0.0]), 1)
    steps = torch.arange(1, 13, dtype=torch.float32).view(1, 12, 1)
    gt = mean + turn * steps * torch.tensor([0.0, 0.1])
    rows = {"h": torch.relu(torch.randn(a, 16)), "mean": mean, "gt": gt,
            "scored": torch.ones(a, dtype=torch.bool)}
    from ssp.models.ssp.modes import ModeHead

    head = ModeHead(16, ModesConfig(components=4, rank=2), 12)
    initialise(head, rows, 0)
    val = validate_rows(head, rows)
    assert val["ade"] < 0.01  # three futures, four k-means components: all spanned
    loss, parts = mode_loss(head, rows, 0.1, 1.0)
    loss.backward()
    assert head.proj.weight.grad is not None and math.isfinite(loss.item())
    assert parts["wta"] < 0.1  # the winners exact: only the relaxed share (WTA_EPS) is left
