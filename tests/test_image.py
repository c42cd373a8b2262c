"""The container image's parts that need no engine: the Dockerfile's defaults (it builds as it is
with internet), `make test` running the image test, the run options taken from the Kubernetes
Deployment, the pip settings passed to a build, and the answer comparison. The image itself is
built and run by `make image-test` (tools/image/check.py), which `make test` runs first."""

from __future__ import annotations

import copy
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tools.image import check, cpu, traffic
from tools.image.build import local_path, pip_build_args
from tools.image.engine import Engine

REPO = Path(__file__).resolve().parents[1]
DOCKERFILE = (REPO / "Dockerfile").read_text()


def test_dockerfile_defaults_are_the_official_base_and_the_cpu_torch_index() -> None:
    args = dict(re.findall(r"^ARG (\w+)(?:=(\S*))?$", DOCKERFILE, re.M))
    assert args["BASE"] == "python:3.11-slim"
    assert args["TORCH_INDEX_URL"] == "https://download.pytorch.org/whl/cpu"
    for pip_arg in ("PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_FIND_LINKS", "PIP_CERT"):
        assert args[pip_arg] == "", f"{pip_arg} must be unset unless passed"
    assert re.findall(r"^FROM .*$", DOCKERFILE, re.M) == ["FROM ${BASE} AS build", "FROM ${BASE}"]


def test_final_stage_is_the_venv_the_models_and_a_numeric_user() -> None:
    final = DOCKERFILE.split("\nFROM ${BASE}\n", 1)[1]
    assert "pip install" not in final and "apt-get" not in final  # no compiler, no pip cache
    assert "COPY --from=build /opt/venv /opt/venv" in final
    pod, c = check.deployment()
    psc = pod["securityContext"]
    # numeric, so that the kubelet can check runAsNonRoot against the image itself
    assert f"USER {psc['runAsUser']}:{psc['runAsGroup']}" in final
    assert final.rstrip().endswith('CMD ["python", "-m", "app"]')
    assert c["livenessProbe"]["httpGet"]["path"] in final.split("HEALTHCHECK", 1)[1]


def test_make_test_builds_and_runs_the_image_first() -> None:
    out = subprocess.run(["make", "-n", "test"], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout
    build, run, pytest_at = (out.find("tools.image.build"), out.find("tools.image.check"),
                             out.find("pytest"))
    assert 0 <= build < run < pytest_at, out
    deps = subprocess.run(["make", "-n", "image-deps"], cwd=REPO, capture_output=True,
                          text=True, check=True).stdout
    assert "apt-get install" in deps and "podman runc debootstrap" in deps


def test_run_options_are_what_the_deployment_asks(tmp_path: Path) -> None:
    pod, c = check.deployment()
    env = {"PORT": "1234", "PROMETHEUS_MULTIPROC_DIR": "/run/ssp-metrics"}
    opts = check.run_options(pod, c, env, tmp_path)
    joined = " ".join(opts)
    psc = pod["securityContext"]
    assert f"--user {psc['runAsUser']}:{psc['runAsGroup']}" in joined
    assert "--read-only" in opts and "--cap-drop=ALL" in opts and "no-new-privileges" in opts
    tmpfs = {o.split(":")[0] for o, prev in zip(opts[1:], opts, strict=False)
             if prev == "--tmpfs"}
    assert tmpfs == {"/tmp", "/run/ssp-metrics"}
    assert f"{tmp_path}:/etc/ssp-serve/keys:ro" in opts
    assert "PORT=1234" in opts
    res = c["resources"]  # the kubelet's mapping: shares = 1024 x the CPU request
    assert f"--cpu-shares={round(1024 * check.cpus(res['requests']['cpu']))}" in opts
    assert f"--memory={check.mebibytes(res['limits']['memory'])}m" in opts
    assert check.mebibytes("2Gi") == 2048 and check.cpus("500m") == 0.5

    writable = copy.deepcopy(c)
    writable["securityContext"]["readOnlyRootFilesystem"] = False
    with pytest.raises(AssertionError, match="read-only"):
        check.run_options(pod, writable, env, tmp_path)


def test_pip_settings_mount_local_folders_into_a_podman_build(tmp_path: Path) -> None:
    wheels, index = tmp_path / "wheels", tmp_path / "pypi" / "simple"
    wheels.mkdir()
    index.mkdir(parents=True)
    settings = {"find-links": str(wheels),
                "extra-index-url": f"file://{index} https://example.org/simple",
                "index-url": "https://pypi.org/simple", "cert": str(tmp_path / "gone.pem")}
    podman = Engine("podman", ("podman",))
    args, mounts = pip_build_args(podman, settings, lambda m: None)
    assert f"PIP_FIND_LINKS={wheels}" in args
    assert f"PIP_EXTRA_INDEX_URL=file://{index} https://example.org/simple" in args
    assert "PIP_INDEX_URL=https://pypi.org/simple" in args
    assert not any(a.startswith("PIP_CERT") for a in args)  # a file that is not there
    # a local index's pages name the files beside simple/: its parent is mounted
    assert mounts == ["-v", f"{wheels}:{wheels}:ro", "-v", f"{index.parent}:{index.parent}:ro"]

    notes: list[str] = []
    args, mounts = pip_build_args(Engine("docker", ("docker",)), settings, notes.append)
    assert mounts == [] and "PIP_EXTRA_INDEX_URL=https://example.org/simple" in args
    assert not any(a.startswith("PIP_FIND_LINKS") for a in args) and len(notes) == 2
    assert local_path("https://x/simple") is None and local_path("file:///a%20b") == Path("/a b")


def test_compare_fails_on_any_difference_beyond_the_tolerance() -> None:
    a = {"positions": np.zeros((2, 12, 2)), "fallback": np.array([True, False])}
    assert traffic.compare("x", a, copy.deepcopy(a)) == 0.0
    near = copy.deepcopy(a)
    near["positions"][1, 5, 0] = 0.5 * traffic.TOL_M
    assert traffic.compare("x", near, a) == pytest.approx(0.5 * traffic.TOL_M)
    far = copy.deepcopy(a)
    far["positions"][1, 5, 0] = 3 * traffic.TOL_M
    with pytest.raises(AssertionError, match="positions: differs by"):
        traffic.compare("x", far, a)
    nan = copy.deepcopy(a)
    nan["positions"][0, 0, 0] = np.nan
    with pytest.raises(AssertionError, match="NaN"):
        traffic.compare("x", nan, a)
    flipped = copy.deepcopy(a)
    flipped["fallback"][0] = False
    with pytest.raises(AssertionError, match="fallback: values differ"):
        traffic.compare("x", flipped, a)
    with pytest.raises(AssertionError, match="outputs"):
        traffic.compare("x", {"positions": a["positions"]}, a)


def test_time_limits_are_judged_unless_other_work_took_the_cores() -> None:
    notes: list[str] = []
    assert check.judge("/readyz", 9.9, 10, others=1.5, log=notes.append) and not notes
    assert not check.judge("/readyz", 12.0, 10, others=cpu.BUSY_CORES + 0.1, log=notes.append)
    assert "not judged" in notes[0]
    with pytest.raises(AssertionError, match="not ready within 10 s"):
        check.judge("/readyz", 10.5, 10, others=cpu.BUSY_CORES - 0.1, log=notes.append)


def test_cpu_accounting_reads_this_machine() -> None:
    import os

    before, mine = cpu.machine_busy_s(), cpu.cgroup_cpu_s(os.getpid())
    sum(i * i for i in range(2_000_000))  # some CPU of this process
    assert cpu.machine_busy_s() > before and cpu.cgroup_cpu_s(os.getpid()) > mine
    assert cpu.others_cores(cpu.machine_busy_s() + 100, 0.0, 1.0) == 0.0  # never negative
