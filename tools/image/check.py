"""``make image-test``: run the built image as deploy/k8s/deployment.yaml runs it and check it
against the checkout.

    python -m tools.image.check [--tag ssp-serve:0.1.0] [--update-docs] [--report FILE]

What the Deployment says is what the container gets: its image (must be ``--tag``), its user
(``runAsUser:runAsGroup``), a read-only root filesystem, every capability dropped, no privilege
escalation, its CPU request as CPU shares and its CPU and memory limits, a tmpfs on each
``emptyDir`` mount (``/tmp``, the metrics directory
``PROMETHEUS_MULTIPROC_DIR``), the API keys' folder mounted read-only (here a key file made for
the test, with one ``predict,read`` key) and its environment; only ``PORT`` and
``SSP_GRPC_PORT`` are free ports instead (podman runs on the host's network). Then:

1. the startup probe's path (``/readyz``) answers 200: the time from ``run`` is the time to
   ready, at most ``--ready-limit-s`` (10 s), and so for the readiness probe's gRPC health
   check (SERVING); the liveness path answers. Where other processes kept more than half a
   core busy during the start (:mod:`tools.image.cpu`) a time over the limit is reported, not
   failed (up to 60 s);
2. PID 1 is ``python -m app`` as the Deployment's uid, the root filesystem refuses writes, and
   there is no compiler, pip, pip cache or pytest in the image;
3. a ``/predict`` of four scenes and a binary ``/v2`` infer answer what the same requests to a
   ``python -m app`` of this checkout answer (``make serve``, the default model only), to 1e-4
   m; a gRPC ModelInfer answers what the image's ``/v2`` does;
4. ``/metrics`` counts those requests and ``ssp_ready`` is 1;
5. the image's ``HEALTHCHECK`` command, run in the container, exits 0;
6. SIGTERM: the container exits with status 0 within ``--stop-limit-s`` (10 s).

Any failure: exit 1 with the reason and the container's log. The numbers go to ``--report``
(JSON, default build/image/report.json), with the build's (build/image/build.json) when there;
``--update-docs`` writes them into docs/operations.md ("The image").
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import yaml
from tritonclient.utils import InferenceServerException

from tools.image import cpu, traffic
from tools.image.engine import Engine, EngineError, detect

REPO = Path(__file__).resolve().parents[2]
DEPLOYMENT = REPO / "deploy" / "k8s" / "deployment.yaml"
DOCS = REPO / "docs" / "operations.md"
READY_CAP_S = 60.0  # however loaded the machine: a start this slow fails


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def deployment() -> tuple[dict, dict]:
    """(pod spec, the container) of the Deployment."""
    pod = yaml.safe_load(DEPLOYMENT.read_text())["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    return pod, c


def run_options(pod: dict, c: dict, env: dict[str, str], keys_dir: Path) -> list[str]:
    """``run`` options for what the Deployment asks of the container (see module)."""
    sc, psc = c["securityContext"], pod["securityContext"]
    if not (sc["readOnlyRootFilesystem"] and psc["runAsNonRoot"]):
        raise AssertionError("the Deployment must run read-only and non-root")
    opts = ["--user", f"{psc['runAsUser']}:{psc['runAsGroup']}", "--read-only"]
    opts += [f"--cap-drop={cap}" for cap in sc["capabilities"]["drop"]]
    if not sc["allowPrivilegeEscalation"]:
        opts += ["--security-opt", "no-new-privileges"]
    opts += resource_options(c["resources"])
    volumes = {v["name"]: v for v in pod["volumes"]}
    for m in c["volumeMounts"]:
        v = volumes[m["name"]]
        if "emptyDir" in v:
            size = v["emptyDir"].get("sizeLimit", "64Mi").replace("Mi", "m")
            opts += ["--tmpfs", f"{m['mountPath']}:rw,size={size},mode=1777"]
        elif "secret" in v:
            opts += ["-v", f"{keys_dir}:{m['mountPath']}:ro"]
        else:
            raise AssertionError(f"volume {m['name']}: no stand-in for it in the test")
    for k, v in env.items():
        opts += ["-e", f"{k}={v}"]
    return opts


def judge(what: str, took_s: float, limit_s: float, others: float, log) -> bool:
    """Whether ``took_s`` was held to ``limit_s``: AssertionError beyond it, unless the rest of
    the machine kept more than :data:`cpu.BUSY_CORES` busy meanwhile (then only a warning: the
    time is not the image's to judge; CI's machine is idle)."""
    if took_s <= limit_s:
        return True
    if others > cpu.BUSY_CORES:
        log(f"WARNING: {what} after {took_s:.1f} s, over the {limit_s:.0f} s limit, but other "
            f"processes kept {others:.2f} cores busy meanwhile: not judged (run it on an idle "
            f"machine)")
        return False
    raise AssertionError(f"{what}: not ready within {limit_s:.0f} s ({took_s:.1f} s, the rest "
                         f"of the machine {others:.2f} cores busy)")


def cpus(q: str) -> float:
    return float(q[:-1]) / 1000 if q.endswith("m") else float(q)


def mebibytes(q: str) -> int:
    units = {"Mi": 1, "Gi": 1024}
    if q[-2:] not in units:
        raise AssertionError(f"memory {q!r}: expected Mi or Gi")
    return int(float(q[:-2]) * units[q[-2:]])


def resource_options(res: dict) -> list[str]:
    """The container's resources as the kubelet applies them: the CPU request as CPU shares
    (1024 per CPU, what a pod's cgroup gets, so the machine's other processes weigh against it
    as against a pod), the CPU and memory limits as limits."""
    return [f"--cpu-shares={round(1024 * cpus(res['requests']['cpu']))}",
            f"--cpus={cpus(res['limits']['cpu']):g}",
            f"--memory={mebibytes(res['limits']['memory'])}m"]


def wait_ready(url: str, limit_s: float, alive, t0: float | None = None) -> float:
    """Seconds from ``t0`` (default now) until ``url`` answers 200."""
    t0 = time.monotonic() if t0 is None else t0
    while time.monotonic() - t0 < limit_s:
        if not alive():
            raise AssertionError(f"{url}: the server exited before it was ready")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return time.monotonic() - t0
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"{url}: not ready within {limit_s:.0f} s")


def start_checkout(keys_file: Path, mp_dir: Path) -> tuple[subprocess.Popen, str]:
    """``python -m app`` of this checkout (``make serve``), the default model only."""
    port = free_port()
    env = {**os.environ, "HOST": "127.0.0.1", "PORT": str(port), "SSP_GRPC_PORT": "0",
           "SSP_LOAD_MODELS": traffic.MODEL, "SSP_API_KEYS_FILE": str(keys_file),
           "PROMETHEUS_MULTIPROC_DIR": str(mp_dir), "SSP_WORKERS": "1",
           "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "app"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return proc, f"127.0.0.1:{port}"


def grpc_serving(target: str) -> bool:
    import grpc

    from app.grpc_front.health import SERVING, encode_status

    with grpc.insecure_channel(target) as ch:
        check = ch.unary_unary("/grpc.health.v1.Health/Check")
        return check(b"", timeout=10) == encode_status(SERVING)


def metric(text: str, name: str, **labels: str) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    total = 0.0
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()):
                total += s.value
    return total


def checkout_answers(keys_dir: Path, key: str, env: dict, headers: dict, tmp: str,
                     log) -> tuple[dict, dict]:
    """The key file the container mounts, and what this checkout's ``python -m app`` answers
    to the test's ``/predict`` and binary ``/v2`` requests (the reference)."""
    from app.auth import key_digest

    keys_dir.mkdir()
    keys_file = keys_dir / Path(env["SSP_API_KEYS_FILE"]).name
    keys_file.write_text(f"image-test predict,read {key_digest(key)}\n")
    os.chmod(keys_dir, 0o755)
    keys_file.chmod(0o644)  # the container's uid reads it
    proc, local = start_checkout(keys_file, Path(tmp, "metrics"))
    try:
        wait_ready(f"http://{local}/readyz", 120, lambda: proc.poll() is None)
        log(f"checkout server ready on {local}")
        return (traffic.predict_arrays(traffic.predict(f"http://{local}", headers)),
                traffic.v2_binary_infer(local, headers))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)


def check_start(engine: Engine, name: str, c: dict, ports: tuple[int, int], t_run: float,
                busy_before: float, a: argparse.Namespace, out: dict, log) -> None:
    """The probes as the Deployment has them: startup (``/readyz``, timed and judged against
    the machine's other load), liveness, and readiness (gRPC health SERVING)."""
    http_port, grpc_port = ports
    base = f"http://127.0.0.1:{http_port}"

    def running() -> bool:
        r = engine("inspect", "--format", "{{.State.Running}}", name, check=False, timeout=30)
        return r.stdout.strip() == "true"

    startup = c["startupProbe"]["httpGet"]["path"]
    out["ready_s"] = round(wait_ready(base + startup, READY_CAP_S, running, t_run), 2)
    pid = int(engine("inspect", "--format", "{{.State.Pid}}", name, timeout=30).stdout)
    out["container_cpu_s"] = round(cpu.cgroup_cpu_s(pid), 2)
    out["others_cores"] = round(cpu.others_cores(busy_before, out["container_cpu_s"],
                                                 out["ready_s"]), 2)
    log(f"image ready in {out['ready_s']} s ({startup}; the container used "
        f"{out['container_cpu_s']} CPU-s, the rest of the machine kept "
        f"{out['others_cores']:.2f} cores busy meanwhile)")
    out["ready_judged"] = judge("/readyz", out["ready_s"], a.ready_limit_s,
                                out["others_cores"], log)
    live = c["livenessProbe"]["httpGet"]["path"]
    if httpx.get(base + live, timeout=5).status_code != 200:
        raise AssertionError(f"liveness {live} does not answer 200")
    # the readiness probe: gRPC health SERVING (each worker answers for itself, and the
    # second may still be warming up its default model)
    while not grpc_serving(f"127.0.0.1:{grpc_port}"):
        if time.monotonic() - t_run > READY_CAP_S:
            raise AssertionError(f"the readiness probe's gRPC health check is not SERVING "
                                 f"within {READY_CAP_S:.0f} s")
        time.sleep(0.1)
    out["grpc_ready_s"] = round(time.monotonic() - t_run, 2)
    judge("gRPC SERVING", out["grpc_ready_s"], a.ready_limit_s, out["others_cores"], log)


def check_process(engine: Engine, name: str, uid: int) -> None:
    """PID 1, its uid, a read-only root, and nothing of the build stage in the image."""
    pid1 = engine("exec", name, "cat", "/proc/1/cmdline", timeout=30).stdout
    if pid1.split("\0")[:3] != ["python", "-m", "app"]:
        raise AssertionError(f"PID 1 is {pid1!r}, not python -m app")
    who = engine("exec", name, "id", "-u", timeout=30).stdout.strip()
    if who != str(uid):
        raise AssertionError(f"the container runs as uid {who}, the Deployment says {uid}")
    if engine("exec", name, "touch", "/srv/ssp/x", check=False, timeout=30).returncode == 0:
        raise AssertionError("the root filesystem is writable")
    extra = engine("exec", name, "sh", "-c", "for p in gcc cc pip pytest; do command -v $p; "
                   "done; ls -d /root/.cache/pip 2>/dev/null; python -c 'import pytest'",
                   check=False, timeout=30)
    if extra.stdout.strip() or extra.returncode == 0:
        raise AssertionError(f"the image has a compiler, pip, a pip cache or test "
                             f"packages: {extra.stdout.strip() or 'pytest imports'}")


def check_answers(ports: tuple[int, int], headers: dict, want: tuple[dict, dict], out: dict,
                  log) -> None:
    """The image's ``/predict`` and ``/v2`` against the checkout's, its gRPC against its
    ``/v2``, and its ``/metrics`` counting what it answered."""
    http_port, grpc_port = ports
    base = f"http://127.0.0.1:{http_port}"
    got = traffic.predict_arrays(traffic.predict(base, headers))
    out["predict_max_diff"] = traffic.compare("/predict", got, want[0])
    got_v2 = traffic.v2_binary_infer(f"127.0.0.1:{http_port}", headers)
    out["v2_max_diff"] = traffic.compare("/v2 binary infer", got_v2, want[1])
    got_grpc = traffic.grpc_infer(f"127.0.0.1:{grpc_port}", headers)
    out["grpc_max_diff"] = traffic.compare("gRPC ModelInfer", got_grpc, got_v2)
    log(f"answers match the checkout: /predict {out['predict_max_diff']:.2g}, /v2 "
        f"{out['v2_max_diff']:.2g}, gRPC vs /v2 {out['grpc_max_diff']:.2g}")
    text = httpx.get(base + "/metrics", timeout=30).text
    n = metric(text, "ssp_requests_total", endpoint="/predict", code="200")
    if n < 1 or metric(text, "ssp_ready") < 1:
        raise AssertionError(f"/metrics: {n:g} /predict counted, ssp_ready "
                             f"{metric(text, 'ssp_ready'):g}")


def check_stop(engine: Engine, name: str, tag: str, http_port: int,
               a: argparse.Namespace, out: dict, log) -> None:
    """The image's HEALTHCHECK command passes in the container, then SIGTERM: exit 0 within
    the limit."""
    hc = json.loads(engine("image", "inspect", "--format", "{{json .Config.Healthcheck}}",
                           tag, timeout=30).stdout)
    if not hc or hc["Test"][0] != "CMD":
        raise AssertionError(f"the image's HEALTHCHECK is {hc}")
    engine("exec", name, *hc["Test"][1:], timeout=30)  # raises when it fails
    out["all_models_loaded"] = httpx.get(f"http://127.0.0.1:{http_port}/readyz?all=true",
                                         timeout=5).status_code == 200
    t0 = time.monotonic()
    engine("kill", "--signal", "TERM", name, timeout=30)
    try:
        status = engine("wait", name, timeout=a.stop_limit_s).stdout.strip()
    except subprocess.TimeoutExpired:
        raise AssertionError(f"still running {a.stop_limit_s:.0f} s after SIGTERM") from None
    out["sigterm_exit_s"] = round(time.monotonic() - t0, 2)
    if status != "0":
        raise AssertionError(f"exit status {status} after SIGTERM")
    log(f"SIGTERM: exit 0 in {out['sigterm_exit_s']} s")


def check_image(engine: Engine, name: str, tag: str, a: argparse.Namespace, log) -> dict:
    pod, c = deployment()
    if c["image"] != tag:
        raise AssertionError(f"deploy/k8s runs {c['image']}, this test {tag}")
    env = {e["name"]: str(e["value"]) for e in c["env"]}
    ports = free_port(), free_port()
    env.update(PORT=str(ports[0]), SSP_GRPC_PORT=str(ports[1]))
    key = secrets.token_urlsafe(24)
    headers = {"Authorization": f"Bearer {key}"}
    out: dict = {"tag": tag, "engine": engine.name, "workers": int(env["SSP_WORKERS"])}
    with tempfile.TemporaryDirectory(prefix="ssp-image-") as tmp:
        keys_dir = Path(tmp, "keys")
        want = checkout_answers(keys_dir, key, env, headers, tmp, log)
        opts = run_options(pod, c, env, keys_dir)
        busy_before = cpu.machine_busy_s()
        t_run = time.monotonic()
        engine("run", "-d", "--name", name, *engine.run_opts, *opts, tag, timeout=120)
        check_start(engine, name, c, ports, t_run, busy_before, a, out, log)
        check_process(engine, name, pod["securityContext"]["runAsUser"])
        check_answers(ports, headers, want, out, log)
        check_stop(engine, name, tag, ports[0], a, out, log)
    return out


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in
                Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown CPU")
    mem = int(Path("/proc/meminfo").read_text().split()[1]) / 2**20
    return f"{os.cpu_count()} cores of {cpu}, {mem:.0f} GiB"


def docs_block(r: dict) -> str:
    b = r.get("build") or {}
    cold = (f"; the Debian base made first in {b['base_made_s']:.0f} s" if b.get("base_made_s")
            else "")
    built = (f"built by {b['engine']} from `{b['base']}` in {b['total_s']:.0f} s{cold}"
             if b else "build not measured")
    diff = max(r["predict_max_diff"], r["v2_max_diff"])
    return (f"Measured by `make image-test` on {r['date']}, commit {r['commit']} "
            f"({r['machine']}, {r['engine']}; load average {r['load_before']:.1f} when it "
            f"started): image **{r['size_bytes'] / 1e9:.2f} GB** ({built}); "
            f"**ready {r['ready_s']:.1f} s** after `run`, gRPC health SERVING at "
            f"{r['grpc_ready_s']:.1f} s ({r['workers']} workers, as the Deployment; other "
            f"processes kept {r['others_cores']:.2f} of the {os.cpu_count()} cores busy "
            f"meanwhile{'' if r['ready_judged'] else ', so the 10 s limit was not judged'}); "
            f"/predict and /v2 answers the checkout's to {diff:.1g} m (tolerance "
            f"{traffic.TOL_M:g}); **exit 0 {r['sigterm_exit_s']:.1f} s after SIGTERM** (all "
            f"models loaded by then: {'yes' if r['all_models_loaded'] else 'no'}).")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tag", default="ssp-serve:0.1.0")
    p.add_argument("--ready-limit-s", type=float, default=10.0)
    p.add_argument("--stop-limit-s", type=float, default=10.0)
    p.add_argument("--report", type=Path, default=REPO / "build" / "image" / "report.json")
    p.add_argument("--update-docs", action="store_true", help="write docs/operations.md's block")
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(f"image-test: {msg}", file=sys.stderr, flush=True)

    name = f"ssp-image-test-{os.getpid()}"
    engine = None
    try:
        engine = detect()
        if not engine.has_image(a.tag):
            raise EngineError(f"no image {a.tag}: `make image` builds it")
        load = os.getloadavg()[0]  # what else the machine was doing, for the report
        r = check_image(engine, name, a.tag, a, log)
        r["load_before"] = round(load, 2)
        r["size_bytes"] = engine.image_size(a.tag)
    except (AssertionError, EngineError, subprocess.TimeoutExpired, OSError, httpx.HTTPError,
            InferenceServerException) as e:
        print(f"image-test: FAILED: {e}", file=sys.stderr)
        if engine is not None:
            logs = engine("logs", "--tail", "40", name, check=False, timeout=30)
            print((logs.stdout + logs.stderr).strip(), file=sys.stderr)
        return 1
    finally:
        if engine is not None:
            engine("rm", "-f", name, check=False, timeout=60)
    build_json = a.report.parent / "build.json"
    commit = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=REPO,
                            capture_output=True, text=True).stdout.strip()
    r.update(machine=machine(), date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
             commit=commit or "unknown",
             build=json.loads(build_json.read_text()) if build_json.is_file() else None)
    a.report.parent.mkdir(parents=True, exist_ok=True)
    a.report.write_text(json.dumps(r, indent=1) + "\n")
    log(f"passed: {r['size_bytes'] / 1e9:.3f} GB, ready {r['ready_s']} s, "
        f"SIGTERM exit {r['sigterm_exit_s']} s")
    if a.update_docs:
        sys.path.insert(0, str(REPO / "loadtest"))
        from sweep import update_docs

        update_docs(DOCS, docs_block(r), block="image")
    return 0


if __name__ == "__main__":
    sys.exit(main())
