"""``ssp export CHECKPOINT [OUT_DIR]``: TorchScript ``model.pt`` + ``manifest.json`` of any model.

The checkpoint's ``meta`` picks the exporter: Social-LSTM (:mod:`ssp.models.social_lstm.export`),
the SSP agent read-out (``readout: agent``, :func:`ssp.models.ssp.export.export_readout`), its
mode head (``readout: modes``, :func:`ssp.models.ssp.export_modes.export_modes`) or the SSP field
network (:func:`ssp.models.ssp.export.export`).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import torch

from ssp.commands.options import add_data_argument, add_threads_argument
from ssp.contracts.manifest import write_manifest
from ssp.core.errors import UserError
from ssp.models.social_lstm import export as social_lstm
from ssp.models.ssp.export import export, export_readout
from ssp.models.ssp.export_modes import export_modes

log = logging.getLogger(__name__)

def add_parser(sub: Any) -> None:
    p = sub.add_parser("export", help="export a checkpoint to TorchScript + manifest.json",
                       description="Write OUT_DIR/model.pt and OUT_DIR/manifest.json. The "
                       "service serves a model under its directory's name, so that is the "
                       "manifest's name too (unless --name).")
    p.add_argument("checkpoint", help="training checkpoint, e.g. runs/<run>/best.pt")
    p.add_argument("out_dir", nargs="?", default=None,
                   help="model directory (default: <store>/<name>, e.g. model_store/my-model)")
    p.add_argument("--name", default=None, help="model name (default: OUT_DIR's name)")
    p.add_argument("--store", default="model_store",
                   help="model store used when OUT_DIR is not given (default model_store)")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing model directory (refused without it)")
    p.add_argument("--version", default=None)
    add_data_argument(p, "the files the metrics, the tuning and the calibration read")
    p.add_argument("--no-metrics", action="store_true", help="skip the test-set evaluation")
    p.add_argument("--tune-decoder", action="store_true",
                   help="choose decoder thresholds on the split's val files first")
    add_threads_argument(p)
    p.set_defaults(func=_run)


def export_target(out_dir: str | None, name: str | None, store: str, force: bool
                  ) -> tuple[Path, str]:
    """The model directory and manifest name of an export: ``out_dir`` (default
    ``<store>/<name>``) and ``name`` (default the directory's name, the name the service serves
    it under). Refuses (:class:`ssp.cli.UserError`) to write over an existing model unless
    ``force``."""

    if out_dir is None and name is None:
        raise UserError("give OUT_DIR (e.g. model_store/my-model) or --name NAME")
    out = Path(out_dir) if out_dir is not None else Path(store) / str(name)
    name = name or out.resolve().name
    if name != out.resolve().name:
        log.warning("the manifest says %r but the service serves %s as %r", name, out,
                    out.resolve().name)
    existing = [f for f in ("model.pt", "manifest.json") if (out / f).exists()]
    if existing and not force:
        raise UserError(f"{out} already holds a model ({', '.join(existing)}); pass --force to "
                        "overwrite it, or choose another directory")
    return out, name


def flag_untrained(out: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Record ``untrained`` in ``out/manifest.json`` (the checkpoint is epoch 0: no training
    step beat the untrained network on validation, often a too short ``--max-minutes``) and
    warn about it; returns the manifest."""
    untrained = (manifest.get("training") or {}).get("epoch") == 0
    manifest["untrained"] = untrained
    write_manifest(out, manifest)
    if untrained:
        msg = (f"WARNING: {manifest['name']} is the UNTRAINED network (epoch 0 was kept: no "
               "epoch beat it on validation); train longer (--max-minutes, --epoch-windows) "
               "or export another checkpoint. The manifest says \"untrained\": true.")
        log.warning(msg)
        print(msg, file=sys.stderr)
    return manifest


def _run(args: argparse.Namespace) -> int:
    out, name = export_target(args.out_dir, args.name, args.store, args.force)
    torch.set_num_threads(args.threads)
    meta = torch.load(args.checkpoint, map_location="cpu", weights_only=False).get("meta", {})
    if social_lstm.is_slstm_checkpoint(args.checkpoint):
        m = social_lstm.export(args.checkpoint, out, name, args.version,
                               evaluate_metrics=not args.no_metrics, root=args.data)
    elif meta.get("readout") == "modes":
        m = export_modes(args.checkpoint, out, name, args.version,
                         evaluate_metrics=not args.no_metrics, root=args.data)
    elif meta.get("readout") == "agent":
        m = export_readout(args.checkpoint, out, name, args.version,
                           evaluate_metrics=not args.no_metrics, root=args.data)
    else:
        m = export(args.checkpoint, out, name, args.version,
                   evaluate_metrics=not args.no_metrics, tune=args.tune_decoder,
                   root=args.data)
    m = flag_untrained(out, m)
    print(json.dumps({"name": m["name"], "path": str(out), "untrained": m["untrained"],
                      "metrics": m.get("metrics"),
                      "modes": (m.get("modes") or {}).get("metrics")}, indent=1))
    return 0
