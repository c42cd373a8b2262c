"""Server-side quantiles from a real Prometheus during the sweep (``sweep.py --prometheus``).

A local Prometheus (``tools/prom_local.py``: the OS package, ``deploy/prometheus/`` rules)
scrapes the sweep's service every ``scrape_s`` seconds. After each locust run, for every sweep
point, ``histogram_quantile`` of ``ssp_request_duration_seconds`` over the span of that point's
non-warm-up requests (wall-clock times from the raw CSV; one scrape interval of slack at each
edge) is read back through the HTTP API. Each sweep point has its own ``agents`` band, so the
band's quantiles are the point's; two points in one band share a span's numbers (flagged).
"""

from __future__ import annotations

import contextlib
import math
import re
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.prom_local import LocalPrometheus, quantiles_between  # noqa: E402

QS = (0.5, 0.95, 0.99)


@contextlib.contextmanager
def prometheus_for(url: str, log_path: Path, enabled: bool, scrape_s: float = 1.0
                   ) -> Iterator[LocalPrometheus | None]:
    """A Prometheus scraping the service at ``url`` while the block runs (None if disabled)."""
    if not enabled:
        yield None
        return
    target = url.split("://", 1)[-1]
    with LocalPrometheus([target], scrape_interval=f"{scrape_s:g}s", log_path=log_path) as p:
        p.wait_for('up{job="ssp-serve"} == 1', timeout_s=10 * scrape_s + 5)
        yield p


def point_spans(rows: Sequence[dict[str, Any]], name_re: re.Pattern[str]
                ) -> dict[int, tuple[float, float]]:
    """Per agent count: (first start, last end) in unix seconds of its successful non-warm-up
    requests (``start_s`` of the raw CSV is locust's wall-clock start time)."""
    spans: dict[int, tuple[float, float]] = {}
    for r in rows:
        m = name_re.match(r["name"])
        if m is None or m.group(2) or not r["ok"]:
            continue
        n, t0, t1 = int(m.group(1)), r["start_s"], r["start_s"] + r["ms"] / 1e3
        lo, hi = spans.get(n, (t0, t1))
        spans[n] = (min(lo, t0), max(hi, t1))
    return spans


def point_quantiles(prom: LocalPrometheus, rows: Sequence[dict[str, Any]],
                    name_re: re.Pattern[str], scrape_s: float = 1.0) -> dict[int, dict[str, Any]]:
    """``{agents: {"p50": ms, "p95": ms, "p99": ms, "band": str, "shared_band": bool}}`` as
    Prometheus computes them (NaN where it saw no request of the band in the span)."""
    from app.metrics import agents_band

    spans = point_spans(rows, name_re)
    if spans:  # the scrape after the last request has to have happened
        time.sleep(max(0.0, max(t1 for _, t1 in spans.values()) + 2 * scrape_s - time.time()))
    bands = [agents_band(n) for n in spans]
    out: dict[int, dict[str, Any]] = {}
    for n, (t0, t1) in spans.items():
        band = agents_band(n)
        q = quantiles_between(prom, t0, t1, QS, step_s=scrape_s).get(band, {})
        out[n] = {f"p{round(x * 100)}": 1e3 * q.get(x, math.nan) for x in QS}
        out[n].update(band=band, shared_band=bands.count(band) > 1)
    return out


def _f(x: float) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.1f}"


def markdown_prometheus(tables: dict[str, dict[int, Any]],
                        prom: dict[str, dict[int, dict[str, Any]]]) -> str:
    """Markdown: locust's p50/p95/p99 beside Prometheus' for every (model, agent count)."""
    lines = ["| model | agents | p50 locust | p50 Prometheus | p95 locust | p95 Prometheus "
             "| p99 locust | p99 Prometheus |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for model, tab in tables.items():
        for n, s in tab.items():
            p = prom.get(model, {}).get(n, {})
            flag = " (band shared)" if p.get("shared_band") else ""
            lines.append(f"| {model} | {n}{flag} | {_f(s.p50)} | {_f(p.get('p50', math.nan))} "
                         f"| {_f(s.p95)} | {_f(p.get('p95', math.nan))} | {_f(s.p99)} "
                         f"| {_f(p.get('p99', math.nan))} |")
    return "\n".join(lines)
