"""Added latency: what 1023 more agents cost a client, per request path, measured interleaved.

    python loadtest/added_latency.py                  # 40 calls per point, about 1.5 minutes
    python loadtest/added_latency.py --calls 3        # a smoke check
    python loadtest/added_latency.py --json out.json --markdown out.md

A client of our own (no locust): it starts the service (``python -m app``, the settings of
``make serve``) on a loopback socket it binds to port 0 itself and hands over as a file
descriptor (nothing picks a port, frees it and binds it again), with ``--ssp`` and ``--slstm``
loaded, and then, one call at a time over one keep-alive connection, sends rounds of requests:
in every round each (path, agent count) once, the order shuffled per round (seeded), so machine
noise falls on every point alike. The first ``--warmup`` rounds are not counted.

Paths:

* ``SSP JSON``: ``POST /predict`` with ``--ssp``;
* ``SSP JSON positions``: the same with ``"outputs": ["positions"]`` (no confidence or
  covariance computed or sent);
* ``SSP binary``: ``POST /v2/models/{ssp}/infer``, the positions as a binary FP32 tensor and
  every output asked for as binary (the Open Inference Protocol's binary tensor extension);
* ``SSP gRPC``: ``ModelInfer`` of ``--ssp`` over one gRPC channel (the service's
  ``SSP_GRPC_PORT``), the positions as ``raw_input_contents``, every output raw;
* ``Social-LSTM JSON``: ``POST /predict`` with ``--slstm`` (skipped when it is not in the
  store).

Bodies: one scene of real ETH/UCY agents whose positions lie inside a 19 m box (one raster
window whatever the count; ``loadtest/payloads.py``), the same agents on every path. The time of
a call is client side, from writing the request to having read the whole response (ms). The
table: p50 per agent count, the added latency ``p50(max) - p50(min)`` and the ratio
``p50(max) / p50(min)`` per path, against issues 13, 25 and 29 (JSON adds at most 8 ms, goal 4;
JSON with positions only at most 6 ms;
binary and gRPC at most 3 ms, goal 1.5; SSP faster than Social-LSTM from 256 agents up).
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import logging
import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path[:0] = [str(REPO), str(HERE)]  # this checkout's app and payloads first

import payloads  # noqa: E402

log = logging.getLogger("added_latency")

POINTS = (1, 16, 64, 256, 1024)
LOOPBACK = "127.0.0.1"
SSP_JSON, SSP_JSON_POS, SSP_BINARY, SSP_GRPC, SLSTM_JSON = (
    "SSP JSON", "SSP JSON positions", "SSP binary", "SSP gRPC", "Social-LSTM JSON")
ORDER = (SSP_JSON, SSP_JSON_POS, SSP_BINARY, SSP_GRPC, SLSTM_JSON)
# (target, goal) ms, issues 13, 25 and 29
TARGETS_MS = {SSP_JSON: (8.0, 4.0), SSP_JSON_POS: (6.0, 3.0), SSP_BINARY: (3.0, 1.5),
              SSP_GRPC: (3.0, 1.5)}
# ``python -m app`` (app.__main__.main) serving on the inherited socket argv[1]: only uvicorn's
# bind is replaced (its ``fd``), the rest is the launcher's (settings, timeouts, metrics dir).
# The socket is rebuilt with its own family (socket.socket(fileno=...): AF_INET), not with
# uvicorn's ``fd=`` (which takes every descriptor for a Unix socket, so asyncio leaves Nagle on
# and a small answer waits ~40 ms for a delayed ACK: measured 60 ms against curl's 20).
_LAUNCH = ("import socket, sys, uvicorn, app.__main__ as launch; fd = int(sys.argv[1]); "
           "uvicorn.run = lambda target, **o: uvicorn.Server(uvicorn.Config(target, "
           "**{k: v for k, v in o.items() if k not in ('host', 'port', 'workers')}))"
           ".run(sockets=[socket.socket(fileno=fd)]); launch.main()")


@dataclass
class Request:
    """One kind of call: where it goes and its body."""

    path: str  # one of ORDER
    # url: the HTTP path, or the model name for SSP_GRPC (body: a serialised ModelInferRequest)
    agents: int
    url: str
    body: bytes
    headers: dict[str, str]


def build_requests(ssp: str, slstm: str | None, points: Sequence[int],
                   windows: tuple[np.ndarray, ...] | None = None) -> list[Request]:
    """Every (path, agent count) of a round, the same real agents (seed 0) on every path."""
    out = []
    for n in points:
        js = {"content-type": "application/json"}
        body_json = payloads.request_body(n, ssp, windows=windows)
        out.append(Request(SSP_JSON, n, "/predict", payloads.encode(body_json), js))
        out.append(Request(SSP_JSON_POS, n, "/predict",
                           payloads.encode({**body_json, "outputs": ["positions"]}), js))
        body, hlen = payloads.binary_infer_body(n, windows=windows)
        out.append(Request(SSP_BINARY, n, f"/v2/models/{ssp}/infer", body,
                           {"content-type": "application/octet-stream",
                            "Inference-Header-Content-Length": str(hlen)}))
        out.append(Request(SSP_GRPC, n, ssp, grpc_infer_body(ssp, n, windows), {}))
        if slstm:
            out.append(Request(SLSTM_JSON, n, "/predict", payloads.encode(
                payloads.request_body(n, slstm, windows=windows)), js))
    return out


def grpc_infer_body(model: str, n: int, windows: tuple[np.ndarray, ...] | None = None) -> bytes:
    """A serialised ``ModelInferRequest`` with the same ``n`` agents as the other paths
    (positions FP32 ``[n, 8, 2]`` as ``raw_input_contents``)."""
    from tritonclient.grpc import service_pb2 as pb

    tracks = np.round(payloads.build_agents(n, windows=windows), 3).astype("<f4")
    req = pb.ModelInferRequest(model_name=model)
    req.inputs.add(name="positions", datatype="FP32", shape=list(tracks.shape))
    req.raw_input_contents.append(tracks.tobytes())
    return req.SerializeToString()


def grpc_call(stub: Any, req: Request) -> float:
    """One ``ModelInfer`` over ``stub``'s channel: milliseconds to the whole answer."""
    from tritonclient.grpc import service_pb2 as pb

    msg = pb.ModelInferRequest.FromString(req.body)  # parsed before the clock starts
    t0 = time.perf_counter()
    stub.ModelInfer(msg, timeout=120)
    return (time.perf_counter() - t0) * 1e3


def call(conn: http.client.HTTPConnection, req: Request) -> float:
    """One call over ``conn``: milliseconds from sending to the last byte of the answer.

    Raises:
        RuntimeError: any status but 200 (the measurement would be of an error path).
    """
    t0 = time.perf_counter()
    conn.request("POST", req.url, body=req.body, headers=req.headers)
    resp = conn.getresponse()
    data = resp.read()
    ms = (time.perf_counter() - t0) * 1e3
    if resp.status != 200:
        raise RuntimeError(f"{req.path} with {req.agents} agents: HTTP {resp.status}: "
                           f"{data[:300]!r}")
    return ms


def measure(host: str, port: int, requests: list[Request], calls: int, warmup: int,
            seed: int = 0, grpc_port: int = 0) -> dict[str, dict[int, list[float]]]:
    """``warmup + calls`` rounds, each request once per round in a shuffled order; the times
    (ms) of the counted rounds, per path and agent count (gRPC over one channel to
    ``grpc_port``, held like the HTTP connection)."""
    rng = random.Random(seed)
    times: dict[str, dict[int, list[float]]] = {}
    conn = http.client.HTTPConnection(host, port, timeout=120)
    stub = channel = None
    if grpc_port:
        import grpc
        from tritonclient.grpc import service_pb2_grpc as pb_grpc

        channel = grpc.insecure_channel(f"{host}:{grpc_port}", options=[
            ("grpc.max_receive_message_length", 64 * 2**20)])
        stub = pb_grpc.GRPCInferenceServiceStub(channel)
    try:
        for r in range(warmup + calls):
            order = [q for q in requests if q.path != SSP_GRPC or stub is not None]
            rng.shuffle(order)
            for req in order:
                ms = grpc_call(stub, req) if req.path == SSP_GRPC else call(conn, req)
                if r >= warmup:
                    times.setdefault(req.path, {}).setdefault(req.agents, []).append(ms)
    finally:
        conn.close()
        if channel is not None:
            channel.close()
    return times


def summarise(times: dict[str, dict[int, list[float]]]) -> dict[str, Any]:
    """Per path: ``p50_ms`` per agent count, ``added_ms`` = p50(most) - p50(fewest) agents,
    ``ratio`` = p50(most) / p50(fewest), ``calls`` per point; ``faster_than_slstm``: the agent
    counts where SSP JSON's p50 is below Social-LSTM's."""
    out: dict[str, Any] = {"paths": {}}
    for path, per_n in times.items():
        p50 = {n: float(np.median(v)) for n, v in sorted(per_n.items())}
        lo, hi = min(p50), max(p50)
        out["paths"][path] = {"p50_ms": p50, "added_ms": p50[hi] - p50[lo],
                              "ratio": p50[hi] / p50[lo], "calls": min(map(len, per_n.values())),
                              "agents": [lo, hi]}
    if SSP_JSON in times and SLSTM_JSON in times:
        a, b = out["paths"][SSP_JSON]["p50_ms"], out["paths"][SLSTM_JSON]["p50_ms"]
        out["faster_than_slstm"] = [n for n in a if n in b and a[n] < b[n]]
    return out


def verdicts(summary: dict[str, Any]) -> list[str]:
    """One line per target of issue 13: met or not, with the number."""
    lines = []
    for path, (target, goal) in TARGETS_MS.items():
        s = summary["paths"].get(path)
        if s is None:
            continue
        added = s["added_ms"]
        state = ("goal met" if added <= goal else "target met" if added <= target
                 else "NOT met")
        lines.append(f"{path}: {added:+.1f} ms for {s['agents'][1] - s['agents'][0]} more "
                     f"agents (target <= {target:g}, goal {goal:g}): {state}")
    if "faster_than_slstm" in summary:
        big = [n for n in summary["paths"][SSP_JSON]["p50_ms"] if n >= 256]
        ok = all(n in summary["faster_than_slstm"] for n in big)
        lines.append(f"SSP JSON faster than Social-LSTM at {big}: "
                     f"{'met' if ok else 'NOT met'} (faster at {summary['faster_than_slstm']})")
    return lines


def markdown(summary: dict[str, Any]) -> str:
    """The table: a row per path, p50 per agent count, added latency and ratio (ms)."""
    paths = summary["paths"]
    counts = sorted({n for s in paths.values() for n in s["p50_ms"]})
    head = ["path", *[f"p50 {n}" for n in counts], "added", "ratio", "calls"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for path, s in sorted(paths.items(), key=lambda kv: ORDER.index(kv[0])):
        cells = [f"{s['p50_ms'][n]:.1f}" if n in s["p50_ms"] else "-" for n in counts]
        lines.append(f"| {path} | " + " | ".join(cells) +
                     f" | {s['added_ms']:+.1f} | {s['ratio']:.2f} | {s['calls']} |")
    return "\n".join(lines + [""] + [f"* {v}" for v in verdicts(summary)])


@contextlib.contextmanager
def service(store: Path, models: list[str], log_path: Path, ready_timeout_s: float = 180.0
            ) -> Iterator[int]:
    """``python -m app`` with ``models`` from ``store`` on a loopback socket bound to port 0
    here and passed as a file descriptor; yields the port once ``/readyz?all=true`` is 200."""
    with server(store, models, log_path, ready_timeout_s) as (_proc, port):
        yield port


@contextlib.contextmanager
def server(store: Path, models: list[str], log_path: Path, ready_timeout_s: float = 180.0,
           grpc_port: int = 0) -> Iterator[tuple[subprocess.Popen, int]]:
    """:func:`service`, yielding the server process too (its pid: the serving process);
    ``grpc_port`` > 0 also serves gRPC there."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind((LOOPBACK, 0))
    sock.listen(128)
    port = int(sock.getsockname()[1])
    env = {**os.environ, "SSP_MODEL_STORE": str(store), "SSP_DEFAULT_MODEL": models[0],
           "SSP_LOAD_MODELS": ",".join(models), "SSP_LOG_LEVEL": "warning",
           "SSP_ACCESS_LOG": "false", "SSP_WORKERS": "1", "SSP_HOST": LOOPBACK,
           "SSP_PORT": str(port), "SSP_GRPC_PORT": str(grpc_port),
           "PYTHONPATH": os.pathsep.join(
               [str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    with open(log_path, "w") as logf:
        proc = subprocess.Popen([sys.executable, "-c", _LAUNCH, str(sock.fileno())], cwd=REPO,
                                env=env, stdout=logf, stderr=subprocess.STDOUT,
                                pass_fds=(sock.fileno(),))
        sock.close()  # the server holds its own copy
        try:
            _wait_ready(proc, port, ready_timeout_s, log_path)
            yield proc, port
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


def _wait_ready(proc: subprocess.Popen, port: int, timeout_s: float, log_path: Path) -> None:
    t0 = time.monotonic()
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"service exited with {proc.returncode}; see {log_path}")
        conn = http.client.HTTPConnection(LOOPBACK, port, timeout=2)
        try:
            conn.request("GET", "/readyz?all=true")
            resp = conn.getresponse()
            body = resp.read()
            if resp.status == 200:
                log.info("service ready in %.1f s", time.monotonic() - t0)
                return
            if resp.status == 503 and b'"error"' in body:
                raise RuntimeError(f"service failed to load models: {body[:300]!r}")
        except OSError:
            pass
        finally:
            conn.close()
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"service not ready after {timeout_s} s; see {log_path}")
        time.sleep(0.3)


def run(store: Path, ssp: str, slstm: str | None, points: Sequence[int], calls: int,
        warmup: int, log_path: Path, windows: tuple[np.ndarray, ...] | None = None
        ) -> dict[str, Any]:
    """Start the service, measure, stop it: :func:`summarise`'s dict plus the settings
    (``windows``: the real windows the bodies come from, default ``payloads.real_windows()``)."""
    if slstm and not (store / slstm / "manifest.json").is_file():
        log.warning("%s not in %s: Social-LSTM skipped", slstm, store)
        slstm = None
    requests = build_requests(ssp, slstm, points, windows)
    gport = free_port()
    with server(store, [m for m in (ssp, slstm) if m], log_path, grpc_port=gport) as (_, port):
        times = measure(LOOPBACK, port, requests, calls, warmup, grpc_port=gport)
    return {**summarise(times), "settings": {"calls": calls, "warmup": warmup,
                                             "points": list(points), "ssp": ssp,
                                             "slstm": slstm}}


CALL_S = 0.06  # time estimate per call (s), for the sweep's --max-minutes check
STARTUP_S = 15.0


def free_port() -> int:
    """A loopback port free now (for the gRPC listener, which binds its own)."""
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def estimate_s(calls: int, warmup: int = 3, n_points: int = len(POINTS), n_paths: int = 4
               ) -> float:
    """Expected wall time (s) of :func:`run`: the service start and every round's calls."""
    return STARTUP_S + (calls + warmup) * n_points * n_paths * CALL_S if calls > 0 else 0.0


def pick_models(manifests: dict[str, dict[str, Any]]) -> tuple[str | None, str | None]:
    """The first SSP model and the first Social-LSTM (``kind: social-lstm``) of ``manifests``
    (name -> manifest), None where there is none."""
    ssp = next((m for m, d in manifests.items() if d.get("kind", "ssp") != "social-lstm"), None)
    slstm = next((m for m, d in manifests.items() if d.get("kind") == "social-lstm"), None)
    return ssp, slstm


def for_sweep(store: Path, manifests: dict[str, dict[str, Any]], calls: int, out: Path
              ) -> dict[str, Any] | None:
    """The run of ``loadtest/sweep.py``: the first SSP model and the first Social-LSTM of the
    sweep's models (``kind`` in their manifests), :data:`POINTS`, the summary also written to
    ``out/added_latency.json``; None when ``calls`` is 0 or no SSP model is measured."""
    ssp, slstm = pick_models(manifests)
    if calls <= 0 or ssp is None:
        return None
    summary = run(store, ssp, slstm, POINTS, calls, 3, out / "service_added_latency.log")
    (out / "added_latency.json").write_text(json.dumps(summary, indent=1))
    return summary


def markdown_section(summary: dict[str, Any]) -> list[str]:
    """The lines the sweep's report gets: how it was measured, then :func:`markdown`."""
    st = summary["settings"]
    return [f"Added latency (`loadtest/added_latency.py`, `make latency`): our own client, one "
            f"call at a time over one keep-alive connection, {st['calls']} calls per point "
            f"after {st['warmup']} warm-up rounds, every (path, agent count) once per round in "
            "a shuffled order (interleaved: machine noise hits every point alike); one scene "
            "of real agents inside a 19 m box (one window); client-side p50, ms. `added` = "
            "p50(1024) - p50(1), `ratio` = p50(1024) / p50(1); `SSP binary` is "
            f"`POST /v2/models/{st['ssp']}/infer` with binary tensors, `SSP gRPC` its "
            "`ModelInfer` over one gRPC channel (raw tensors).", "",
            markdown(summary), ""]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--store", default="model_store", help="model store (SSP_MODEL_STORE)")
    p.add_argument("--ssp", default="ssp-all", help="the SSP model")
    p.add_argument("--slstm", default="slstm-all", help="the Social-LSTM peer ('' = none)")
    p.add_argument("--points", default=",".join(map(str, POINTS)),
                   help="agent counts, comma-separated")
    p.add_argument("--calls", type=int, default=40, help="counted calls per point")
    p.add_argument("--warmup", type=int, default=3, help="rounds not counted")
    p.add_argument("--json", default=None, help="write the summary here")
    p.add_argument("--markdown", default=None, help="write the table here")
    p.add_argument("--log", default=None, help="service log (default: a temp file)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    from app.store import resolve_store

    store = resolve_store(Path(args.store))
    points = sorted({int(x) for x in args.points.split(",") if x.strip()})
    if len(points) < 2 or points[0] < 1 or args.calls < 1:
        log.error("need two agent counts >= 1 and --calls >= 1")
        return 2
    log_path = Path(args.log) if args.log else Path(os.environ.get("TMPDIR", "/tmp")) / \
        f"added_latency_{os.getpid()}.log"
    summary = run(store, args.ssp, args.slstm or None, points, args.calls, args.warmup,
                  log_path)
    md = markdown(summary)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    if args.markdown:
        Path(args.markdown).write_text(md + "\n")
    sys.stdout.write(md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
