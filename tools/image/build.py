"""``make image``: build the Dockerfile with docker or podman (:mod:`tools.image.engine`).

    python -m tools.image.build [--tag ssp-serve:0.1.0] [--base IMAGE] [--report FILE]

The base is the Dockerfile's default (the official ``python:3.11-slim``) when the engine has it
or can pull it; otherwise one made from Debian's packages by ``scripts/image_base.sh``
(debootstrap, cached under a tag naming the script's hash). torch comes from the Dockerfile's
CPU wheel index when that answers; otherwise ``TORCH_INDEX_URL`` is left empty and pip's own
settings of this machine (``pip config list`` and ``PIP_*``: index, extra indexes, find-links,
certificate) are passed as build arguments, their local folders and files (a local index: the
folder above its pages) mounted read-only into the build (podman only). The build's time, the
base and the image's size go to ``--report`` (JSON, default build/image/build.json).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from urllib.parse import unquote, urlparse

from tools.image.engine import Engine, EngineError, detect

REPO = Path(__file__).resolve().parents[2]
OFFICIAL_BASE = "docker.io/library/python:3.11-slim"
TORCH_INDEX_URL = "https://download.pytorch.org/whl/cpu"  # the Dockerfile's default
BASE_SCRIPT = REPO / "scripts" / "image_base.sh"
PIP_KEYS = ("index-url", "extra-index-url", "find-links", "cert")
SCOPE_RANK = {":env:": 3, "site": 2, "user": 1, "global": 0}


def local_base_tag() -> str:
    digest = hashlib.sha256(BASE_SCRIPT.read_bytes()).hexdigest()[:12]
    return f"localhost/ssp-base:bookworm-{digest}"


def choose_base(engine: Engine, log) -> tuple[str, bool]:
    """(base image, whether it was made here now)."""
    if engine.has_image(OFFICIAL_BASE):
        return OFFICIAL_BASE, False
    pulled = engine("pull", "-q", OFFICIAL_BASE, check=False, timeout=300)
    if pulled.returncode == 0:
        return OFFICIAL_BASE, False
    log(f"{OFFICIAL_BASE} cannot be pulled ({pulled.stderr.strip().splitlines()[-1:]}): "
        "a base from Debian's packages")
    tag = local_base_tag()
    made = not engine.has_image(tag)
    subprocess.run(["bash", str(BASE_SCRIPT), tag, engine.cmd[0]], check=True)
    return tag, made


def reachable(url: str, timeout_s: float = 15.0) -> bool:
    try:
        with urllib.request.urlopen(url.rstrip("/") + "/torch/", timeout=timeout_s) as r:
            return r.status == 200
    except OSError:
        return False


def host_pip_settings() -> dict[str, str]:
    """pip's effective index, extra indexes, find-links and certificate on this machine."""
    out = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True,
                         text=True, check=True).stdout
    best: dict[str, tuple[int, str]] = {}
    for line in out.splitlines():
        name, _, value = line.partition("=")
        scope, _, key = name.rpartition(".")
        if key in PIP_KEYS:
            rank = SCOPE_RANK.get(scope, 0)
            if key not in best or rank >= best[key][0]:
                best[key] = (rank, value.strip().strip("'\""))
    return {k: v for k, (_, v) in best.items()}


def local_path(item: str) -> Path | None:
    """The folder or file that a pip setting's item names on this machine, if any."""
    if item.startswith("file:"):
        return Path(unquote(urlparse(item).path))
    return Path(item) if item.startswith("/") else None


def pip_build_args(engine: Engine, settings: dict[str, str], log) -> tuple[list[str], list[str]]:
    """(build arguments PIP_*, mount options) for ``settings``; local items are mounted at the
    same path (podman), or dropped with a note (docker builds cannot mount)."""
    args, mounts = [], []
    for key, value in settings.items():
        kept = []
        for item in value.split():
            path = local_path(item)
            if path is not None:
                if not path.exists():
                    continue
                if not engine.mounts_in_build:
                    log(f"pip {key} {item}: a local path, not visible to a docker build")
                    continue
                # a local index's pages name files beside its simple/ folder
                top = path.parent if key.endswith("index-url") else path
                mounts += ["-v", f"{top}:{top}:ro"]
            kept.append(item)
        if kept:
            args += ["--build-arg", f"PIP_{key.upper().replace('-', '_')}={' '.join(kept)}"]
    return args, mounts


def build(engine: Engine, tag: str, base: str | None, log) -> dict:
    t0 = time.monotonic()
    made_base = False
    if base is None:
        base, made_base = choose_base(engine, log)
    t_base = time.monotonic() - t0
    args = ["--build-arg", f"BASE={base}"]
    mounts: list[str] = []
    if not reachable(TORCH_INDEX_URL):
        log(f"{TORCH_INDEX_URL} does not answer: torch from pip's settings of this machine")
        args += ["--build-arg", "TORCH_INDEX_URL="]
        pip_args, mounts = pip_build_args(engine, host_pip_settings(), log)
        args += pip_args
    cmd = ["build", *engine.build_opts, *mounts, *args, "-t", tag, str(REPO)]
    log(" ".join([*engine.cmd, *cmd]))
    t1 = time.monotonic()
    r = subprocess.run([*engine.cmd, *cmd])
    if r.returncode != 0:
        raise EngineError(f"{engine.name} build failed (exit {r.returncode}); its output is above")
    t_build = time.monotonic() - t1
    return {"tag": tag, "engine": engine.name, "base": base, "base_made_s":
            round(t_base, 1) if made_base else None, "build_s": round(t_build, 1),
            "total_s": round(time.monotonic() - t0, 1), "size_bytes": engine.image_size(tag)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tag", default="ssp-serve:0.1.0")
    p.add_argument("--base", help="base image (default: the official one, else a local one)")
    p.add_argument("--report", type=Path, default=REPO / "build" / "image" / "build.json")
    a = p.parse_args(argv)

    def log(msg: str) -> None:
        print(f"image: {msg}", file=sys.stderr, flush=True)

    try:
        info = build(detect(), a.tag, a.base, log)
    except (EngineError, subprocess.CalledProcessError) as e:
        print(f"image: error: {e}", file=sys.stderr)
        return 1
    a.report.parent.mkdir(parents=True, exist_ok=True)
    a.report.write_text(json.dumps(info, indent=1) + "\n")
    log(f"{a.tag}: {info['size_bytes'] / 1e9:.3f} GB, built in {info['total_s']:.0f} s "
        f"({a.report.relative_to(REPO) if a.report.is_relative_to(REPO) else a.report})")
    return 0


if __name__ == "__main__":
    os.chdir(REPO)
    sys.exit(main())
