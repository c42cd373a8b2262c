"""Scores of K weighted modes per agent, and their calibration (torch, float64; metres).

A *mode set* of ``A`` agents is ``prob [A, K]`` (summing to 1, most probable first), ``pos [A, K,
T, 2]`` and ``cov [A, K, T, 3]`` (``(xx, xy, yy)`` m^2): per agent and step a mixture of ``K``
2-D Gaussians. The ground truth is ``gt [A, T, 2]``.

* :func:`best_of`: minADE_k / minFDE_k over the ``k`` most probable modes (the minimum over one
  agent's modes, averaged over agents: the field's best-of-k).
* :func:`brier_fde`: Argoverse 2's brier-minFDE_k, ``minFDE_k + (1 - p)^2`` with ``p`` the
  probability (renormalised over the ``k``) of the mode with the smallest FDE.
* :func:`mixture_nll`: negative log-likelihood of the truth per point (nats).
* :func:`hdr_levels`: per point, the probability mass of the mixture denser than at the truth,
  ``u = P(f(X) > f(gt))``, estimated from ``samples`` draws of the mixture (fixed seed): the
  truth is in the highest-density region of level ``p`` exactly when ``u <= p``, so
  :func:`hdr_coverage` at ``p`` is the share of points with ``u <= p`` (``p`` when calibrated).
* :func:`top_mode_ece`: expected calibration error of the top mode's probability against how
  often it is the closest mode (smallest ADE) among the ``k``, 10 equal-width bins.
* :func:`fit_mode_calibration`: on val, a temperature of the logits for every ``K`` (the lowest
  top-mode ECE of the ``K`` most probable modes, :data:`TEMPERATURES`; :func:`retemper` gives a
  smaller ``K``'s probabilities from a larger one's) and per-step variance factors
  (:data:`SCALE_GRID`, the factor whose HDR coverage is closest to the levels 0.1 .. 0.9 on
  average, on a fixed subset of :data:`FIT_AGENTS` val agents with :data:`FIT_SAMPLES` draws
  per point).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

LEVELS = tuple(round(0.1 * i, 1) for i in range(1, 10))
TEMPERATURES = tuple(float(t) for t in np.round(np.exp(np.linspace(np.log(0.3), np.log(4.0),
                                                                   27)), 4))
SCALE_GRID = tuple(float(s) for s in np.round(np.exp(np.linspace(np.log(0.0625), np.log(8.0),
                                                                 22)), 4))
HDR_SAMPLES = 256
FIT_AGENTS, FIT_SAMPLES = 2000, 128  # the scale fit's val subset and draws per point
ECE_BINS = 10
MISS_M = (1.0, 2.0)
REPORT_K = (1, 5, 6, 20)


def _t(a: Any) -> Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def distances(pos: Tensor, gt: Tensor) -> Tensor:
    """``[A, K, T]`` L2 distances of every mode's positions to the truth."""
    return torch.linalg.vector_norm(pos - gt.unsqueeze(1), dim=-1)


def best_of(pos: Any, gt: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per agent ``(minADE_k, minFDE_k)`` over the first ``k`` modes ``[A]``."""
    d = distances(_t(pos)[:, :k], _t(gt))
    return d.mean(-1).min(-1).values.numpy(), d[..., -1].min(-1).values.numpy()


def brier_fde(prob: Any, pos: Any, gt: Any, k: int = 6) -> np.ndarray:
    """Per agent brier-minFDE_k ``[A]`` (module docstring)."""
    p = _t(prob)[:, :k]
    p = p / p.sum(-1, keepdim=True)
    fde = distances(_t(pos)[:, :k], _t(gt))[..., -1]
    best = fde.argmin(-1, keepdim=True)
    return (fde.gather(1, best).squeeze(1) + (1.0 - p.gather(1, best).squeeze(1)) ** 2).numpy()


def _logpdf(x: Tensor, pos: Tensor, cov: Tensor) -> Tensor:
    """``log N(x; pos, cov)`` with ``x [.., 2]`` broadcast against ``pos [.., 2]``."""
    xx, xy, yy = cov[..., 0], cov[..., 1], cov[..., 2]
    det = (xx * yy - xy * xy).clamp(min=1e-18)
    e = x - pos
    ex, ey = e[..., 0], e[..., 1]
    maha = (yy * ex * ex - 2.0 * xy * ex * ey + xx * ey * ey) / det
    return -0.5 * maha - 0.5 * torch.log(det) - math.log(2.0 * math.pi)


def mixture_logpdf(x: Tensor, prob: Tensor, pos: Tensor, cov: Tensor) -> Tensor:
    """``log f(x)`` of the per-step mixtures: ``x [A, T, S, 2]`` points, ``prob [A, K]``,
    ``pos [A, K, T, 2]``, ``cov [A, K, T, 3]`` -> ``[A, T, S]``."""
    lp = _logpdf(x.unsqueeze(1), pos.unsqueeze(3), cov.unsqueeze(3))  # [A, K, T, S]
    logw = torch.log(prob.clamp(min=1e-300)).view(prob.shape[0], prob.shape[1], 1, 1)
    return torch.logsumexp(lp + logw, dim=1)


def mixture_nll(prob: Any, pos: Any, cov: Any, gt: Any) -> np.ndarray:
    """``[A, T]`` nats: ``-log f(gt)`` per agent and step."""
    return -mixture_logpdf(_t(gt).unsqueeze(2), _t(prob), _t(pos), _t(cov)).squeeze(2).numpy()


def sample_mixture(prob: Tensor, pos: Tensor, cov: Tensor, n: int, gen: torch.Generator
                   ) -> Tensor:
    """``[A, T, n, 2]`` draws of each agent's per-step mixture."""
    a, t = pos.shape[0], pos.shape[2]
    comp = torch.multinomial(prob, t * n, replacement=True, generator=gen).view(a, t, n)
    mu = pos.permute(0, 2, 1, 3).gather(2, comp.unsqueeze(-1).expand(a, t, n, 2))
    c = cov.permute(0, 2, 1, 3).gather(2, comp.unsqueeze(-1).expand(a, t, n, 3))
    l11 = c[..., 0].clamp(min=1e-18).sqrt()
    l21 = c[..., 1] / l11
    l22 = (c[..., 2] - l21 * l21).clamp(min=1e-18).sqrt()
    z = torch.randn(a, t, n, 2, generator=gen, dtype=pos.dtype)
    return mu + torch.stack([l11 * z[..., 0], l21 * z[..., 0] + l22 * z[..., 1]], -1)


def hdr_levels(prob: Any, pos: Any, cov: Any, gt: Any, samples: int = HDR_SAMPLES,
               seed: int = 0, chunk: int = 256) -> np.ndarray:
    """``[A, T]``: ``u = P(f(X) > f(gt))`` per point (module docstring)."""
    p, m, c, g = _t(prob), _t(pos), _t(cov), _t(gt)
    gen = torch.Generator().manual_seed(seed)
    out = []
    for i in range(0, len(p), chunk):
        sl = slice(i, i + chunk)
        x = sample_mixture(p[sl], m[sl], c[sl], samples, gen)
        f_x = mixture_logpdf(x, p[sl], m[sl], c[sl])  # [a, T, S]
        f_g = mixture_logpdf(g[sl].unsqueeze(2), p[sl], m[sl], c[sl])  # [a, T, 1]
        out.append((f_x > f_g).double().mean(-1))
    return torch.cat(out).numpy()


def hdr_coverage(u: np.ndarray, levels: tuple[float, ...] = LEVELS) -> list[float]:
    """Share of the points inside the HDR of each level (:func:`hdr_levels`' ``u <= p``)."""
    return [float((u <= p).mean()) for p in levels]


def closest_mode(pos: Any, gt: Any, k: int) -> np.ndarray:
    """``[A]`` index of the mode (among the first ``k``) with the smallest ADE."""
    return distances(_t(pos)[:, :k], _t(gt)).mean(-1).argmin(-1).numpy()


def top_mode_ece(prob: np.ndarray, closest: np.ndarray, k: int, bins: int = ECE_BINS
                 ) -> tuple[float, list[dict[str, float]]]:
    """ECE of the top mode's probability (renormalised over the first ``k``) against
    ``closest == 0``; also the reliability rows ``{"lo", "hi", "n", "confidence",
    "accuracy"}`` of the non-empty bins."""
    p = prob[:, :k] / prob[:, :k].sum(-1, keepdims=True)
    conf, hit = p[:, 0], (closest == 0).astype(np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(conf, edges[1:-1]), 0, bins - 1)
    ece, rows = 0.0, []
    for b in range(bins):
        mine = which == b
        if not mine.any():
            continue
        c, a = float(conf[mine].mean()), float(hit[mine].mean())
        ece += mine.mean() * abs(a - c)
        rows.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "n": int(mine.sum()),
                     "confidence": c, "accuracy": a})
    return float(ece), rows


def temper(prob: np.ndarray, temperature: float) -> np.ndarray:
    """``softmax(log(prob) / temperature)`` over the modes: the probabilities a temperature
    gives when ``prob`` are all ``M`` components' (what ``forward_modes`` computes)."""
    lg = np.log(np.maximum(prob, 1e-300)) / temperature
    lg -= lg.max(-1, keepdims=True)
    e = np.exp(lg)
    return e / e.sum(-1, keepdims=True)


def retemper(prob: np.ndarray, t_from: float, t_to: float, k: int) -> np.ndarray:
    """The first ``k`` of probabilities ``prob [.., K]`` made with temperature ``t_from`` as
    temperature ``t_to`` makes them, renormalised over the ``k`` (``softmax(log p t_from /
    t_to)``: the logits' constant cancels)."""
    lg = np.log(np.maximum(prob[..., :k], 1e-300)) * (t_from / t_to)
    lg -= lg.max(-1, keepdims=True)
    e = np.exp(lg)
    return e / e.sum(-1, keepdims=True)


def fit_mode_calibration(prob: np.ndarray, pos: np.ndarray, cov: np.ndarray, gt: np.ndarray
                         ) -> dict[str, Any]:
    """The calibration block fitted on val from the raw (temperature 1, factors 1) mode sets of
    all ``M`` components: ``{"temperature" (that of all M), "temperatures" [M] (that of K
    modes at K - 1), "scales" [T], "fitted_on_agents"}`` (module docstring)."""
    k_all = prob.shape[1]
    temps = [1.0]  # one mode: its probability is 1 whatever the temperature
    for k in range(2, k_all + 1):
        closest = closest_mode(pos, gt, k)
        temps.append(min(TEMPERATURES, key=lambda t, c=closest, k=k: top_mode_ece(
            retemper(prob, 1.0, t, k), c, k)[0]))
    temperature = temps[-1]
    p = temper(prob, temperature)
    sub = np.random.default_rng(0).permutation(len(gt))[:FIT_AGENTS]
    t_steps = gt.shape[1]
    err = np.full((len(SCALE_GRID), t_steps), np.inf)
    for i, s in enumerate(SCALE_GRID):
        u = hdr_levels(p[sub], pos[sub], cov[sub] * s, gt[sub], samples=FIT_SAMPLES)
        for t in range(t_steps):
            err[i, t] = np.mean([abs(c - lv) for c, lv in zip(hdr_coverage(u[:, t]), LEVELS,
                                                              strict=True)])
    scales = [float(SCALE_GRID[int(np.argmin(err[:, t]))]) for t in range(t_steps)]
    return {"temperature": float(temperature), "temperatures": [float(t) for t in temps],
            "scales": scales, "fitted_on_agents": int(len(gt))}


def mode_metrics(prob: np.ndarray, pos: np.ndarray, cov: np.ndarray, gt: np.ndarray,
                 interact: np.ndarray | None = None, prob6: np.ndarray | None = None
                 ) -> dict[str, Any]:
    """Every score of a mode set (module docstring): best-of-k for :data:`REPORT_K` (whole set
    and the ``interact`` subset), brier-minFDE6, miss rates of minFDE6, mixture NLL, HDR
    coverage at :data:`LEVELS` (overall, and at 0.5 / 0.9), top-mode ECE at 6 and at all
    ``K`` modes with its reliability rows. ``prob6``: the probabilities served for 6 modes
    (their own temperature) for brier-minFDE6 and the ECE at 6; default the first 6 of
    ``prob`` renormalised."""
    k_all = prob.shape[1]
    res: dict[str, Any] = {"agents": int(len(gt)), "modes": int(k_all)}
    for k in REPORT_K:
        if k > k_all:
            continue
        ade, fde = best_of(pos, gt, k)
        res[f"min_ade_{k}"], res[f"min_fde_{k}"] = float(ade.mean()), float(fde.mean())
        if interact is not None and interact.any():
            res[f"min_ade_{k}_interact"] = float(ade[interact].mean())
            res[f"min_fde_{k}_interact"] = float(fde[interact].mean())
    k6 = min(6, k_all)
    _, fde6 = best_of(pos, gt, k6)
    p6 = prob[:, :k6] if prob6 is None else prob6
    res["brier_min_fde_6"] = float(brier_fde(p6, pos, gt, k6).mean())
    for m in MISS_M:
        res[f"miss_rate_6_{m:g}m"] = float((fde6 > m).mean())
    res["nll"] = float(mixture_nll(prob, pos, cov, gt).mean())
    u = hdr_levels(prob, pos, cov, gt)
    res["hdr_levels"] = list(LEVELS)
    res["hdr_coverage"] = hdr_coverage(u)
    for k in sorted({k6, k_all}):
        ece, rows = top_mode_ece(p6 if k == k6 else prob, closest_mode(pos, gt, k), k)
        res[f"top_mode_ece_{k}"] = ece
        res[f"reliability_{k}"] = rows
    return res
