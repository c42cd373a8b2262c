"""A local Prometheus (the OS package) with ``deploy/prometheus/`` config: ``make monitor``, the
load test's server-side quantiles (``loadtest/sweep.py --prometheus``) and the tests.

    python tools/prom_local.py --target 127.0.0.1:8000 --listen 127.0.0.1:9090   # make monitor
    python tools/prom_local.py --target 127.0.0.1:8000 --duration 600            # stops itself
    python tools/prom_local.py --write-prometheusrule   # deploy/k8s/prometheusrule.yaml from rules

``LocalPrometheus`` renders ``deploy/prometheus/prometheus.yml`` with the given scrape targets and
interval (rule files made absolute) into a temporary directory, starts ``prometheus`` on a
loopback port with its own data directory, waits until it is ready and stops it on exit (SIGTERM,
then SIGKILL). ``query`` runs an instant query through the HTTP API and raises on any error.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
PROM_DIR = REPO / "deploy" / "prometheus"
CONFIG = PROM_DIR / "prometheus.yml"
JOB = "ssp-serve"
INSTALL_HINT = ("the OS package prometheus is not installed: `make monitor` installs it, or "
                "`apt-get install -y prometheus`")


PROMETHEUS_RULE = REPO / "deploy" / "k8s" / "prometheusrule.yaml"
RULE_FILES = ("recording.yml", "alerts.yml")


def prometheus_rule_text() -> str:
    """deploy/k8s/prometheusrule.yaml: the groups of deploy/prometheus/rules/ as a
    prometheus-operator PrometheusRule."""
    groups = [g for f in RULE_FILES
              for g in yaml.safe_load((PROM_DIR / "rules" / f).read_text())["groups"]]
    doc = {"apiVersion": "monitoring.coreos.com/v1", "kind": "PrometheusRule",
           "metadata": {"name": JOB, "labels": {"app.kubernetes.io/name": JOB}},
           "spec": {"groups": groups}}

    class Dumper(yaml.SafeDumper):
        pass

    Dumper.add_representer(str, lambda d, v: d.represent_scalar(
        "tag:yaml.org,2002:str", v, style="|" if "\n" in v else None))
    head = ("# deploy/prometheus/rules/{recording,alerts}.yml for prometheus-operator, written\n"
            "# by `python tools/prom_local.py --write-prometheusrule` (checked by the tests).\n")
    return head + yaml.dump(doc, Dumper=Dumper, sort_keys=False, width=200)


class PrometheusError(RuntimeError):
    """A query or the server itself failed."""


def find_binary(name: str = "prometheus") -> str:
    path = shutil.which(name)
    if path is None:
        raise FileNotFoundError(f"{name}: {INSTALL_HINT}")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def render_config(targets: list[str], scrape_interval: str | None = None,
                  rule_files: bool = True) -> dict[str, Any]:
    """``deploy/prometheus/prometheus.yml`` with the ssp-serve job scraping ``targets`` every
    ``scrape_interval`` (rules evaluated as often) and absolute rule file paths."""
    cfg = yaml.safe_load(CONFIG.read_text())
    if scrape_interval:
        cfg["global"]["scrape_interval"] = scrape_interval
        cfg["global"]["evaluation_interval"] = scrape_interval
        for job in cfg["scrape_configs"]:
            job.pop("scrape_timeout", None)  # must not exceed the interval
    jobs = [j for j in cfg["scrape_configs"] if j["job_name"] == JOB]
    if len(jobs) != 1:
        raise ValueError(f"{CONFIG}: expected one scrape job {JOB!r}")
    jobs[0]["static_configs"] = [{"targets": list(targets)}]
    cfg["rule_files"] = ([str((PROM_DIR / f).resolve()) for f in cfg.get("rule_files", [])]
                         if rule_files else [])
    return cfg


class LocalPrometheus:
    """``with LocalPrometheus(["127.0.0.1:8000"]) as prom: prom.query("up")``."""

    def __init__(self, targets: list[str], listen: str | None = None,
                 data_dir: Path | None = None, scrape_interval: str = "1s",
                 log_path: Path | None = None, ready_timeout_s: float = 30.0) -> None:
        self.targets = targets
        self.listen = listen or f"127.0.0.1:{free_port()}"
        self.url = f"http://{self.listen}"
        self.scrape_interval = scrape_interval
        self.ready_timeout_s = ready_timeout_s
        self._tmp = tempfile.TemporaryDirectory(prefix="ssp-prom-")
        self.data_dir = data_dir or Path(self._tmp.name) / "data"
        self.log_path = log_path or Path(self._tmp.name) / "prometheus.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> LocalPrometheus:
        binary = find_binary()
        cfg_path = Path(self._tmp.name) / "prometheus.yml"
        cfg_path.write_text(yaml.safe_dump(render_config(self.targets, self.scrape_interval)))
        cmd = [binary, f"--config.file={cfg_path}", f"--storage.tsdb.path={self.data_dir}",
               f"--web.listen-address={self.listen}", "--log.level=warn"]
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)
        t_end = time.time() + self.ready_timeout_s
        while time.time() < t_end:
            if self.proc.poll() is not None:
                raise PrometheusError(f"prometheus exited with {self.proc.returncode}: "
                                      f"{self.log_path.read_text()[-2000:]}")
            try:
                with urllib.request.urlopen(self.url + "/-/ready", timeout=2) as r:
                    if r.status == 200:
                        return self
            except (urllib.error.URLError, OSError):
                pass
            time.sleep(0.2)
        self.stop()
        raise PrometheusError(f"prometheus not ready in {self.ready_timeout_s} s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc is not None:
            self._log.close()
        self.proc = None

    def close(self) -> None:
        self.stop()
        self._tmp.cleanup()

    def __enter__(self) -> LocalPrometheus:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- HTTP API ----------------------------------------------------------------------------

    def api(self, path: str, **params: Any) -> Any:
        """``data`` of ``GET /api/v1/<path>``; raises on an HTTP or API error."""
        url = f"{self.url}/api/v1/{path}"
        if params:
            url += "?" + urllib.parse.urlencode(params)
        try:
            with urllib.request.urlopen(url, timeout=30) as r:
                body = json.loads(r.read())
        except urllib.error.HTTPError as e:
            body = json.loads(e.read() or b"{}")
            raise PrometheusError(f"{path} {params}: HTTP {e.code}: {body.get('error')}") from e
        if body.get("status") != "success":
            raise PrometheusError(f"{path} {params}: {body.get('error')}")
        return body["data"]

    def query(self, expr: str, at: float | None = None) -> list[dict[str, Any]]:
        """Instant vector (or scalar as a one-element list) of ``expr`` at ``at`` (now)."""
        params: dict[str, Any] = {"query": expr}
        if at is not None:
            params["time"] = f"{at:.3f}"
        data = self.api("query", **params)
        if data["resultType"] in ("scalar", "string"):
            return [{"metric": {}, "value": data["result"]}]
        return data["result"]

    def wait_for(self, expr: str, timeout_s: float = 30.0) -> list[dict[str, Any]]:
        """Poll ``expr`` until it returns a non-empty result."""
        t_end = time.time() + timeout_s
        while True:
            res = self.query(expr)
            if res or time.time() > t_end:
                return res
            time.sleep(0.3)


def quantiles_between(prom: LocalPrometheus, t0: float, t1: float,
                      qs: tuple[float, ...] = (0.5, 0.95, 0.99),
                      metric: str = "ssp_request_duration_seconds", by: str = "agents",
                      step_s: float = 1.0) -> dict[str, dict[float, float]]:
    """``{label value: {q: seconds}}``: Prometheus' ``histogram_quantile`` of what ``metric``
    gained between ``t0`` and ``t1`` (unix seconds), evaluated one scrape after ``t1`` over a
    range reaching one scrape before ``t0``; label values without observations in the range
    are left out."""
    at = t1 + step_s
    rng = max(1, math.ceil(at - t0 + step_s))
    out: dict[str, dict[float, float]] = {}
    for q in qs:
        expr = (f"histogram_quantile({q}, sum by ({by}, le) "
                f"(increase({metric}_bucket[{rng}s])))")
        for r in prom.query(expr, at=at):
            v = float(r["value"][1])
            if not math.isnan(v):
                out.setdefault(r["metric"].get(by, ""), {})[q] = v
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Run Prometheus with deploy/prometheus/ config.")
    p.add_argument("--target", action="append", default=None,
                   help="host:port of a service to scrape (repeatable; 127.0.0.1:8000)")
    p.add_argument("--listen", default="127.0.0.1:9090", help="Prometheus address")
    p.add_argument("--data", default=None, help="TSDB directory (default: temporary)")
    p.add_argument("--scrape-interval", default="5s")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0: ^C)")
    p.add_argument("--write-prometheusrule", action="store_true",
                   help=f"write {PROMETHEUS_RULE.relative_to(REPO)} from the rule files, exit")
    a = p.parse_args(argv)
    if a.write_prometheusrule:
        PROMETHEUS_RULE.write_text(prometheus_rule_text())
        return 0
    prom = LocalPrometheus(a.target or ["127.0.0.1:8000"], listen=a.listen,
                           data_dir=Path(a.data) if a.data else None,
                           scrape_interval=a.scrape_interval, log_path=Path("/dev/stderr"))
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    with prom:
        print(f"prometheus on {prom.url} scraping {prom.targets} (rules: {PROM_DIR}/rules); "
              "Ctrl-C stops it", flush=True)
        t_end = time.time() + a.duration if a.duration > 0 else math.inf
        try:
            while not stop["now"] and time.time() < t_end and prom.proc.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
