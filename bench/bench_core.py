"""Core benchmark: rasterise, field encoding and field decoding against agent count.

    python bench/bench_core.py [--agents 1,4,21,64,256,1024] [--repeats 20]

Agents are spread uniformly over one 25.6 m window, walking straight at pedestrian speeds; the
decode runs on the oracle fields of their true future (the model's fields cost the same to
decode). Prints medians in ms and a markdown table. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse

from common import median_ms as _median_ms
from common import walker_tracks as tracks

from ssp.models.ssp.decoder import DecoderConfig, decode
from ssp.models.ssp.fields import encode_targets
from ssp.models.ssp.raster import rasterize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", default="1,4,21,64,256,1024")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    print("| agents | rasterise 8 maps ms | per map ms | encode targets ms | decode ms | "
          "decode ED ms |")
    print("|---|---|---|---|---|---|")
    for n in [int(a) for a in args.agents.split(",")]:
        px = tracks(n)
        loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
        ed_cfg = DecoderConfig(mode="ed")
        r = _median_ms(lambda px=px: rasterize(px[:, :8]), args.repeats)
        e = _median_ms(lambda px=px: encode_targets(px[:, 7] / 4, px[:, 8:] / 4), args.repeats)
        d = _median_ms(lambda px=px, lo=loc, a=assoc: decode(lo, a, px[:, 7], px[:, 6]),
                       args.repeats)
        ed = _median_ms(lambda px=px, lo=loc, a=assoc, c=ed_cfg: decode(lo, a, px[:, 7], px[:, 6],
                                                                        cfg=c), args.repeats)
        print(f"| {n} | {r:.3f} | {r / 8:.3f} | {e:.2f} | {d:.2f} | {ed:.2f} |", flush=True)


if __name__ == "__main__":
    main()
