"""The load-test sweep: start the service, run locust headless per model, write the results.

    python loadtest/sweep.py                    # full sweep (about 7 minutes, bounded by 15)
    python loadtest/sweep.py --quick            # about 2 minutes, for a smoke check
    python loadtest/sweep.py --models ssp-all --points 1,21,1024 --point-s 30
    python loadtest/sweep.py --prometheus       # + the quantiles a real Prometheus computes

Steps (all on loopback, a free port picked at start):

1. start ``uvicorn app.main:app`` with ``SSP_MODEL_STORE`` = ``--store`` and the models to
   measure, wait for ``/readyz``;
2. per model, a latency sweep: ``loadtest/locustfile.py`` with one user (back-to-back requests,
   so no queueing) for ``--point-s`` seconds per agent count; ``/metrics`` is scraped before and
   after, so the service's own ``ssp_request_duration_seconds`` histogram is reported beside
   locust's client-side numbers;
3. per model, throughput at saturation: ``--sat-users`` users sending ``--sat-agents``-agent
   scenes for ``--sat-s`` seconds, with dynamic batching on, then again after restarting the
   service with ``SSP_BATCHING=false``; with ``--sat-workers W`` (``make loadtest``: 2) once
   more, batching on, as ``W`` worker processes of one torch thread each (docs/operations.md);
4. the added latency of 1023 more agents, JSON ``/predict``, the binary ``/v2`` path and
   Social-LSTM, interleaved (``loadtest/added_latency.py``, ``--latency-calls`` per point, its
   own service; ``added_latency.json``);
5. the stage benchmark, ``bench/bench_stages.py`` at 1 and 1024 agents for both request paths
   (``--stage-repeats``; ``loadtest/stages.py``; ``stages.md``);
6. stop the service and write ``loadtest/results/<UTC date_time>/``: locust's CSVs and one raw
   per-request CSV per run (``*_raw.csv``), ``summary.md`` (machine, models, p50/p95/p99 per
   agent count and model, the ratio p50(largest)/p50(smallest) per model, throughput with
   batching on/off), ``summary.json`` and ``latency.png`` (latency against agent count, log x).

With ``--prometheus`` a local Prometheus (the OS package, ``deploy/prometheus/`` config and rules)
scrapes each service every ``--prometheus-scrape-s`` seconds, and the p50/p95/p99 that its
``histogram_quantile`` gives for each point's span are written beside locust's
(``summary.json`` ``prometheus_ms``, a table in ``summary.md``; ``loadtest/promstats.py``).

Percentiles are exact order statistics of the raw per-request times (locust's own CSVs round
them), excluding the warm-up requests of each point. ``--update-docs docs/performance.md``
replaces the block between ``<!-- loadtest:begin -->`` and ``<!-- loadtest:end -->`` there with
``summary.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime as dt
import json
import logging
import math
import os
import platform
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import added_latency
import numpy as np
import promstats
import stages

log = logging.getLogger("loadtest.sweep")

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
LOCUSTFILE = HERE / "locustfile.py"
POINTS = (1, 4, 21, 64, 256, 1024)
NAME_RE = re.compile(r"^/predict \[agents=(\d+)\]( warmup)?$")
BEGIN, END = "<!-- loadtest:begin -->", "<!-- loadtest:end -->"
LOOPBACK = "127.0.0.1"
STARTUP_S = 15.0  # time estimate per service start (torch import, model load, warm-up)
RUN_OVERHEAD_S = 5.0  # time estimate per locust start (imports, building the bodies)


# --- results: pure functions (tested in tests/test_loadtest.py) ------------------------------

@dataclass
class PointStats:
    """Client-side latency of one sweep point (milliseconds)."""

    agents: int
    requests: int
    failures: int
    p50: float
    p95: float
    p99: float
    mean: float
    rps: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def read_raw(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a raw per-request CSV written by the locustfile (``start_s,name,ms,ok,bytes``)."""
    with open(path, newline="") as f:
        return [{"start_s": float(r["start_s"]), "name": r["name"], "ms": float(r["ms"]),
                 "ok": r["ok"] == "1", "bytes": int(r["bytes"] or 0)} for r in csv.DictReader(f)]


def latency_table(rows: Sequence[dict[str, Any]]) -> dict[int, PointStats]:
    """Per agent count: requests, failures and p50/p95/p99/mean of the successful requests,
    and their rate over the point's span; warm-up requests are left out. Percentiles are
    linear-interpolated order statistics (numpy's default)."""
    by_n: dict[int, list[dict[str, Any]]] = {}
    for r in rows:
        m = NAME_RE.match(r["name"])
        if m is None or m.group(2):
            continue
        by_n.setdefault(int(m.group(1)), []).append(r)
    out: dict[int, PointStats] = {}
    for n in sorted(by_n):
        rs = by_n[n]
        ok = np.array([r["ms"] for r in rs if r["ok"]], dtype=np.float64)
        starts = np.array([r["start_s"] for r in rs if r["ok"]], dtype=np.float64)
        if len(ok):
            p50, p95, p99 = (float(v) for v in np.percentile(ok, [50, 95, 99]))
            span = float(starts.max() + ok[starts.argmax()] / 1e3 - starts.min())
            rps = len(ok) / span if span > 0 else float("nan")
            mean = float(ok.mean())
        else:
            p50 = p95 = p99 = mean = rps = float("nan")
        out[n] = PointStats(n, len(rs), len(rs) - len(ok), p50, p95, p99, mean, rps)
    return out


def p50_ratio(table: dict[int, PointStats], hi: int | None = None, lo: int | None = None
              ) -> float:
    """``p50(hi) / p50(lo)`` (default: the largest and the smallest agent count measured)."""
    if not table:
        return float("nan")
    hi = max(table) if hi is None else hi
    lo = min(table) if lo is None else lo
    return table[hi].p50 / table[lo].p50


def throughput(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Scenes per second of a saturation run (one scene per request): successful non-warm-up
    requests over the time from the first one's start to the last one's end."""
    tab = latency_table(rows)
    n_ok = sum(s.requests - s.failures for s in tab.values())
    n_fail = sum(s.failures for s in tab.values())
    ok = [r for r in rows if r["ok"] and (m := NAME_RE.match(r["name"])) and not m.group(2)]
    if not ok:
        return {"scenes_per_s": float("nan"), "requests": 0, "failures": n_fail,
                "p50_ms": float("nan"), "p95_ms": float("nan")}
    t0 = min(r["start_s"] for r in ok)
    t1 = max(r["start_s"] + r["ms"] / 1e3 for r in ok)
    p50, p95 = (float(v) for v in np.percentile([r["ms"] for r in ok], [50, 95]))
    return {"scenes_per_s": n_ok / (t1 - t0) if t1 > t0 else float("nan"), "requests": n_ok,
            "failures": n_fail, "p50_ms": p50, "p95_ms": p95}


def parse_histogram(text: str, name: str = "ssp_request_duration_seconds"
                    ) -> dict[str, dict[float, float]]:
    """Cumulative bucket counts ``{agents band: {le: count}}`` of a Prometheus histogram."""
    out: dict[str, dict[float, float]] = {}
    pat = re.compile(r"^" + re.escape(name) + r"_bucket\{(.*)\} (\S+)$")
    for line in text.splitlines():
        m = pat.match(line)
        if not m:
            continue
        labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
        le = float("inf") if labels["le"] == "+Inf" else float(labels["le"])
        out.setdefault(labels.get("agents", ""), {})[le] = float(m.group(2))
    return out


def histogram_quantile(q: float, buckets: dict[float, float]) -> float:
    """Quantile from cumulative buckets, linear within a bucket (as Prometheus does); the last
    finite bound when it falls in +Inf; NaN without observations."""
    les = sorted(buckets)
    total = buckets[les[-1]] if les else 0.0
    if total <= 0:
        return float("nan")
    rank = q * total
    prev_le, prev_c = 0.0, 0.0
    for le in les:
        c = buckets[le]
        if c >= rank:
            if math.isinf(le):
                return prev_le
            if c == prev_c:
                return le
            return prev_le + (le - prev_le) * (rank - prev_c) / (c - prev_c)
        prev_le, prev_c = le, c
    return prev_le


def histogram_delta(before: dict[str, dict[float, float]], after: dict[str, dict[float, float]]
                    ) -> dict[str, dict[float, float]]:
    """``after - before`` per band and bucket (what one run added)."""
    return {band: {le: c - before.get(band, {}).get(le, 0.0) for le, c in b.items()}
            for band, b in after.items()}


def _f(x: float, nd: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def markdown_latency(tables: dict[str, dict[int, PointStats]],
                     server: dict[str, dict[int, float]] | None = None) -> str:
    """Markdown: one row per (model, agent count) with p50/p95/p99/mean (ms), requests,
    failures, and the service-side p50 from its histogram when given."""
    head = "| model | agents | requests | failures | p50 ms | p95 ms | p99 ms | mean ms |"
    sep = "|---|---:|---:|---:|---:|---:|---:|---:|"
    if server:
        head += " server p50 ms (histogram) |"
        sep += "---:|"
    lines = [head, sep]
    for model, tab in tables.items():
        for n, s in tab.items():
            row = (f"| {model} | {n} | {s.requests} | {s.failures} | {_f(s.p50)} | {_f(s.p95)} "
                   f"| {_f(s.p99)} | {_f(s.mean)} |")
            if server:
                row += f" {_f(server.get(model, {}).get(n, float('nan')))} |"
            lines.append(row)
    return "\n".join(lines)


def markdown_ratios(tables: dict[str, dict[int, PointStats]]) -> str:
    lines = ["| model | p50 at fewest agents (ms) | p50 at most agents (ms) | ratio |",
             "|---|---:|---:|---:|"]
    for model, tab in tables.items():
        if not tab:
            continue
        lo, hi = min(tab), max(tab)
        lines.append(f"| {model} | {_f(tab[lo].p50)} ({lo}) | {_f(tab[hi].p50)} ({hi}) | "
                     f"{_f(p50_ratio(tab), 3)} |")
    return "\n".join(lines)


def markdown_throughput(sat: dict[str, dict[str, dict[str, float]]], users: int, agents: int
                        ) -> str:
    lines = [f"Saturation: {users} users back to back, {agents}-agent scenes, one scene per "
             "request.", "",
             "| model | batching | scenes/s | requests | failures | p50 ms | p95 ms |",
             "|---|---|---:|---:|---:|---:|---:|"]
    prom = any("prometheus_p50_ms" in r for modes in sat.values() for r in modes.values())
    if prom:
        lines[-2] += " p50 ms (Prometheus) | p95 ms (Prometheus) |"
        lines[-1] += "---:|---:|"
    nan = float("nan")
    for model, modes in sat.items():
        for mode, r in modes.items():
            row = (f"| {model} | {mode} | {_f(r['scenes_per_s'], 2)} | {r['requests']} | "
                   f"{r['failures']} | {_f(r['p50_ms'])} | {_f(r.get('p95_ms', nan))} |")
            if prom:
                row += (f" {_f(r.get('prometheus_p50_ms', nan))} |"
                        f" {_f(r.get('prometheus_p95_ms', nan))} |")
            lines.append(row)
    return "\n".join(lines)


def plot_latency(tables: dict[str, dict[int, PointStats]], path: Path, title: str) -> None:
    """PNG: p50 (solid) and p95 (dashed) against agent count per model, log x axis (log y as
    well when the values span more than 20x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    vals = []
    for model, tab in tables.items():
        xs = sorted(tab)
        p50 = [tab[n].p50 for n in xs]
        p95 = [tab[n].p95 for n in xs]
        line, = ax.plot(xs, p50, "o-", label=f"{model} p50")
        ax.plot(xs, p95, "--", color=line.get_color(), alpha=0.6, label=f"{model} p95")
        vals += [v for v in p50 + p95 if math.isfinite(v) and v > 0]
    ax.set_xscale("log")
    if vals and max(vals) / min(vals) > 20:
        ax.set_yscale("log")
    ax.set_xlabel("agents per request (one scene, one 25.6 m window)")
    ax.set_ylabel("latency, client side (ms)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def band_of(n: int) -> str:
    """The service's ``agents`` label for ``n`` agents (app.metrics.agents_band)."""
    from app.metrics import agents_band

    return agents_band(n)


# --- running ------------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def _get(url: str, timeout: float = 5.0) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:  # noqa: S310 - loopback only
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


@contextlib.contextmanager
def service(store: Path, models: list[str], batching: bool, log_path: Path,
            ready_timeout_s: float = 180.0, extra_env: dict[str, str] | None = None,
            workers: int = 1) -> Iterator[str]:
    """Run ``uvicorn app.main:app`` on a free loopback port (``python -m app`` with
    ``SSP_WORKERS`` = ``workers`` when > 1); yields its base URL."""
    port = free_port()
    env = dict(os.environ)
    env.update({"SSP_MODEL_STORE": str(store), "SSP_DEFAULT_MODEL": models[0],
                "SSP_LOAD_MODELS": ",".join(models), "SSP_BATCHING": str(batching).lower(),
                "SSP_LOG_LEVEL": "warning"})
    env.update(extra_env or {})
    cmd = [sys.executable, "-m", "uvicorn", "app.main:app", "--host", LOOPBACK, "--port",
           str(port), "--log-level", "warning"]
    if workers > 1:  # the multi-worker launcher (make serve, the image)
        env.update({"SSP_WORKERS": str(workers), "HOST": LOOPBACK, "PORT": str(port)})
        env.pop("PROMETHEUS_MULTIPROC_DIR", None)  # a fresh one per service
        cmd = [sys.executable, "-m", "app"]
    url = f"http://{LOOPBACK}:{port}"
    logf = open(log_path, "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=logf, stderr=subprocess.STDOUT)
    log.info("service pid %d on %s (batching %s)", proc.pid, url, batching)
    try:
        t0 = time.time()
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"service exited with {proc.returncode}; see {log_path}")
            try:
                code, body = _get(url + "/readyz?all=true", 2.0)  # every model
            except OSError:
                code, body = 0, ""
            if code == 200:
                break
            if code == 503 and '"error"' in body:
                raise RuntimeError(f"service failed to load models: {body}")
            if time.time() - t0 > ready_timeout_s:
                raise TimeoutError(f"service not ready after {ready_timeout_s} s: {body}")
            time.sleep(0.5)
        log.info("service ready in %.1f s", time.time() - t0)
        yield url
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        logf.close()


def run_locust(url: str, prefix: Path, model: str, points: Sequence[int], users: int,
               point_s: float, warmup_s: float) -> list[dict[str, Any]]:
    """One headless locust run of the sweep shape; returns the raw rows."""
    raw = prefix.with_name(prefix.name + "_raw.csv")
    env = dict(os.environ)
    env.update({"LOADTEST_MODEL": model, "LOADTEST_POINTS": ",".join(map(str, points)),
                "LOADTEST_USERS": str(users), "LOADTEST_POINT_S": str(point_s),
                "LOADTEST_WARMUP_S": str(warmup_s), "LOADTEST_RAW_CSV": str(raw)})
    cmd = [sys.executable, "-m", "locust", "-f", str(LOCUSTFILE), "--headless", "--host", url,
           "--csv", str(prefix), "--only-summary", "--loglevel", "WARNING",
           "--exit-code-on-error", "0"]
    budget = len(points) * point_s + 60.0
    log.info("locust %s: %s agents, %d users, %.0f s per point", model, list(points), users,
             point_s)
    with open(prefix.with_name(prefix.name + "_locust.log"), "w") as lf:
        subprocess.run(cmd, cwd=REPO, env=env, stdout=lf, stderr=subprocess.STDOUT,
                       timeout=budget, check=True)
    return read_raw(raw)


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem_gib = float("nan")
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gib = int(line.split()[1]) / 2**20
    try:
        import torch

        torch_v, threads = torch.__version__, torch.get_num_threads()
    except ImportError:  # pragma: no cover
        torch_v, threads = "n/a", 0
    try:
        commit = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                                         text=True, stderr=subprocess.DEVNULL).strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return {"cpu": cpu, "cores": os.cpu_count(), "mem_gib": round(mem_gib, 1),
            "python": platform.python_version(), "torch": torch_v,
            "torch_threads_default": threads, "os": platform.platform(), "git_commit": commit}


def estimate_s(n_models: int, n_points: int, point_s: float, sat_s: float, sat: bool,
               sat_workers: int = 0) -> float:
    """Expected wall time of a sweep (seconds), checked against ``--max-minutes``."""
    sat_modes = (3 if sat_workers > 1 else 2) if sat else 0  # service starts: one per mode
    starts = max(1, sat_modes)
    runs = n_models * (1 + sat_modes)
    return (n_models * n_points * point_s + sat_modes * n_models * sat_s
            + starts * STARTUP_S + runs * RUN_OVERHEAD_S)


def _parse_points(text: str) -> list[int]:
    pts = [int(x) for x in text.split(",") if x.strip()]
    if not pts or min(pts) < 1:
        raise argparse.ArgumentTypeError(f"bad agent counts {text!r}")
    return pts


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--store", default="model_store", help="model store (SSP_MODEL_STORE)")
    p.add_argument("--models", default="ssp-all,slstm-all",
                   help="comma-separated models to measure (missing ones are skipped)")
    p.add_argument("--points", type=_parse_points, default=list(POINTS))
    p.add_argument("--point-s", type=float, default=20.0, help="seconds per agent count")
    p.add_argument("--warmup-s", type=float, default=3.0, help="warm-up seconds per point")
    p.add_argument("--sat-users", type=int, default=8, help="users of the saturation runs")
    p.add_argument("--sat-agents", type=int, default=21, help="agents per scene (saturation)")
    p.add_argument("--sat-s", type=float, default=20.0, help="seconds per saturation run")
    p.add_argument("--no-saturation", action="store_true", help="skip the throughput runs")
    p.add_argument("--quick", action="store_true",
                   help="short points (5 s, 1.5 s warm-up) and saturation runs (6 s): ~2 min")
    p.add_argument("--max-minutes", type=float, default=15.0,
                   help="refuse to start a sweep estimated longer than this")
    p.add_argument("--out", default=None, help="results directory (default "
                   "loadtest/results/<UTC date_time>)")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes of the service (python -m app, SSP_WORKERS)")
    p.add_argument("--sat-workers", type=int, default=0, metavar="W",
                   help="also a saturation run, batching on, with W worker processes of one "
                        "torch thread each (the 2-core pod of docs/operations.md: 2; 0 or 1: "
                        "none)")
    p.add_argument("--prometheus", action="store_true",
                   help="run a local Prometheus (OS package) scraping the service and report "
                        "its quantiles beside locust's")
    p.add_argument("--prometheus-scrape-s", type=float, default=1.0,
                   help="scrape interval of that Prometheus (s)")
    p.add_argument("--latency-calls", type=int, default=40,
                   help="calls per point of loadtest/added_latency.py (0: not run; --quick: 8)")
    p.add_argument("--stage-repeats", type=int, default=20,
                   help="repeats of bench/bench_stages.py at 1 and 1024 agents, after the "
                        "service is stopped (0: not run; --quick: 2)")
    p.add_argument("--update-docs", default=None, metavar="MD",
                   help=f"replace the {BEGIN}...{END} block of this file with summary.md")
    return p


def latency_sweep(args: argparse.Namespace, url: str, prom: Any, out: Path, m: str
                  ) -> tuple[dict[int, PointStats], dict[int, float], dict[int, Any] | None]:
    """One model's latency sweep: locust's table, the p50 of the service's histogram delta
    per point, and Prometheus' quantiles per point (None without ``--prometheus``)."""
    _, before = _get(url + "/metrics")
    rows = run_locust(url, out / f"{m}_sweep", m, args.points, 1, args.point_s, args.warmup_s)
    promq = (promstats.point_quantiles(prom, rows, NAME_RE, args.prometheus_scrape_s)
             if prom is not None else None)
    _, after = _get(url + "/metrics")
    (out / f"{m}_metrics.txt").write_text(after)
    table = latency_table(rows)
    delta = histogram_delta(parse_histogram(before), parse_histogram(after))
    server = {n: 1e3 * histogram_quantile(0.5, delta.get(band_of(n), {})) for n in table}
    log.info("%s: p50 %s ms", m, {n: round(s.p50, 1) for n, s in table.items()})
    return table, server, promq


def saturation(args: argparse.Namespace, url: str, prom: Any, prefix: Path, m: str
               ) -> dict[str, float]:
    """One saturation run's throughput (and Prometheus' p50 with ``--prometheus``)."""
    rows = run_locust(url, prefix, m, [args.sat_agents], args.sat_users, args.sat_s,
                      args.warmup_s)
    res = throughput(rows)
    if prom is not None:
        q = promstats.point_quantiles(prom, rows, NAME_RE, args.prometheus_scrape_s)
        for k in ("p50", "p95"):
            res[f"prometheus_{k}_ms"] = q.get(args.sat_agents, {}).get(k, float("nan"))
    return res


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.quick:
        args.point_s, args.warmup_s, args.sat_s = 5.0, 1.5, 6.0
        args.latency_calls = min(args.latency_calls, 8)
        args.stage_repeats = min(args.stage_repeats, 2)
    from app.store import resolve_store

    store = resolve_store(Path(args.store))
    wanted = [m.strip() for m in args.models.split(",") if m.strip()]
    models = [m for m in wanted if (store / m / "manifest.json").is_file()]
    missing = [m for m in wanted if m not in models]
    for m in missing:
        log.warning("model %s not in %s: skipped", m, store)
    if not models:
        log.error("none of %s in %s", wanted, store)
        return 2
    sat = not args.no_saturation
    est = estimate_s(len(models), len(args.points), args.point_s, args.sat_s, sat,
                     args.sat_workers)
    est += added_latency.estimate_s(args.latency_calls)
    est += stages.ESTIMATE_S if args.stage_repeats > 0 else 0.0
    if est > args.max_minutes * 60:
        log.error("estimated %.1f min > --max-minutes %.1f", est / 60, args.max_minutes)
        return 2
    stamp = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d_%H%M%SZ")
    out = Path(args.out) if args.out else HERE / "results" / stamp
    out.mkdir(parents=True, exist_ok=True)
    log.info("sweep of %s, estimated %.1f min, results in %s", models, est / 60, out)
    t_start = time.time()
    manifests = {m: json.loads((store / m / "manifest.json").read_text()) for m in models}
    tables: dict[str, dict[int, PointStats]] = {}
    server: dict[str, dict[int, float]] = {}
    satr: dict[str, dict[str, dict[str, float]]] = {m: {} for m in models}
    promq: dict[str, dict[int, dict[str, Any]]] = {}
    scrape_s = args.prometheus_scrape_s
    with (service(store, models, True, out / "service_batching-on.log",
                  workers=args.workers) as url,
          promstats.prometheus_for(url, out / "prometheus_batching-on.log", args.prometheus,
                                   scrape_s) as prom):
        for m in models:
            tables[m], server[m], q = latency_sweep(args, url, prom, out, m)
            if q is not None:
                promq[m] = q
        if sat:
            for m in models:
                satr[m]["on"] = saturation(args, url, prom, out / f"{m}_sat_batching-on", m)
    if sat:
        with (service(store, models, False, out / "service_batching-off.log",
                      workers=args.workers) as url,
              promstats.prometheus_for(url, out / "prometheus_batching-off.log",
                                       args.prometheus, scrape_s) as prom):
            for m in models:
                satr[m]["off"] = saturation(args, url, prom, out / f"{m}_sat_batching-off", m)
    if sat and args.sat_workers > 1:
        w = args.sat_workers
        env = {"SSP_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1"}
        with (service(store, models, True, out / f"service_{w}-workers.log", extra_env=env,
                      workers=w) as url,
              promstats.prometheus_for(url, out / f"prometheus_{w}-workers.log",
                                       args.prometheus, scrape_s) as prom):
            for m in models:
                satr[m][f"on, {w} workers"] = saturation(args, url, prom,
                                                         out / f"{m}_sat_{w}-workers", m)
    added = added_latency.for_sweep(store, manifests, args.latency_calls, out)
    stage_md = stages.stage_tables(store, manifests, args.stage_repeats, out)
    elapsed = time.time() - t_start
    info = machine_info()
    plot_latency(tables, out / "latency.png",
                 f"POST /predict, 1 user, {info['cpu']} ({info['cores']} cores)")
    command = "python loadtest/sweep.py " + " ".join(shlex.quote(a) for a in (argv or
                                                                              sys.argv[1:]))
    summary = {"command": command, "utc": stamp, "elapsed_s": round(elapsed, 1),
               "machine": info, "missing_models": missing,
               "settings": {"points": args.points, "point_s": args.point_s,
                            "warmup_s": args.warmup_s, "sat_users": args.sat_users,
                            "sat_agents": args.sat_agents, "sat_s": args.sat_s,
                            "workers": args.workers, "sat_workers": args.sat_workers,
                            "latency_calls": args.latency_calls,
                            "stage_repeats": args.stage_repeats},
               "models": {m: {"version": manifests[m].get("version"),
                              "kind": manifests[m].get("kind", "ssp"),
                              "variant": manifests[m].get("variant"),
                              "params": manifests[m].get("params"),
                              "model_sha256": manifests[m].get("model_sha256")}
                          for m in models},
               "latency_ms": {m: {str(n): s.to_dict() for n, s in t.items()}
                              for m, t in tables.items()},
               "server_p50_ms": {m: {str(n): v for n, v in s.items()} for m, s in server.items()},
               "p50_ratio": {m: p50_ratio(t) for m, t in tables.items()},
               "throughput": satr if sat else {},
               "prometheus_ms": {m: {str(n): v for n, v in q.items()} for m, q in promq.items()},
               "added_latency": added, "stages_md": stage_md}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    md = render_summary(summary, tables, server, satr if sat else {}, out, "latency.png", promq)
    (out / "summary.md").write_text(md)
    if args.update_docs:
        docs = Path(args.update_docs)
        img = os.path.relpath(out / "latency.png", docs.resolve().parent)
        update_docs(docs, render_summary(summary, tables, server, satr if sat else {}, out,
                                         img, promq))
    sys.stdout.write(md + "\n")
    log.info("done in %.1f min: %s", elapsed / 60, out)
    return 0


def render_summary(summary: dict[str, Any], tables: dict[str, dict[int, PointStats]],
                   server: dict[str, dict[int, float]],
                   sat: dict[str, dict[str, dict[str, float]]], out: Path, image: str,
                   prom: dict[str, dict[int, dict[str, Any]]] | None = None) -> str:
    """The markdown report of a sweep (``image``: path of latency.png from the document)."""
    mi = summary["machine"]
    st = summary["settings"]
    try:
        rel = out.resolve().relative_to(REPO)
    except ValueError:
        rel = out
    lines = [f"Run `{summary['command']}` at {summary['utc']} (git {mi['git_commit']}), "
             f"{summary['elapsed_s'] / 60:.1f} min; results in `{rel}/`.", "",
             f"Machine: {mi['cpu']}, {mi['cores']} cores, {mi['mem_gib']} GiB, "
             f"{mi['os']}, Python {mi['python']}, torch {mi['torch']} "
             f"({mi['torch_threads_default']} threads by default). Locust runs on the same "
             "machine as the service.", "",
             "Models: " + ", ".join(f"`{m}` v{d['version']} ({d['kind']}, {d['params']} params)"
                                    for m, d in summary["models"].items()), ""]
    if summary["missing_models"]:
        lines += [f"Not measured (absent from the store): {summary['missing_models']}.", ""]
    lines += [f"Latency: 1 user, back-to-back requests, {st['point_s']:g} s per agent count, the "
              f"first {st['warmup_s']:g} s of each left out; one scene per request, real ETH/UCY "
              "tracks inside a 19 m box (one raster window). Client-side times (locust), "
              "milliseconds; the last column is the service's own "
              "`ssp_request_duration_seconds` histogram (bucket-interpolated, warm-up "
              "included).", "", markdown_latency(tables, server), "",
              "Ratio p50(most agents) / p50(fewest agents):", "", markdown_ratios(tables), "",
              f"![latency against agent count]({image})", ""]
    if summary.get("added_latency"):
        lines += added_latency.markdown_section(summary["added_latency"])
    if summary.get("stages_md"):
        lines += ["Where the time goes, in process (`bench/bench_stages.py --agents 1,1024 "
                  f"--batches 1,16 --repeats {st.get('stage_repeats')}`, the service stopped; "
                  "`path` json is `POST /predict`, binary `POST /v2/models/{name}/infer`):", "",
                  summary["stages_md"].rstrip(), ""]
    if prom:
        lines += ["Server side as a real Prometheus computes it (`--prometheus`: "
                  "`histogram_quantile` of `ssp_request_duration_seconds` over each point's "
                  "span, warm-up left out to one scrape interval), beside locust's client-side "
                  "numbers, ms:", "", promstats.markdown_prometheus(tables, prom), ""]
    if sat:
        w = st.get("sat_workers", 0)
        more = (f"; `on, {w} workers`: batching on, `SSP_WORKERS={w}` processes of one torch "
                "thread each, the pod of docs/operations.md" if w and w > 1 else "")
        lines += ["Throughput at saturation, one worker process, dynamic batching on "
                  "(`SSP_BATCHING=true`) and off (`SSP_BATCHING=false`, service restarted)"
                  + more + ":", "",
                  markdown_throughput(sat, st["sat_users"], st["sat_agents"]), ""]
    return "\n".join(lines)


def update_docs(path: Path, md: str, block: str = "loadtest") -> None:
    """Replace the text between the ``<!-- {block}:begin -->`` and ``<!-- {block}:end -->``
    markers of ``path`` with ``md``."""
    begin, end = f"<!-- {block}:begin -->", f"<!-- {block}:end -->"
    text = path.read_text()
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{path} has no {begin} ... {end} block")
    path.write_text(text[: i + len(begin)] + "\n" + md.rstrip() + "\n" + text[j:])
    log.info("updated %s", path)


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
