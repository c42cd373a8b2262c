"""Network benchmark: params, GMACs, forward ms (eager, TorchScript, TorchScript + bf16) at
batch 1, and one training step (forward + loss + backward + Adam) at batch 20, fp32 and bf16.

    python bench/bench_network.py [--variants ed,i1,i2,i3,i4] [--threads 2] [--repeats 20]

Prints one JSON line per variant, then a markdown table, then the time of one step of the
constant-velocity prior (``ssp.models.ssp.network.cv_prior``, TorchScript, batch 1; the decoder
runs it 12
times per forward). Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform

import torch
from common import median_ms

from ssp.models.ssp.fields import encode_observation
from ssp.models.ssp.network import VARIANTS, NetConfig, SSPNet, count_macs
from ssp.models.ssp.prior import cv_prior
from ssp.models.ssp.train import loss_fn

log = logging.getLogger("bench_network")


def _inputs(b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    occ = (torch.rand(b, 8, 256, 256, generator=g) > 0.99).float()
    sem = (torch.rand(b, 5, 256, 256, generator=g) > 0.5).float()
    lobs = torch.zeros(b, 5, 64, 64)
    return occ, sem, lobs


def bench_variant(variant: str, repeats: int) -> dict[str, float | str | int]:
    torch.manual_seed(0)
    net = SSPNet(NetConfig(variant=variant)).eval()
    x1 = _inputs(1)
    macs = count_macs(net, x1)
    scripted = torch.jit.script(net)
    res: dict[str, float | str | int] = {
        "variant": variant, "params": sum(p.numel() for p in net.parameters()),
        "gmacs": macs / 1e9}
    with torch.inference_mode():
        res["fwd_eager_ms"] = median_ms(lambda: net(*x1), repeats, warmup=3)
        res["fwd_script_ms"] = median_ms(lambda: scripted(*x1), repeats, warmup=3)

        def bf16() -> None:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                scripted(*x1)

        res["fwd_script_bf16_ms"] = median_ms(bf16, repeats, warmup=3)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    xb = _inputs(20)
    loc_t = torch.zeros(20, 12, 3, 64, 64)
    loc_t[:, :, 2, 30:33, 30:33] = 1
    assoc_t = torch.zeros(20, 12, 5, 64, 64)
    assoc_t[:, :, 4, 30:33, 30:33] = 1

    def step(bf: bool) -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf):
            loc, assoc = net(*xb)
        loss, _ = loss_fn(loc.float(), assoc.float(), loc_t, assoc_t)
        opt.zero_grad()
        loss.backward()
        opt.step()

    n_train = max(3, repeats // 4)
    res["train_step_b20_ms"] = median_ms(lambda: step(False), n_train, warmup=1)
    res["train_step_b20_bf16_ms"] = median_ms(lambda: step(True), n_train, warmup=1)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO)
    torch.set_num_threads(args.threads)
    log.info("torch %s, %d threads, %s", torch.__version__, args.threads, platform.processor()
             or platform.machine())
    rows = []
    for v in args.variants.split(","):
        r = bench_variant(v, args.repeats)
        print(json.dumps(r), flush=True)
        rows.append(r)
    print("\n| variant | params | GMACs | fwd eager ms | fwd TorchScript ms | "
          "fwd TorchScript bf16 ms | train step b20 ms | train step b20 bf16 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['params']:,} | {r['gmacs']:.3f} | {r['fwd_eager_ms']:.1f} | "
              f"{r['fwd_script_ms']:.1f} | {r['fwd_script_bf16_ms']:.1f} | "
              f"{r['train_step_b20_ms']:.0f} | {r['train_step_b20_bf16_ms']:.0f} |")
    lobs = torch.from_numpy(encode_observation(torch.rand(21, 2).numpy() * 60 + 2,
                                               torch.randn(21, 2).numpy(), 64))[None]
    prior = torch.jit.script(cv_prior)
    ms = median_ms(lambda: prior(lobs[:, 0:3], lobs[:, 3:5]), max(args.repeats, 50))
    print(f"\ncv_prior (TorchScript, batch 1, 21 agents): {ms:.2f} ms per step")


if __name__ == "__main__":
    main()
