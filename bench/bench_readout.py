"""Agent read-out benchmark (ssp.models.ssp.readout): the whole TorchScript forward at batch 1 and
16, and
the agent head alone at 1 and 1024 agents (the per-agent cost the dense trunk does not have).

    .venv/bin/python bench/bench_readout.py [--model model_store/ssp-all] [--threads 1]
        [--repeats 30] [--int8] [--profile]

With ``--model`` the shipped TorchScript file is timed (its head is rebuilt from the manifest's
config for the head-only rows, random weights: the cost does not depend on them); without, a
fresh I3 read-out network. ``--int8`` adds the head with its second and third linear layers
dynamically quantized (qint8, fbgemm: ``torch.ao.quantization.quantize_dynamic``; the first
layer is applied in two parts and stays fp32; docs/performance.md has its accuracy).
``--profile`` adds ``torch.profiler``'s table of the eager fp32 head at 1024 agents (20 calls,
operators by self CPU time). Prints JSON lines and a markdown table. Run it on an otherwise idle
machine.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import torch
from common import median_ms

from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet


def _tracks(b: int, n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    start = torch.rand(b, n, 1, 2, generator=g) * 180 + 30
    vel = torch.randn(b, n, 1, 2, generator=g) * 4
    return start + vel * torch.arange(8, dtype=torch.float32).view(1, 1, 8, 1)


def _profile(net: ReadoutNet, feats: torch.Tensor, tracks: torch.Tensor, calls: int = 20) -> str:
    """``torch.profiler``'s operator table of ``calls`` eager head calls (after 5 warm-ups)."""
    for _ in range(5):
        net.agent_head(feats, tracks)
    with torch.profiler.profile() as prof:
        for _ in range(calls):
            net.agent_head(feats, tracks)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="a model directory with the agent read-out")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--int8", action="store_true", help="also time the int8 head")
    ap.add_argument("--profile", action="store_true",
                    help="also profile the eager head at 1024 agents (torch.profiler)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.model:
        manifest = json.loads((Path(args.model) / "manifest.json").read_text())
        cfg = NetConfig.from_dict(manifest["net"])
        rcfg = ReadoutConfig.from_dict(manifest["readout_cfg"])
        scripted = torch.jit.load(str(Path(args.model) / "model.pt"))
        name = manifest["name"]
    else:
        cfg, rcfg = NetConfig(variant="i3"), ReadoutConfig()
        scripted = torch.jit.script(ReadoutNet(cfg, rcfg).eval())
        name = "untrained i3"
    scripted.eval()
    net = ReadoutNet(cfg, rcfg).eval()
    heads = {"agent head (TorchScript)": torch.jit.script(net.agent_head)}
    if args.int8:
        torch.backends.quantized.engine = "fbgemm"
        q = torch.ao.quantization.quantize_dynamic(net.agent_head, {"mlp.2", "mlp.4"},
                                                   dtype=torch.qint8)
        heads["agent head int8 (TorchScript)"] = torch.jit.script(q)
    rows = []
    g = torch.Generator().manual_seed(1)
    with torch.inference_mode():
        for b, n in ((1, 1), (1, 1024), (16, 21)):
            occ = (torch.rand(b, 8, 256, 256, generator=g) > 0.99).float()
            sem = torch.zeros(b, 5, 256, 256)
            tr = _tracks(b, n)
            ms = median_ms(lambda o=occ, s=sem, t=tr: scripted(o, s, t), args.repeats, 3)
            rows.append({"part": "forward (TorchScript)", "batch": b, "agents": n, "ms": ms})
        feats = net.features((torch.rand(1, 8, 256, 256, generator=g) > 0.99).float(),
                             torch.zeros(1, 5, 256, 256))
        for part, head in heads.items():
            for n in (1, 1024):
                tr = _tracks(1, n)
                rows.append({"part": part, "batch": 1, "agents": n, "ms": median_ms(
                    lambda t=tr, h=head: h(feats, t), args.repeats * 3, 5)})
        if args.profile:
            print(_profile(net, feats, _tracks(1, 1024)))
    for r in rows:
        print(json.dumps({"model": name, "threads": args.threads, **r}))
    added = {part: next(r["ms"] for r in rows if r["part"] == part and r["agents"] == 1024)
             - next(r["ms"] for r in rows if r["part"] == part and r["agents"] == 1)
             for part in heads}
    print(f"\n{name}, {args.threads} thread(s), torch {torch.__version__}, "
          f"{platform.processor() or platform.machine()}\n")
    print("| part | batch | agents | ms |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['part']} | {r['batch']} | {r['agents']} | {r['ms']:.2f} |")
    for part, ms in added.items():
        print(f"\n{part}: 1023 more agents add {ms:.2f} ms")


if __name__ == "__main__":
    main()
