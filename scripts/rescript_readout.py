"""Rebuild shipped agent read-out models' TorchScript from their own weights with the current
code of ``ssp.models.ssp.readout`` (:func:`ssp.models.ssp.export.rescript_readout`: the new
file is written only when it gives the old one's outputs).

    .venv/bin/python scripts/rescript_readout.py                 # every read-out model
    .venv/bin/python scripts/rescript_readout.py model_store/ssp-all
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from ssp.models.ssp.export import rescript_readout

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="*", help="model directories (default: every model in "
                    "model_store/ whose manifest says readout: agent)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    dirs = [Path(m) for m in args.models] or sorted(
        p.parent for p in (ROOT / "model_store").glob("*/manifest.json")
        if json.loads(p.read_text()).get("readout") == "agent")
    for d in dirs:
        m = rescript_readout(d)
        print(json.dumps({"model": m["name"], **m["rescripted"]}))


if __name__ == "__main__":
    main()
