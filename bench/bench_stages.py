"""Stage benchmark of the service path, in process: where the time of a /predict goes.

    python bench/bench_stages.py [--model model_store/ssp-all] [--slstm [DIR]] [--bf16]
        [--agents 1,4,21,64,256,1024] [--batches 1,2,4,8,16] [--batch-agents 21]
        [--repeats 10] [--threads 2] [--markdown PATH]

Stages, as the service runs them (app.routers.predict, app.routers.v2, app.batching), for each
of the two request paths (column ``path``):

* ``json`` (``POST /predict``): ``parse`` is the lean JSON parser (``app.lean.parse_lean``:
  orjson, checks over whole arrays); ``parse_pydantic`` (not in the total) is the pydantic
  validation of ``PredictRequest`` in JSON mode, what bodies the lean checks refuse go through
  (the service's parse before the lean path); ``plan``: resampling the flat arrays onto the
  model grid and placing the raster window(s) (``app.pipeline.plan_request``);
* ``binary`` (``POST /v2/models/{name}/infer``, binary tensor data): ``parse`` decodes the
  inference header and the tensors (``app.oip.parse_infer_request``); ``plan`` turns the
  tensors into histories (``app.oip_tracks.histories``) and places the window(s)
  (``app.pipeline.plan_scenes``);
* ``rasterise``, ``forward``, ``decode``: the predictor's stages (for Social-LSTM: packing the
  tracks, the network, unpacking); the same code on the same windows for both paths, measured
  once and shown on both rows;
* ``merge``: the windows' outputs back in request order with the fallbacks
  (``app.pipeline.merge_request``);
* ``serialise``: the response body and its bytes (``app.pipeline.response_body`` and
  ``serialise_response``; for ``binary``, ``app.oip.encode_infer_response``).

Part 1: one request of N real ETH/UCY agents (loadtest/payloads.py, one scene inside a 19 m box,
i.e. one window) for each N of ``--agents``. Part 2: forward batches of B windows of
``--batch-agents`` agents each, for each B of ``--batches`` (what dynamic batching coalesces).
Medians over ``--repeats`` runs, in milliseconds. ``--bf16`` runs the forward under
``torch.autocast("cpu", dtype=torch.bfloat16)``.

The SSP model is ``--model`` (default ``model_store/ssp-all``); when it is absent, a freshly
initialised (untrained) i3 network is exported to a temporary directory and the output says so
(an untrained network has the same forward cost, but its fields are not a trained model's, so
its decode time is only indicative). ``--slstm`` adds the Social-LSTM (default
``model_store/slstm-all``, else a freshly initialised one). Prints one JSON line per
measurement, then markdown tables. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "loadtest")]  # this checkout first

from common import median_ms  # noqa: E402
from payloads import binary_infer_body, encode, request_body  # noqa: E402

from app import oip, oip_tracks  # noqa: E402
from app.batching import JobResult  # noqa: E402
from app.lean import parse_lean  # noqa: E402
from app.limits import Limits  # noqa: E402
from app.pipeline import (  # noqa: E402
    ScenePlan,
    merge_request,
    plan_request,
    plan_scenes,
    response_body,
    serialise_response,
)
from app.schemas import PredictRequest  # noqa: E402
from app.settings import Settings  # noqa: E402
from app.store import ServedModel  # noqa: E402
from ssp.models.social_lstm.export import build_manifest  # noqa: E402
from ssp.models.social_lstm.model import SLSTMConfig, SocialLSTM  # noqa: E402
from ssp.registry import load_predictor  # noqa: E402


def _median_ms(fn, repeats: int, warmup: int = 2) -> float:
    return median_ms(fn, repeats, warmup)


log = logging.getLogger("bench_stages")

STAGES = ("parse", "plan", "rasterise", "forward", "decode", "merge", "serialise")


def load_any(path: Path) -> Any:
    """The predictor the manifest asks for (``kind``, and for SSP models ``readout``: the
    agent read-out ssp-all has other network inputs than the field models)."""
    return load_predictor(path)


def fresh_ssp(out: Path) -> Path:
    """Export a freshly initialised i3 network (training defaults) with
    :func:`ssp.models.ssp.export`."""
    from ssp.models.ssp.export import export
    from ssp.models.ssp.network import NetConfig, SSPNet

    torch.manual_seed(0)
    net = SSPNet(NetConfig(variant="i3"))
    meta = {"split": "all", "variant": "i3", "net": net.cfg.to_dict(), "seed": 0,
            "command": "bench/bench_stages.py (fresh, untrained)", "train_files": [],
            "val_files": [], "git_commit": "n/a"}
    ckpt = out / "fresh-ssp.pt"
    torch.save({"model": net.state_dict(), "meta": meta, "epoch": 0}, ckpt)
    export(ckpt, out / "fresh-ssp", name="fresh-ssp", version="untrained",
           evaluate_metrics=False)
    return out / "fresh-ssp"


def fresh_slstm(out: Path) -> Path:
    """Script a freshly initialised Social-LSTM with its manifest."""
    torch.manual_seed(0)
    net = SocialLSTM(SLSTMConfig()).eval()
    d = out / "fresh-slstm"
    d.mkdir(parents=True, exist_ok=True)
    torch.jit.script(net).save(str(d / "model.pt"))
    meta = {"split": "all", "command": "bench/bench_stages.py (fresh, untrained)", "seed": 0,
            "train_files": [], "val_files": [], "git_commit": "n/a"}
    m = build_manifest(net, meta, {}, "fresh-slstm", "untrained", "n/a")
    (d / "manifest.json").write_text(json.dumps(m, indent=1))
    return d


@contextlib.contextmanager
def _autocast(bf16: bool) -> Iterator[None]:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        yield


def bench_request(served: ServedModel, n: int, repeats: int, bf16: bool
                  ) -> list[dict[str, Any]]:
    """Medians (ms) of every stage for one request of ``n`` real agents: one row for the JSON
    path, one for the binary path (the model stages measured once, on the JSON plan)."""
    pred = served.predictor
    settings = Settings(background_load=False)
    limits = Limits.from_settings(settings)
    body = encode(request_body(n, model=served.name))
    req = parse_lean(body, limits)
    if req is None:
        raise RuntimeError("the benchmark body does not pass the lean checks")
    plan = plan_request(req, served, [None], settings)
    tensors = pred.rasterise(plan.items)
    with _autocast(bf16):
        loc, assoc = pred.forward(*tensors)
    outs = pred.decode(plan.items, loc, assoc)
    zero = {"rasterise": 0.0, "forward": 0.0, "decode": 0.0}
    result = JobResult(outs, {"queue": 0.0, **zero}, {0: dict(zero)})
    answers = merge_request(plan, result, served)

    def fwd() -> Any:
        with _autocast(bf16):
            return pred.forward(*tensors)

    model_stages = {
        "rasterise": _median_ms(lambda: pred.rasterise(plan.items), repeats),
        "forward": _median_ms(fwd, repeats),
        "decode": _median_ms(lambda: pred.decode(plan.items, loc, assoc), repeats),
    }
    head = {"model": served.name, "agents": n, "windows": len(plan.items)}
    rows = [{**head, "path": "json", "body_kb": round(len(body) / 1024, 1),
             "parse": _median_ms(lambda: parse_lean(body, limits), repeats),
             "plan": _median_ms(lambda: plan_request(req, served, [None], settings), repeats),
             **model_stages,
             "merge": _median_ms(lambda: merge_request(plan, result, served), repeats),
             "serialise": _median_ms(lambda: serialise_response(response_body(
                 plan, answers, result, served, time.perf_counter())), repeats),
             "parse_pydantic": _median_ms(lambda: PredictRequest.model_validate_json(body),
                                          repeats)},
            {**head, "path": "binary", **_binary_stages(served, n, repeats, settings),
             **model_stages}]
    for r in rows:
        r["total"] = sum(r[s] for s in STAGES)
    return rows


def _binary_stages(served: ServedModel, n: int, repeats: int, settings: Settings
                   ) -> dict[str, Any]:
    """Medians (ms) of parse, plan, merge and serialise of ``POST /v2/models/{name}/infer``
    with the same agents as binary tensors (the model stages: :func:`bench_request`)."""
    pred = served.predictor
    body, hlen = binary_infer_body(n)
    req = oip.parse_infer_request(body, str(hlen))

    def plan_v2() -> Any:
        hist = oip_tracks.histories(req.inputs, pred.obs_steps, pred.step_s,
                                    settings.max_agents_per_scene)
        sp = ScenePlan(None, oip_tracks.row_ids(len(hist.tracks_m)), hist)
        return plan_scenes([sp], served, [None], settings)

    plan = plan_v2()
    tensors = pred.rasterise(plan.items)
    outs = pred.decode(plan.items, *pred.forward(*tensors))
    zero = {"rasterise": 0.0, "forward": 0.0, "decode": 0.0}
    result = JobResult(outs, {"queue": 0.0, **zero}, {0: dict(zero)})
    (ans,) = merge_request(plan, result, served)

    def serialise() -> Any:
        outputs = oip_tracks.output_tensors(served, ans, req.outputs, req.binary_output)
        return oip.encode_infer_response(served.name, pred.version, req.id, outputs)

    return {"body_kb": round(len(body) / 1024, 1),
            "parse": _median_ms(lambda: oip.parse_infer_request(body, str(hlen)), repeats),
            "plan": _median_ms(plan_v2, repeats),
            "merge": _median_ms(lambda: merge_request(plan, result, served), repeats),
            "serialise": _median_ms(serialise, repeats), "parse_pydantic": None}


def bench_batch(served: ServedModel, b: int, n: int, repeats: int, bf16: bool
                ) -> dict[str, Any]:
    """Medians of rasterise/forward/decode for one forward batch of ``b`` windows."""
    pred = served.predictor
    settings = Settings(background_load=False)
    items = []
    for k in range(b):
        req = PredictRequest.model_validate(request_body(n, seed=k))
        items.extend(plan_request(req, served, [None], settings).items)
    tensors = pred.rasterise(items)
    with _autocast(bf16):
        loc, assoc = pred.forward(*tensors)

    def fwd() -> Any:
        with _autocast(bf16):
            return pred.forward(*tensors)

    res: dict[str, Any] = {
        "model": served.name, "batch_windows": len(items), "agents_per_window": n,
        "rasterise": _median_ms(lambda: pred.rasterise(items), repeats),
        "forward": _median_ms(fwd, repeats),
        "decode": _median_ms(lambda: pred.decode(items, loc, assoc), repeats),
    }
    res["total"] = res["rasterise"] + res["forward"] + res["decode"]
    res["per_window"] = res["total"] / max(len(items), 1)
    return res


def _table(rows: list[dict[str, Any]], cols: list[str]) -> str:
    out = ["| " + " | ".join(cols) + " |", "|" + "---:|" * len(cols)]
    for r in rows:
        cells = [f"{r[c]:.2f}" if isinstance(r[c], float) else "-" if r[c] is None
                 else str(r[c]) for c in cols]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(REPO / "model_store" / "ssp-all"),
                   help="SSP model directory (absent: a fresh untrained network)")
    p.add_argument("--slstm", nargs="?", const=str(REPO / "model_store" / "slstm-all"),
                   default=None, help="also the Social-LSTM (default model_store/slstm-all, "
                   "absent: a fresh untrained one)")
    p.add_argument("--agents", type=_ints, default=[1, 4, 21, 64, 256, 1024])
    p.add_argument("--batches", type=_ints, default=[1, 2, 4, 8, 16])
    p.add_argument("--batch-agents", type=int, default=21)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast on the forward pass")
    p.add_argument("--markdown", default=None, help="also write the tables to this file")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_stages_"))
    paths: list[tuple[Path, str]] = []
    ssp_dir = Path(args.model)
    if (ssp_dir / "manifest.json").is_file():
        paths.append((ssp_dir, "trained"))
    else:
        log.warning("%s not found: using a FRESHLY INITIALISED (untrained) SSP network",
                    ssp_dir)
        paths.append((fresh_ssp(tmp), "fresh, untrained"))
    if args.slstm:
        sl = Path(args.slstm)
        if (sl / "manifest.json").is_file():
            paths.append((sl, "trained"))
        else:
            log.warning("%s not found: using a FRESHLY INITIALISED (untrained) Social-LSTM", sl)
            paths.append((fresh_slstm(tmp), "fresh, untrained"))
    info = {"torch": torch.__version__, "threads": torch.get_num_threads(), "bf16": args.bf16,
            "repeats": args.repeats}
    sys.stdout.write(json.dumps({"bench": "stages", **info}) + "\n")
    req_rows: list[dict[str, Any]] = []
    batch_rows: list[dict[str, Any]] = []
    for path, origin in paths:
        pred = load_any(path)
        pred.warmup(2)
        served = ServedModel(pred.name, path, pred, None,  # type: ignore[arg-type]
                             bool(pred.manifest.get("uses_semantics", False)), 0.0)
        for n in args.agents:
            for r in bench_request(served, n, args.repeats, args.bf16):
                r["origin"] = origin
                req_rows.append(r)
                sys.stdout.write(json.dumps(r) + "\n")
        for b in args.batches:
            r = bench_batch(served, b, args.batch_agents, max(3, args.repeats // 2), args.bf16)
            r["origin"] = origin
            batch_rows.append(r)
            sys.stdout.write(json.dumps(r) + "\n")
    md = markdown(req_rows, batch_rows, args.bf16, info["threads"], args.batch_agents)
    sys.stdout.write("\n" + md)
    if args.markdown:
        Path(args.markdown).write_text(md)
    return 0


def markdown(req_rows: list[dict[str, Any]], batch_rows: list[dict[str, Any]], bf16: bool,
             threads: int, batch_agents: int) -> str:
    """The two tables: one request per stage and path, then the forward batches (ms)."""
    return ("One request, median ms per stage (" + ("bf16 forward" if bf16 else "fp32") +
            f", {threads} threads):\n\n" +
            _table(req_rows, ["model", "origin", "path", "agents", "windows", "body_kb",
                              *STAGES, "total", "parse_pydantic"]) +
            f"\n\nForward batches of B windows x {batch_agents} agents, median ms:\n\n" +
            _table(batch_rows, ["model", "origin", "batch_windows", "rasterise", "forward",
                                "decode", "total", "per_window"]) + "\n")


if __name__ == "__main__":
    sys.exit(main())
