"""Training of the mode head (:mod:`ssp.models.ssp.modes`): ``ssp train --readout modes --base
MODEL_DIR``.

The trunk and the read-out of an exported agent read-out model (``--base``, e.g.
``model_store/ssp-eth``) are frozen, so the head's inputs are computed once: every training
window of the split (``--aug-passes`` passes, the first as it is, the others under a random
square symmetry and scale, as the read-out was trained) and every protocol window of its val
files go through the frozen pass, and each predicted agent's last hidden layer, heading-frame
mean and heading-frame future are kept (``features.pt`` in the run directory; a resumed run
reuses it). The head then trains on those rows alone (seconds per epoch).

Initialisation: the basis is the first ``R`` (uncentred) principal directions of the train
agents' offsets
(future minus the read-out's mean, heading frame), the components' biases k-means(++) centres of
those offsets (logit biases their log shares), so the untrained head already spans the common
futures. Loss per agent, metres: winner-takes-all on the components' ADE over the agent's listed
future steps (relaxed: the others share ``WTA_EPS`` of the weight), plus ``nll_weight`` x the
mixture NLL with the means detached (it trains the variances and the logits), plus
``ce_weight`` x the cross entropy of the logits to the winner.

Model selection: val minADE over the ``M`` components (``val["ade"]``; protocol agents of the
val files, the metric of the bar); the epoch-0 row is the untrained (initialised) head.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.core.geometry import DEFAULT_SPEC
from ssp.data.ethucy import data_dir
from ssp.data.windows import SceneWindow, load_windows
from ssp.models.ssp.modes import ModeHead, ModesConfig, mixture_nll_local
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet, to_heading
from ssp.models.ssp.train import view_masks
from ssp.models.ssp.train_readout import collate_tracks, make_track_sample, scale_draw
from ssp.training.loop import Run, base_meta, fit, run_log, seed_everything, subsample

log = logging.getLogger(__name__)

WTA_EPS = 0.05
FEATURE_BATCH = 16
KMEANS_ITERS = 25


def load_base(model_dir: str | Path) -> tuple[ReadoutNet, dict[str, Any]]:
    """The eager read-out network of an exported model directory and its manifest."""
    import json

    d = Path(model_dir)
    manifest = json.loads((d / "manifest.json").read_text())
    if manifest.get("readout") != "agent":
        raise ValueError(f"{d}: --base must be an agent read-out model (readout: "
                         f"{manifest.get('readout')!r})")
    net = ReadoutNet(NetConfig.from_dict(manifest["net"]),
                     ReadoutConfig.from_dict(manifest["readout_cfg"]), DEFAULT_SPEC.size)
    scripted = torch.jit.load(str(d / "model.pt"), map_location="cpu")
    state = net.state_dict()
    net.load_state_dict({k: v for k, v in scripted.state_dict().items() if k in state})
    return net.eval(), manifest


def head_rows(net: ReadoutNet, samples: list[Any]) -> dict[str, torch.Tensor]:
    """The frozen pass over a batch of samples: per predicted agent with a listed future step,
    ``h [A, H]``, ``mean [A, T, 2]`` (the read-out's, heading frame, metres), ``gt [A, T, 2]``
    (heading frame, metres, NaN = not listed) and ``scored [A]`` (protocol agent)."""
    occ, sem, tr, fut, scored = collate_tracks(samples)
    head = net.agent_head
    with torch.inference_mode():
        h, last, speed, cos, sin = head.hidden(net.features(occ, sem), tr)
        _, mx, my = head.local_out(h, speed)
        gt = to_heading(fut - last.unsqueeze(2), cos, sin) * head.px_m
    real = torch.isfinite(tr[:, :, -1]).all(-1) & torch.isfinite(fut).all(-1).any(-1)
    return {"h": h[real].clone(), "mean": torch.stack([mx, my], -1)[real].clone(),
            "gt": gt[real].clone(), "scored": scored[real].clone()}


def compute_rows(net: ReadoutNet, windows: list[SceneWindow], masks: dict[str, np.ndarray],
                 rng: np.random.Generator | None, scale_aug: float) -> dict[str, torch.Tensor]:
    """:func:`head_rows` over ``windows`` (augmented when ``rng`` is given), concatenated."""
    parts: list[dict[str, torch.Tensor]] = []
    t0 = time.time()
    for i in range(0, len(windows), FEATURE_BATCH):
        if i and i % (FEATURE_BATCH * 50) == 0:
            log.info("features: %d/%d windows, %.1f s", i, len(windows), time.time() - t0)
        chunk = windows[i:i + FEATURE_BATCH]
        if rng is None:
            samples = [make_track_sample(w, masks) for w in chunk]
        else:
            samples = [make_track_sample(w, masks, k=int(rng.integers(4)),
                                         flip=bool(rng.integers(2)),
                                         scale=scale_draw(rng, scale_aug)) for w in chunk]
        parts.append(head_rows(net, samples))
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def features(out: Path, net: ReadoutNet, args: argparse.Namespace, root: Path
             ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The train and val rows (``features.pt``, computed once per run directory)."""
    path = out / "features.pt"
    if path.exists():
        d = torch.load(path, weights_only=False)
        return d["train"], d["val"]
    masks = view_masks(net.cfg.variant == "i4")
    # --train-windows: a fixed random subset (the world split has four times ETH/UCY's windows)
    train_w = subsample(load_windows(args.split, "train", root, protocol=False),
                        getattr(args, "train_windows", 0), args.seed)
    val_w = load_windows(args.split, "val", root, protocol=True)
    rng = np.random.default_rng(args.seed)
    passes = [compute_rows(net, train_w, masks, None if p == 0 else rng, args.scale_aug)
              for p in range(max(1, args.aug_passes))]
    train = {k: torch.cat([p[k] for p in passes]) for k in passes[0]}
    val = compute_rows(net, val_w, masks, None, 0.0)
    val = {k: v[val["scored"]] for k, v in val.items()}
    torch.save({"train": train, "val": val}, path)
    log.info("features: %d train rows (%d windows x %d passes), %d val rows", len(train["h"]),
             len(train_w), max(1, args.aug_passes), len(val["h"]))
    return train, val


def initialise(head: ModeHead, train: dict[str, torch.Tensor], seed: int) -> None:
    """PCA basis and k-means components of the train offsets (module docstring)."""
    full = torch.isfinite(train["gt"]).all(-1).all(-1)
    off = (train["gt"][full] - train["mean"][full]).reshape(int(full.sum()), -1).double()
    _, s, vt = torch.linalg.svd(off, full_matrices=False)  # uncentred: the span holds the mean
    r, m = head.r, head.m
    scale = s[:r] / math.sqrt(len(off))
    basis = vt[:r] * scale.unsqueeze(-1)  # coefficients of unit variance
    coef = (off @ vt[:r].T) / scale
    centres = kmeans_pp(coef, m, seed)
    for _ in range(KMEANS_ITERS):
        assign = torch.cdist(coef, centres).argmin(1)
        for j in range(m):
            mine = assign == j
            if mine.any():
                centres[j] = coef[mine].mean(0)
    share = torch.bincount(assign, minlength=m).double().clamp(min=1) / len(coef)
    resid = (off - centres[assign] @ basis).reshape(len(off), -1, 2)
    rms = resid.pow(2).mean(0).sqrt().clamp(min=0.02)
    with torch.no_grad():
        head.basis.copy_(basis.float())
        head.proj.weight.zero_()  # the untrained head: the same components for every agent
        b = head.proj.bias
        b[:m] = share.log().float()
        par = b[m:].view(m, r + 2)  # ModeHead.split's layout
        par[:, :r] = centres.float()
        par[:, r:] = 0.0
        head.log_sigma.copy_(rms.log().float())


def kmeans_pp(x: torch.Tensor, m: int, seed: int) -> torch.Tensor:
    """``m`` k-means++ seeds among the rows of ``x`` (each drawn with probability proportional
    to its squared distance to the nearest seed so far)."""
    g = torch.Generator().manual_seed(seed)
    idx = [int(torch.randint(len(x), (1,), generator=g))]
    d2 = (x - x[idx[0]]).pow(2).sum(-1)
    for _ in range(1, m):
        w = d2 if float(d2.sum()) > 0 else torch.ones_like(d2)
        idx.append(int(torch.multinomial(w, 1, generator=g)))
        d2 = torch.minimum(d2, (x - x[idx[-1]]).pow(2).sum(-1))
    return x[idx].clone()


def mode_loss(head: ModeHead, rows: dict[str, torch.Tensor], nll_weight: float,
              ce_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of a batch of rows (module docstring) and its parts."""
    logits, mean, la, lc = head.components(rows["h"], rows["mean"][..., 0],
                                           rows["mean"][..., 1])
    gt = rows["gt"]
    ok = torch.isfinite(gt).all(-1)  # [A, T]
    n_ok = ok.sum(-1).clamp(min=1)
    dist = torch.linalg.vector_norm(mean - torch.nan_to_num(gt).unsqueeze(1), dim=-1)
    ade = (dist * ok.unsqueeze(1)).sum(-1) / n_ok.unsqueeze(1)  # [A, M]
    win = ade.detach().argmin(-1)
    w = torch.full_like(ade, WTA_EPS / (head.m - 1))
    w.scatter_(1, win.unsqueeze(1), 1.0 - WTA_EPS)
    wta = (w * ade).sum(-1).mean()
    log_w = torch.log_softmax(logits, -1)
    nll = mixture_nll_local(mean.detach(), la, lc, log_w, gt, ok).sum() / ok.sum().clamp(min=1)
    ce = torch.nn.functional.cross_entropy(logits, win)
    loss = wta + nll_weight * nll + ce_weight * ce
    return loss, {"wta": wta.item(), "nll": nll.item(), "ce": ce.item()}


def validate_rows(head: ModeHead, val: dict[str, torch.Tensor]) -> dict[str, float]:
    """Val minADE / minFDE over the ``M`` components and over the 6 most probable (metres),
    the mixture NLL (nats per point) and the top mode's ADE, for the val protocol agents."""
    with torch.no_grad():
        logits, mean, la, lc = head.components(val["h"], val["mean"][..., 0],
                                               val["mean"][..., 1])
        gt = val["gt"]
        dist = torch.linalg.vector_norm(mean - gt.unsqueeze(1), dim=-1)  # [A, M, T]
        ade, fde = dist.mean(-1), dist[..., -1]
        order = logits.argsort(-1, descending=True)
        top6 = order[:, :6]
        ok = torch.ones(gt.shape[:2], dtype=torch.bool)
        nll = mixture_nll_local(mean, la, lc, torch.log_softmax(logits, -1), gt, ok).mean()
        return {"ade": float(ade.min(-1).values.mean()), "fde": float(fde.min(-1).values.mean()),
                "ade6": float(ade.gather(1, top6).min(-1).values.mean()),
                "fde6": float(fde.gather(1, top6).min(-1).values.mean()),
                "ade_top": float(ade.gather(1, order[:, :1]).mean()),
                "nll": float(nll), "agents": len(gt)}


def train_modes(args: argparse.Namespace) -> Path:
    """Run (or resume) the mode head's training; returns ``best.pt``."""
    if not args.base:
        raise ValueError("--readout modes needs --base MODEL_DIR (an agent read-out model)")
    out = Path(args.out or f"runs/modes-{args.split}")
    out.mkdir(parents=True, exist_ok=True)
    with run_log(out):
        seed_everything(args.seed, args.threads)
        root = data_dir(args.data)
        net, base_manifest = load_base(args.base)
        if base_manifest.get("split") != args.split:
            raise ValueError(f"--base {args.base} is a {base_manifest.get('split')!r} model, "
                             f"not {args.split!r}")
        train, val = features(out, net, args, root)
        cfg = ModesConfig(components=args.components, rank=args.rank)
        head = ModeHead(net.readout_cfg.hidden, cfg, net.cfg.pred_steps)
        initialise(head, train, args.seed)
        opt = torch.optim.AdamW(head.parameters(), lr=args.lr, weight_decay=1e-4)
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=args.lr_step,
                                                gamma=args.lr_gamma)
        meta = {**base_meta(args, root), "readout": "modes", "modes_cfg": cfg.to_dict(),
                "base": {"path": str(args.base), "manifest": base_manifest,
                         "state": {k: v.clone() for k, v in net.state_dict().items()}},
                "nll_weight": args.nll_weight, "ce_weight": args.ce_weight,
                "aug_passes": args.aug_passes, "scale_aug": args.scale_aug,
                "max_minutes": args.max_minutes, "train_rows": len(train["h"]),
                "train_windows": getattr(args, "train_windows", 0)}
        run = Run(out, head, opt, sched, meta, args.seed, args.epochs,
                  args.max_minutes).start(args.resume)
        n = len(train["h"])
        bs = args.batch_size

        def run_epoch(epoch: int, rng: np.random.Generator, step: int
                      ) -> tuple[dict[str, float], int, int]:
            head.train()
            order = torch.from_numpy(rng.permutation(n))
            sums: dict[str, float] = {}
            n_batches = n // bs
            done = 0
            for bi in range(n_batches):
                if run.budget.must_stop():
                    break
                idx = order[bi * bs:(bi + 1) * bs]
                loss, parts = mode_loss(head, {k: v[idx] for k, v in train.items()},
                                        args.nll_weight, args.ce_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(head.parameters(), 5.0)
                opt.step()
                done += 1
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + v
            return sums, done, n_batches

        return fit(run, run_epoch, lambda: validate_rows(head.eval(), val),
                   validate_untrained=True)


def add_modes_arguments(p: argparse.ArgumentParser) -> None:
    """The ``ssp train --readout modes`` options."""
    p.add_argument("--base", default=None,
                   help="modes: the exported agent read-out model whose trunk and read-out "
                        "are frozen (e.g. model_store/ssp-eth)")
    p.add_argument("--components", type=int, default=20, help="modes: mixture components")
    p.add_argument("--train-windows", type=int, default=0,
                   help="modes: a fixed random subset of this many train windows for the "
                        "features (0 = all)")
    p.add_argument("--rank", type=int, default=8, help="modes: basis trajectories")
    p.add_argument("--aug-passes", type=int, default=1,
                   help="modes: passes over the train windows for the features (the first "
                        "without augmentation)")
    p.add_argument("--ce-weight", type=float, default=1.0,
                   help="modes: weight of the logits' cross entropy to the winner")
