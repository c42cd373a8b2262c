"""Mixed traffic: many clients, each request a different mix, as robots in different places send.

    python loadtest/mixed_run.py                          # 8 users, 60 s (make loadtest-mixed)
    python loadtest/mixed_run.py --users 6 --duration-s 30 --no-docs
    python loadtest/mixed_run.py --duration-s 600 --warmup-s 60 --soak   # make soak

A client of our own: it starts the service (``python -m app`` on a loopback socket it binds to
port 0, as ``loadtest/added_latency.py``) with ``--models``, builds a seeded pool of
``--pool`` requests and runs ``--users`` threads, each over its own keep-alive connection,
sending random requests of the pool back to back for ``--duration-s`` seconds. The pool:

* a ``--binary-share`` (an eighth) of the requests are binary ``POST /v2/models/{m}/infer``
  (one scene; positions FP32, every output binary) and a ``--grpc-share`` (an eighth) gRPC
  ``ModelInfer`` calls (one scene; raw tensors, over one channel per user) for the SSP models
  of ``--models`` (``loadtest/mixed_pool.py``);
* the rest are ``POST /predict`` for any model of ``--models``, with 1-4 scenes;
* every scene's agent count is log-uniform in 1..``--max-agents`` (1024): real ETH/UCY tracks
  in a 19 m box (``loadtest/payloads.py``), each scene at its own place.

Every answer is counted: 200, 503 with Retry-After (shed), anything else an error (0 errors is
the only pass). Latency per request (client side, ms) is reported as p50 / p95 / p99 by the
band of its total agent count (the service's ``agents`` label). Then ``--samples`` requests
answered during the run are sent again alone, one at a time, and each answer compared with the
one it got in the mix: positions within 1e-4 m plus the answer's own precision (JSON: rounded
to 0.1 mm, so one more step; binary and gRPC: float32, one float32 step), the same sources. With
``--soak`` the server's resident memory is sampled every 5 s; growth is the median of the last
minute against the median of the first minute after ``--warmup-s`` (requests in the warm-up
are not counted either).

Results go to ``loadtest/results/<UTC date_time>_mixed/`` (``summary.json``, ``summary.md``,
``requests.csv``: one row per request, no bodies) and, unless ``--no-docs``, replace the
``<!-- mixed:begin -->`` block of docs/performance.md (``--soak``: the ``<!-- soak:begin -->``
block of docs/operations.md). The exit code is 1 when the run fails its criteria.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import http.client
import json
import logging
import random
import shlex
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path[:0] = [str(REPO), str(HERE)]

import added_latency  # noqa: E402
import sweep  # noqa: E402
from mixed_pool import MixedRequest, Transport, answer_arrays, build_pool  # noqa: E402

log = logging.getLogger("mixed_run")

TOL_M = 1e-4
ROUND_M = 1e-4  # JSON positions are rounded to 0.1 mm: the same value may print one step apart
MIN_OK_SHARE = 0.95
MAX_RSS_GROWTH = 0.10
RSS_EVERY_S = 5.0


@dataclass
class Record:
    start_s: float
    index: int
    ms: float
    status: int
    retry_after: bool
    user: int


@dataclass
class Sampled:
    """An answer kept from the run, to compare with the same request alone."""

    index: int
    body: bytes
    headers: dict[str, str] = field(default_factory=dict)


def run_users(port: int, pool: list[MixedRequest], users: int, duration_s: float, samples: int,
              seed: int, grpc_port: int = 0) -> tuple[list[Record], dict[int, Sampled], float]:
    """``users`` threads sending random pool requests back to back for ``duration_s``; the
    records, the first 200 answer of up to ``samples`` distinct pool requests, and the start
    time (``time.perf_counter``)."""
    records: list[Record] = []
    kept: dict[int, Sampled] = {}
    lock = threading.Lock()
    t_start = time.perf_counter()
    t_end = t_start + duration_s

    def user(u: int) -> None:
        rng = random.Random(seed * 1000 + u)
        link = Transport(added_latency.LOOPBACK, port, grpc_port)
        try:
            while time.perf_counter() < t_end:
                i = rng.randrange(len(pool))
                t0 = time.perf_counter()
                try:
                    status, retry, data, headers = link.send(pool[i])
                except (OSError, http.client.HTTPException):
                    status, retry, data, headers = 0, False, b"", {}
                ms = (time.perf_counter() - t0) * 1e3
                with lock:
                    records.append(Record(t0 - t_start, i, ms, status, retry, u))
                    if status == 200 and i not in kept and len(kept) < samples:
                        kept[i] = Sampled(i, data, headers)
        finally:
            link.close()

    threads = [threading.Thread(target=user, args=(u,), daemon=True) for u in range(users)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(duration_s + 180)
    return records, kept, t_start


def compare_alone(port: int, pool: list[MixedRequest], kept: dict[int, Sampled],
                  grpc_port: int = 0) -> dict[str, Any]:
    """Send each kept request again alone and compare the answers (see the module doc)."""
    worst, mismatches = 0.0, []
    link = Transport(added_latency.LOOPBACK, port, grpc_port)
    try:
        for i, s in sorted(kept.items()):
            req = pool[i]
            status, _, data, headers = link.send(req)
            if status != 200:
                mismatches.append(f"request {i}: alone answered {status}")
                continue
            got, got_src = answer_arrays(req, s.body, s.headers)
            want, want_src = answer_arrays(req, data, headers)
            diff = float(np.abs(got - want).max()) if got.size else 0.0
            if req.kind == "json":
                tol = TOL_M + ROUND_M
            else:  # float32 answers: one float32 step
                tol = TOL_M + (float(np.spacing(np.float32(np.abs(want).max())))
                               if want.size else 0.0)
            worst = max(worst, diff)
            if got.shape != want.shape or diff > tol or got_src != want_src:
                mismatches.append(f"request {i} ({req.kind}, {req.model}, {req.agents} agents):"
                                  f" max difference {diff:.3g} m, sources equal: "
                                  f"{got_src == want_src}")
    finally:
        link.close()
    return {"compared": len(kept), "max_difference_m": worst, "mismatches": mismatches}


def quantiles(ms: Sequence[float]) -> dict[str, float]:
    a = np.asarray(ms, dtype=float)
    return {"count": int(a.size), "p50": float(np.percentile(a, 50)),
            "p95": float(np.percentile(a, 95)), "p99": float(np.percentile(a, 99))}


def band_table(records: Sequence[Record], pool: Sequence[MixedRequest]) -> dict[str, Any]:
    """p50/p95/p99 (ms) of the 200 answers per agent band (and ``all``), in band order."""
    from app.metrics import AGENT_BANDS, TOP_BAND

    by: dict[str, list[float]] = {}
    for r in records:
        if r.status == 200:
            by.setdefault(sweep.band_of(pool[r.index].agents), []).append(r.ms)
    order = [name for _, name in AGENT_BANDS] + [TOP_BAND]
    out = {b: quantiles(by[b]) for b in order if b in by}
    ok = [r.ms for r in records if r.status == 200]
    if ok:
        out["all"] = quantiles(ok)
    return out


def verdict(records: Sequence[Record], comparison: dict[str, Any]) -> dict[str, Any]:
    n = len(records)
    ok = sum(r.status == 200 for r in records)
    shed = sum(r.status == 503 and r.retry_after for r in records)
    errors = n - ok - shed
    passed = (n > 0 and errors == 0 and ok >= MIN_OK_SHARE * n
              and not comparison["mismatches"])
    return {"requests": n, "ok": ok, "shed_503": shed, "errors": errors,
            "statuses": dict(sorted({str(r.status): sum(x.status == r.status for x in records)
                                     for r in records}.items())), "passed": passed}


def rss_growth(samples: Sequence[tuple[float, int]], warmup_s: float, window_s: float = 60.0
               ) -> dict[str, float]:
    """Resident memory (bytes) samples ``(t_s, rss)``: median of the first ``window_s`` after
    ``warmup_s`` against the median of the last ``window_s``, and the peak."""
    after = [(t, r) for t, r in samples if t >= warmup_s]
    if len(after) < 2:
        return {}
    first = [r for t, r in after if t < after[0][0] + window_s]
    last = [r for t, r in after if t > after[-1][0] - window_s]
    a, b = float(np.median(first)), float(np.median(last))
    return {"first_mb": a / 1e6, "last_mb": b / 1e6, "peak_mb": max(r for _, r in after) / 1e6,
            "growth": b / a - 1.0}


def read_rss(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def markdown(summary: dict[str, Any]) -> str:
    v, c, m = summary["verdict"], summary["comparison"], summary["machine"]
    lines = [f"Mixed traffic, {summary['started_utc']}: `{summary['command']}`; {m['cpu']}, "
             f"{m['cores']} cores, torch {m['torch']}, commit {m['git_commit']}. "
             f"{summary['users']} users for {summary['duration_s']:.0f} s over a pool of "
             f"{summary['pool']} requests (models {', '.join(summary['models'])}; "
             f"{summary['binary_requests']} binary /v2, {summary.get('grpc_requests', 0)} gRPC "
             "ModelInfer, 1-4 scenes per JSON request, agents "
             f"log-uniform 1-{summary['max_agents']} per scene).", "",
             f"**{v['requests']} requests: {v['ok']} answered 200, {v['shed_503']} shed (503 + "
             f"Retry-After), {v['errors']} errors** ({'passed' if v['passed'] else 'FAILED'}); "
             f"{c['compared']} answers compared with the same request sent alone: "
             f"{len(c['mismatches'])} different, largest difference {c['max_difference_m']:.3g} m.",
             "", "| agents in the request | requests | p50 ms | p95 ms | p99 ms |",
             "|---|---|---|---|---|"]
    for band, q in summary["bands"].items():
        lines.append(f"| {band} | {q['count']} | {q['p50']:.0f} | {q['p95']:.0f} | "
                     f"{q['p99']:.0f} |")
    if summary.get("rss"):
        r = summary["rss"]
        lines += ["", f"Resident memory of the server: {r['first_mb']:.0f} MB (median of the "
                  f"first minute after the {summary['warmup_s']:.0f} s warm-up) -> "
                  f"{r['last_mb']:.0f} MB (last minute), {100 * r['growth']:+.1f} % "
                  f"(at most {100 * MAX_RSS_GROWTH:.0f} %); peak {r['peak_mb']:.0f} MB."]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", type=Path, default=REPO / "model_store")
    p.add_argument("--models", default="ssp-all,slstm-all,ssp-eth")
    p.add_argument("--users", type=int, default=8)
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--warmup-s", type=float, default=5.0,
                   help="requests started before this are not counted")
    p.add_argument("--pool", type=int, default=200)
    p.add_argument("--binary-share", type=float, default=0.125,
                   help="share of binary /v2 infers (one scene each)")
    p.add_argument("--grpc-share", type=float, default=0.125,
                   help="share of gRPC ModelInfer calls (one scene each)")
    p.add_argument("--max-agents", type=int, default=1024)
    p.add_argument("--samples", type=int, default=100, help="answers compared with alone")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--soak", action="store_true",
                   help="sample the server's memory; docs/operations.md's soak block")
    p.add_argument("--no-docs", action="store_true", help="leave docs/ alone")
    p.add_argument("--out", type=Path, default=None)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    models = [m for m in args.models.split(",") if m and (args.store / m).is_dir()]
    binary = [m for m in models if not m.startswith("slstm")]
    started = dt.datetime.now(dt.UTC)
    machine = sweep.machine_info()  # at the start: the commit that runs
    out = args.out or HERE / "results" / (started.strftime("%Y-%m-%d_%H%M%SZ") + "_mixed")
    out.mkdir(parents=True, exist_ok=True)
    pool = build_pool(args.pool, models, binary, (args.binary_share, args.grpc_share),
                      args.max_agents, args.seed)
    rss: list[tuple[float, int]] = []
    gport = added_latency.free_port()
    with added_latency.server(args.store, models, out / "service.log", grpc_port=gport) as (
            proc, port):
        stop = threading.Event()
        t0 = time.perf_counter()

        def sample_rss() -> None:
            while not stop.wait(RSS_EVERY_S):
                r = read_rss(proc.pid)
                if r is not None:
                    rss.append((time.perf_counter() - t0, r))

        sampler = threading.Thread(target=sample_rss, daemon=True)
        if args.soak:
            sampler.start()
        log.info("%d users for %.0f s, pool of %d", args.users, args.duration_s, len(pool))
        records, kept, t_start = run_users(port, pool, args.users, args.duration_s,
                                           args.samples, args.seed, gport)
        stop.set()
        counted = [r for r in records if r.start_s >= args.warmup_s]
        comparison = compare_alone(port, pool, {i: s for i, s in kept.items()}, gport)
    summary = {
        "command": f"python loadtest/mixed_run.py {shlex.join(argv or sys.argv[1:])}".strip(),
        "started_utc": started.strftime("%Y-%m-%d %H:%M UTC"), "machine": machine,
        "models": models, "users": args.users, "duration_s": args.duration_s,
        "warmup_s": args.warmup_s, "pool": len(pool), "max_agents": args.max_agents,
        "binary_requests": sum(r.kind == "binary" for r in pool),
        "grpc_requests": sum(r.kind == "grpc" for r in pool),
        "bands": band_table(counted, pool), "verdict": verdict(counted, comparison),
        "comparison": comparison,
        "rss": rss_growth([(t - (t_start - t0), r) for t, r in rss], args.warmup_s)
        if args.soak else None,
        "rss_samples_mb": [(round(t - (t_start - t0), 1), round(r / 1e6, 1)) for t, r in rss]}
    if args.soak and summary["rss"] and summary["rss"]["growth"] > MAX_RSS_GROWTH:
        summary["verdict"]["passed"] = False
    with open(out / "requests.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["start_s", "user", "kind", "model", "scenes", "agents", "ms", "status"])
        for r in records:
            q = pool[r.index]
            w.writerow([f"{r.start_s:.3f}", r.user, q.kind, q.model, q.scenes, q.agents,
                        f"{r.ms:.2f}", r.status])
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    md = markdown(summary)
    (out / "summary.md").write_text(md)
    print(md)
    if not args.no_docs:
        if args.soak:
            sweep.update_docs(REPO / "docs" / "operations.md", md, "soak")
        else:
            sweep.update_docs(REPO / "docs" / "performance.md", md, "mixed")
    return 0 if summary["verdict"]["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
