"""Print README tables from `ssp eval --json` outputs: python scripts/readme_tables.py FILE...

Each FILE is the JSON of one `ssp eval --method M --json` run; the method is taken from the
file name (eval_<method>.json).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

SPLITS = ("eth", "hotel", "univ", "zara1", "zara2", "average")


def main() -> None:
    print("| method | " + " | ".join(SPLITS) + " |")
    print("|---|" + "---|" * len(SPLITS))
    extra = []
    for f in sys.argv[1:]:
        d = json.loads(Path(f).read_text())
        name = Path(f).stem.removeprefix("eval_")
        print(f"| {name} (m) | " + " | ".join(
            f"{d[s]['ade']:.3f} / {d[s]['fde']:.3f}" for s in SPLITS) + " |")
        print(f"| {name} (norm.) | " + " | ".join(
            f"{d[s]['ade_norm']:.4f} / {d[s]['fde_norm']:.4f}" for s in SPLITS) + " |")
        if "chained" in d["eth"]:
            extra.append((name, d))
    for name, d in extra:
        print(f"| {name} chained / swapped / lost | " + " | ".join(
            f"{100 * d[s]['chained']:.2f} % / {100 * d[s]['swapped']:.2f} % / "
            f"{100 * d[s]['lost']:.2f} %" for s in SPLITS) + " |")


if __name__ == "__main__":
    main()
