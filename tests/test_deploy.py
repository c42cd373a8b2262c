"""Deployment artefacts: the Kubernetes manifests (validated against the Kubernetes schemas with
kubernetes-validate; the prometheus-operator CRDs, which it has no schema for, checked
structurally and by promtool), the Prometheus rules (``promtool check rules`` and ``promtool test
rules``), and the entry points (``make serve``, ``make monitor``, the Docker image).

promtool missing fails these tests (``make test`` installs it).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import jsonschema
import kubernetes_validate
import pytest
import yaml

from app.settings import Settings

REPO = Path(__file__).resolve().parents[1]
K8S = REPO / "deploy" / "k8s"
PROM = REPO / "deploy" / "prometheus"
RULE_FILES = sorted((PROM / "rules").glob("*.yml"))
# The oldest Kubernetes these manifests are meant for, and the newest schema shipped.
K8S_VERSIONS = ("1.27.0", kubernetes_validate.latest_version())
CRD_KINDS = {"ServiceMonitor", "PrometheusRule"}


def load(name: str) -> dict[str, Any]:
    return yaml.safe_load((K8S / name).read_text())


def manifests() -> list[tuple[str, dict[str, Any]]]:
    return [(p.name, yaml.safe_load(p.read_text())) for p in sorted(K8S.glob("*.yaml"))
            if p.name != "kustomization.yaml"]


def promtool(*args: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("promtool")
    assert exe, "promtool not installed (make test installs the prometheus package)"
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=120)


def container() -> dict[str, Any]:
    (c,) = load("deployment.yaml")["spec"]["template"]["spec"]["containers"]
    return c


def env_of(c: dict[str, Any]) -> dict[str, str]:
    return {e["name"]: e["value"] for e in c.get("env", [])}


def cpu(q: str) -> float:
    return float(q[:-1]) / 1000 if q.endswith("m") else float(q)


# --- Kubernetes -------------------------------------------------------------------------------

@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_core_manifests_match_the_kubernetes_schemas(version: str) -> None:
    kinds = set()
    for name, doc in manifests():
        if doc["kind"] in CRD_KINDS:
            continue
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as e:
            raise AssertionError(f"{name}: {e}") from e
        kinds.add(doc["kind"])
    assert kinds == {"Deployment", "Service", "PodDisruptionBudget",
                     "HorizontalPodAutoscaler", "ConfigMap", "NetworkPolicy"}


def test_the_validation_catches_mistakes() -> None:
    doc = load("deployment.yaml")
    doc["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {"httpGet": {}}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(doc, K8S_VERSIONS[0], strict=True)


def test_kustomization_lists_every_manifest() -> None:
    """All but the adapter rule, which belongs in prometheus-adapter's own config."""
    k = load("kustomization.yaml")
    assert sorted(k["resources"]) == sorted(n for n, _ in manifests()
                                            if n != "prometheus-adapter-rules.yaml")


SERVICE_MONITOR_SCHEMA = {
    "type": "object", "required": ["apiVersion", "kind", "metadata", "spec"],
    "properties": {
        "apiVersion": {"const": "monitoring.coreos.com/v1"},
        "spec": {"type": "object", "required": ["selector", "endpoints"],
                 "additionalProperties": False,
                 "properties": {
                     "jobLabel": {"type": "string"},
                     "selector": {"type": "object", "required": ["matchLabels"]},
                     "endpoints": {"type": "array", "minItems": 1, "items": {
                         "type": "object", "required": ["port"], "additionalProperties": False,
                         "properties": {"port": {"type": "string"}, "path": {"type": "string"},
                                        "interval": {"pattern": "^[0-9]+[smh]$"},
                                        "scrapeTimeout": {"pattern": "^[0-9]+[smh]$"}}}}}}}}


def test_service_monitor_scrapes_the_service_port() -> None:
    """No schema for the CRD in kubernetes-validate: checked against the fields of
    monitoring.coreos.com/v1 it uses, and against the Service."""
    sm, svc = load("servicemonitor.yaml"), load("service.yaml")
    jsonschema.validate(sm, SERVICE_MONITOR_SCHEMA)
    assert sm["spec"]["selector"]["matchLabels"].items() <= svc["metadata"]["labels"].items()
    ports = {p["name"] for p in svc["spec"]["ports"]}
    for ep in sm["spec"]["endpoints"]:
        assert ep["port"] in ports and ep["path"] == "/metrics"
    # job = the Service's label named by jobLabel: what the rules and alerts select on
    assert svc["metadata"]["labels"][sm["spec"]["jobLabel"]] == "ssp-serve"


def test_prometheus_rule_is_the_rule_files(tmp_path: Path) -> None:
    pr = load("prometheusrule.yaml")
    assert pr["apiVersion"] == "monitoring.coreos.com/v1" and pr["kind"] == "PrometheusRule"
    groups = [g for f in RULE_FILES for g in yaml.safe_load(f.read_text())["groups"]]
    by_name = sorted(groups, key=lambda g: g["name"])
    assert sorted(pr["spec"]["groups"], key=lambda g: g["name"]) == by_name, \
        "stale: run python tools/prom_local.py --write-prometheusrule"
    f = tmp_path / "rules.yml"
    f.write_text(yaml.safe_dump(pr["spec"]))
    r = promtool("check", "rules", str(f))
    assert r.returncode == 0, r.stdout + r.stderr


def test_deployment_runs_the_image_safely() -> None:
    dep = load("deployment.yaml")
    pod = dep["spec"]["template"]["spec"]
    c = container()
    assert c["image"].split(":")[0] == "ssp-serve"
    assert pod["securityContext"]["runAsNonRoot"] and pod["securityContext"]["runAsUser"] != 0
    dockerfile = (REPO / "Dockerfile").read_text()
    assert f"--uid {pod['securityContext']['runAsUser']}" in dockerfile
    sc = c["securityContext"]
    assert sc["readOnlyRootFilesystem"] and not sc["allowPrivilegeEscalation"]
    assert sc["capabilities"]["drop"] == ["ALL"]
    for probe, path in (("startupProbe", "/readyz"), ("livenessProbe", "/healthz")):
        assert c[probe]["httpGet"]["path"] == path
        assert c[probe]["httpGet"]["port"] == c["ports"][0]["name"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert c["readinessProbe"]["grpc"]["port"] == ports["grpc"] == int(env_of(c)["SSP_GRPC_PORT"])
    env = env_of(c)
    assert int(env["PORT"]) == c["ports"][0]["containerPort"]
    # Writable places on a read-only root: the multiprocess dir and /tmp, both emptyDirs; the
    # API keys' Secret mounted read-only.
    volumes = {v["name"]: v for v in pod["volumes"]}
    writable = {m["mountPath"]: volumes[m["name"]] for m in c["volumeMounts"]
                if not m.get("readOnly")}
    assert set(writable) == {"/tmp", env["PROMETHEUS_MULTIPROC_DIR"]}
    assert all("emptyDir" in v for v in writable.values())
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(c["resources"][kind])


def test_termination_grace_covers_the_drain() -> None:
    """SIGTERM comes after preStop; the workers then finish their in-flight requests, each
    bounded by the request timeout (or a shutdown timeout setting where one exists)."""
    pod = load("deployment.yaml")["spec"]["template"]["spec"]
    c = container()
    env = env_of(c)
    pre_stop = int(c["lifecycle"]["preStop"]["exec"]["command"][1])
    settings = Settings(**{k.removeprefix("SSP_").lower(): v for k, v in env.items()
                           if k.startswith("SSP_")})
    drain = [settings.request_timeout_s] + [
        float(v) for k, v in settings.model_dump().items()
        if re.search(r"(shutdown|drain).*_s$", k) and v]
    assert pod["terminationGracePeriodSeconds"] >= pre_stop + max(drain) + 10


def test_threading_rule_in_the_deployment() -> None:
    """docs/operations.md: one torch thread per worker, workers x threads = the CPU limit."""
    c = container()
    env = env_of(c)
    workers, threads = int(env["SSP_WORKERS"]), int(env["SSP_TORCH_THREADS"])
    assert threads == 1 and env.get("OMP_NUM_THREADS") == "1"
    assert workers * threads == cpu(c["resources"]["limits"]["cpu"])
    assert cpu(c["resources"]["requests"]["cpu"]) == cpu(c["resources"]["limits"]["cpu"])


def test_selectors_agree() -> None:
    labels = load("deployment.yaml")["spec"]["template"]["metadata"]["labels"]
    assert load("deployment.yaml")["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert load("service.yaml")["spec"]["selector"].items() <= labels.items()
    assert load("pdb.yaml")["spec"]["selector"]["matchLabels"].items() <= labels.items()
    svc_port = load("service.yaml")["spec"]["ports"][0]["targetPort"]
    assert svc_port == container()["ports"][0]["name"]


def test_hpa_uses_the_metric_the_adapter_rule_provides() -> None:
    hpa, dep = load("hpa.yaml"), load("deployment.yaml")
    assert hpa["apiVersion"] == "autoscaling/v2"
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["kind"], ref["name"]) == ("Deployment", dep["metadata"]["name"])
    pods = [m["pods"] for m in hpa["spec"]["metrics"] if m["type"] == "Pods"]
    assert len(pods) == 1 and pods[0]["target"]["type"] == "AverageValue"
    adapter = yaml.safe_load(load("prometheus-adapter-rules.yaml")["data"]["config.yaml"])
    (rule,) = adapter["rules"]
    assert rule["name"]["as"] == pods[0]["metric"]["name"]
    assert rule["seriesQuery"].startswith("ssp_queue_depth{")
    assert {"namespace", "pod"} == set(rule["resources"]["overrides"])
    for tmpl in ("<<.Series>>", "<<.LabelMatchers>>", "<<.GroupBy>>"):
        assert tmpl in rule["metricsQuery"]
    # The HPA never goes below what the PDB needs to keep one pod serving.
    assert hpa["spec"]["minReplicas"] >= 1 + load("pdb.yaml")["spec"]["maxUnavailable"]
    # Scaling out below the queue's own refusal point: 503s start at queue_size per worker.
    per_pod_capacity = Settings().queue_size * int(env_of(container())["SSP_WORKERS"])
    assert float(pods[0]["target"]["averageValue"]) < 0.25 * per_pod_capacity


# --- Prometheus rules -------------------------------------------------------------------------

def test_promtool_checks_the_rules_and_config() -> None:
    r = promtool("check", "rules", *map(str, RULE_FILES))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("SUCCESS") == len(RULE_FILES)
    r = promtool("check", "config", str(PROM / "prometheus.yml"))
    assert r.returncode == 0, r.stdout + r.stderr


def test_promtool_rule_unit_tests_pass() -> None:
    r = promtool("test", "rules", str(PROM / "tests" / "rules_test.yml"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUCCESS" in r.stdout


def test_rule_unit_tests_fail_on_a_wrong_threshold(tmp_path: Path) -> None:
    """The unit tests pin the thresholds: a latency objective of 5 s instead of 0.5 s fails."""
    (tmp_path / "rules").mkdir()
    (tmp_path / "tests").mkdir()
    for f in RULE_FILES:
        text = f.read_text()
        if f.name == "alerts.yml":
            assert "agents:ssp_request_duration_seconds:p95_5m > 0.5" in text
            text = text.replace("p95_5m > 0.5", "p95_5m > 5")
        (tmp_path / "rules" / f.name).write_text(text)
    shutil.copy(PROM / "tests" / "rules_test.yml", tmp_path / "tests")
    r = promtool("test", "rules", str(tmp_path / "tests" / "rules_test.yml"))
    assert r.returncode != 0 and "SspLatencyObjectiveMissed" in r.stdout + r.stderr


def test_dashboard_is_grafana_json() -> None:
    dash = json.loads((REPO / "deploy" / "grafana" / "ssp-serve.json").read_text())
    assert dash["uid"] == "ssp-serve" and dash["panels"]
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    for p in dash["panels"]:
        if p["type"] != "row":
            assert p["targets"] and all(t["expr"] for t in p["targets"])


# --- entry points -----------------------------------------------------------------------------

def make_n(*args: str) -> str:
    r = subprocess.run(["make", "-n", *args], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_make_serve_runs_the_multi_worker_launcher() -> None:
    out = make_n("serve", "PORT=8123")
    assert re.search(r"PORT=8123 \S*python -m app", out), out


def test_make_monitor_and_test_install_prometheus() -> None:
    for target in ("monitor", "test"):
        out = make_n(target)
        assert "command -v promtool" in out and "apt-get install" in out, out
    assert "tools/prom_local.py --target 127.0.0.1:8000" in make_n("monitor")
    assert "--prometheus" in make_n("loadtest")


def test_docker_image_runs_the_launcher() -> None:
    text = (REPO / "Dockerfile").read_text()
    assert 'CMD ["python", "-m", "app"]' in text
    assert "PROMETHEUS_MULTIPROC_DIR=" in text and "SSP_WORKERS=" in text


def test_api_keys_come_from_the_generated_secret_and_reload_is_off() -> None:
    from app.auth import parse_key_file

    pod = load("deployment.yaml")["spec"]["template"]["spec"]
    c, k = container(), load("kustomization.yaml")
    env = env_of(c)
    assert env["SSP_ALLOW_RELOAD"] == "false"
    (gen,) = k["secretGenerator"]
    assert k["generatorOptions"]["disableNameSuffixHash"]  # in-place updates reach the pods
    (vol,) = [v for v in pod["volumes"] if "secret" in v]
    assert vol["secret"]["secretName"] == gen["name"]
    (mount,) = [m for m in c["volumeMounts"] if m["name"] == vol["name"]]
    assert mount["readOnly"] and "subPath" not in mount  # subPath mounts are never updated
    (fname,) = gen["files"]
    assert env["SSP_API_KEYS_FILE"] == f"{mount['mountPath']}/{fname}"
    assert parse_key_file((K8S / fname).read_text(), fname) == []  # shipped without keys


def test_network_policy_admits_only_the_kustomization_namespaces() -> None:
    pol, k = load("networkpolicy.yaml"), load("kustomization.yaml")
    (rule,) = pol["spec"]["ingress"]
    (src,) = rule["from"]
    (expr,) = src["namespaceSelector"]["matchExpressions"]
    (patch,) = [p for p in k["patches"] if p["target"]["kind"] == "NetworkPolicy"]
    (op,) = yaml.safe_load(patch["patch"])
    assert op["path"] == "/spec/ingress/0/from/0/namespaceSelector/matchExpressions/0/values"
    assert expr["key"] == "kubernetes.io/metadata.name" and expr["operator"] == "In"
    assert op["value"] == expr["values"] and "monitoring" in op["value"]
    assert pol["spec"]["policyTypes"] == ["Ingress"]
    assert [p["port"] for p in rule["ports"]] == [c["name"] for c in container()["ports"]]
    assert pol["spec"]["podSelector"] == {"matchLabels": {"app.kubernetes.io/name": "ssp-serve"}}
