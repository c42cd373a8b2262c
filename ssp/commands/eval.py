"""ETH/UCY leave-one-out evaluation: ADE/FDE of a method on the protocol windows of each split.

``ssp eval --method M``: the built-in methods (:func:`make_method`) are ``cv`` and ``linear``
(:mod:`ssp.core.baselines`), ``oracle`` (:class:`ssp.models.ssp.oracle.OracleMethod`: the SSP
fields' ceiling) and ``model`` (a model directory loaded by :func:`ssp.registry.load_predictor`
and run as the service runs it, :class:`ssp.evaluation.benchmark.ModelMethod`). The metrics are
those of :mod:`ssp.evaluation.benchmark`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from ssp.commands.options import add_data_argument
from ssp.core.errors import UserError
from ssp.data.ethucy import SPLITS, data_dir
from ssp.evaluation.benchmark import (
    Method,
    ModelMethod,
    cv_method,
    evaluate,
    format_table,
    linear_method,
)
from ssp.evaluation.modes_run import largest_difference, measure_modes
from ssp.models.ssp.decoder import DecoderConfig
from ssp.models.ssp.oracle import ORACLE_AGENTS, OracleMethod
from ssp.registry import load_predictor

log = logging.getLogger(__name__)

METHODS = ("cv", "linear", "oracle", "model")


def make_method(name: str, model: str | Path | None = None, root: str | Path | None = None,
                decoder_overrides: dict[str, Any] | None = None, batch_size: int = 16,
                oracle_agents: str = "all") -> Method:
    """Build a built-in method by name (``cv``, ``linear``, ``oracle``, ``model``)."""
    if name == "cv":
        return cv_method
    if name == "linear":
        return linear_method
    if name == "oracle":
        return OracleMethod(root, DecoderConfig.from_dict(
            {**DecoderConfig().to_dict(), **(decoder_overrides or {})}), agents=oracle_agents)
    if name == "model":
        if model is None:
            raise ValueError("--method model needs --model PATH")
        return ModelMethod(load_predictor(model), root, batch_size, decoder_overrides)
    raise ValueError(f"unknown method {name!r}; choose from {METHODS}")


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    names = DecoderConfig.__dataclass_fields__
    out: dict[str, Any] = {}
    for it in items:
        key, sep, val = it.partition("=")
        if not sep or key not in names:
            raise argparse.ArgumentTypeError(f"--decoder expects KEY=VALUE with KEY in "
                                             f"{sorted(names)}, got {it!r}")
        default = getattr(DecoderConfig(), key)
        out[key] = type(default)(val) if not isinstance(default, str) else val
    return out


def _parse_splits(text: str) -> list[str]:
    splits = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in splits if s not in SPLITS]
    if bad or not splits:
        raise argparse.ArgumentTypeError(f"unknown split(s) {bad}; choose from {list(SPLITS)}")
    return splits


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``eval`` subcommand."""
    p = subparsers.add_parser("eval", help="ADE/FDE on the ETH/UCY leave-one-out splits",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--method", choices=METHODS, required=True)
    p.add_argument("--model", default=None, help="model directory (for --method model)")
    p.add_argument("--splits", "--split", dest="splits", type=_parse_splits,
                   default=list(SPLITS), help="comma-separated splits (default: all five)")
    add_data_argument(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--batch-size", type=int, default=16, help="windows per forward (model)")
    p.add_argument("--decoder", action="append", default=[], metavar="KEY=VALUE",
                   help="override a DecoderConfig field (oracle, model); repeatable")
    p.add_argument("--modes", action="store_true",
                   help="model: score its modes (best-of-K, calibration) on its own split's test "
                        "files (val files for 'all') and compare with its manifest")
    p.add_argument("--oracle-agents", choices=ORACLE_AGENTS, default="all",
                   help="oracle: decode every agent seen at step 7 (as the service does) or "
                   "only the eval agents")
    p.set_defaults(func=run_eval)
    return p


def run_eval(args: argparse.Namespace) -> int:
    """Entry point of ``ssp eval``."""
    if args.method == "model" and not args.model:
        raise UserError("eval: --method model needs --model PATH (a model directory, e.g. "
                        "model_store/ssp-all)")
    try:
        overrides = _parse_overrides(args.decoder)
    except argparse.ArgumentTypeError as e:
        raise UserError(f"eval: {e}") from e
    root = data_dir(args.data)
    if args.modes:
        return run_modes_eval(args, root)
    method = make_method(args.method, args.model, root, overrides, args.batch_size,
                         args.oracle_agents)
    t0 = time.perf_counter()
    results = evaluate(method, args.splits, root)
    log.info("eval %s done in %.1f s", args.method, time.perf_counter() - t0)
    if args.json:
        sys.stdout.write(json.dumps(results) + "\n")
    else:
        sys.stdout.write(format_table(results) + "\n")
    return 0


def run_modes_eval(args: argparse.Namespace, root: Any) -> int:
    """``ssp eval --method model --modes``: :func:`ssp.evaluation.modes_run.measure_modes` of
    the model on its own split, printed as JSON with ``largest_difference`` to the manifest's
    ``modes.metrics`` (0 when reproduced)."""
    if args.method != "model":
        raise UserError("eval: --modes needs --method model")
    pred = load_predictor(args.model)
    if not pred.max_modes:
        raise UserError(f"eval: {args.model} has no modes (its manifest has no 'modes' block)")
    split = pred.manifest["split"]
    t0 = time.perf_counter()
    res = measure_modes(pred, split, root)
    stored = (pred.manifest["modes"].get("metrics") or {})
    diff = largest_difference(res, stored) if stored else None
    log.info("eval modes of %s on %s done in %.1f s", args.model, split,
             time.perf_counter() - t0)
    out = {"model": str(args.model), "split": split, **res, "largest_difference": diff}
    sys.stdout.write(json.dumps(out, indent=None if args.json else 1) + "\n")
    return 0
