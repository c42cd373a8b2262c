"""Which container engine builds and runs the image, and with which options.

docker when its daemon answers, else podman (root, the OCI runtime runc). On these machines
podman needs the host's network (no network back end for containers) and explicit limits of open
files and processes (its defaults are refused): those options go on every ``build`` and ``run``;
a container's cgroup is made beside the machine's other processes (see :func:`detect`).
podman builds in Docker's image format, the only one that keeps the ``HEALTHCHECK``.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass, field

LIMITS = ("--ulimit", "nofile=4096:4096", "--ulimit", "nproc=4096:4096")


class EngineError(RuntimeError):
    """No usable container engine (says what to install)."""


@dataclass(frozen=True)
class Engine:
    name: str  # "docker" or "podman"
    cmd: tuple[str, ...]  # the engine with its global options
    build_opts: tuple[str, ...] = field(default=())
    run_opts: tuple[str, ...] = field(default=())

    @property
    def mounts_in_build(self) -> bool:
        """Whether ``build`` takes ``-v`` (podman); docker builds see the context only."""
        return self.name == "podman"

    def __call__(self, *args: str, timeout: float | None = None, check: bool = True,
                 capture: bool = True) -> subprocess.CompletedProcess[str]:
        """Run ``<engine> args...``; raises EngineError with its output when it fails."""
        r = subprocess.run([*self.cmd, *args], capture_output=capture, text=True,
                           timeout=timeout)
        if check and r.returncode != 0:
            out = ((r.stdout or "") + (r.stderr or "")).strip()[-3000:]
            raise EngineError(f"{self.name} {args[0]} failed (exit {r.returncode}):\n{out}")
        return r

    def has_image(self, tag: str) -> bool:
        return self("image", "inspect", tag, check=False, timeout=60).returncode == 0

    def image_size(self, tag: str) -> int:
        """The image's size in bytes, as the engine reports it (all layers, uncompressed)."""
        return int(self("image", "inspect", "--format", "{{.Size}}", tag, timeout=60)
                   .stdout.strip())


def _docker_daemon() -> bool:
    if shutil.which("docker") is None:
        return False
    try:
        return subprocess.run(["docker", "info"], capture_output=True,
                              timeout=20).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def detect() -> Engine:
    """docker with a daemon, else podman (runc, the host network, explicit limits)."""
    if _docker_daemon():
        return Engine("docker", ("docker",), build_opts=("--network", "host"),
                      run_opts=("--network", "host"))
    podman = shutil.which("podman")
    if podman is None:
        raise EngineError("no container engine: neither a docker daemon nor podman "
                          "(`make image-deps` installs podman, runc and debootstrap)")
    glob: tuple[str, ...] = (podman,)
    if shutil.which("runc"):
        glob += ("--runtime", "runc")
    # --cgroup-parent=/: the container's cgroup beside the machine's other processes (podman's
    # default parent is one shared group of weight 1024), so its CPU shares (the Deployment's
    # CPU request, tools/image/check.py) weigh against them as a pod's cgroup does on a node.
    return Engine("podman", glob,
                  build_opts=("--network", "host", "--format", "docker", *LIMITS),
                  run_opts=("--network", "host", "--cgroup-parent=/", *LIMITS))
