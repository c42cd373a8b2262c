"""Helpers of the service tests: small synthetic TorchScript models and request builders.

The synthetic models honour the real export's I/O contract (see ``ssp.contracts.predictor``) and
are run
through the real rasterise -> forward -> decode path. They copy the localization field of the
last observation (``l_obs``) into every future step, shifted by a drift of ``drift`` cells per
step along +x, so the decoder chains every isolated agent and its prediction is known exactly:
``last + (k + 1) * drift * 0.4 m`` at future step k. Variants:

* ``ssp-all`` (the default name): drift 0.25 cells (0.1 m) per step;
* ``ssp-lost``: confidence 0 everywhere, so the decoder loses every agent at step 1;
* ``ssp-sem``: ``uses_semantics: true``, drift = 0.5 cells times the mean of semantic channel 0
  of the window (so the scene map's influence is visible in the output).
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import torch

from app.settings import Settings
from ssp.contracts.manifest import write_manifest
from ssp.core.geometry import RasterSpec, Window
from ssp.models.ssp.decoder import DecoderConfig
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION

REPO = Path(__file__).resolve().parents[2]
DRIFT_CELLS = 0.25
CELL_M = RasterSpec().cell_m


class SyntheticSSP(torch.nn.Module):
    """Copies ``l_obs`` into each future step with a per-step drift along +x (see module doc)."""

    def __init__(self, drift: float, p_scale: float = 1.0, sem_gain: float = 0.0,
                 pred_steps: int = 12) -> None:
        super().__init__()
        # A real (zero-initialised) conv over occupancy + semantics, so the graph uses them.
        self.context = torch.nn.Conv2d(8 + 5, 1, kernel_size=3, padding=1)
        torch.nn.init.zeros_(self.context.weight)
        torch.nn.init.zeros_(self.context.bias)
        self.drift = drift
        self.p_scale = p_scale
        self.sem_gain = sem_gain
        self.pred_steps = pred_steps

    def forward(self, occupancy: torch.Tensor, semantics: torch.Tensor, l_obs: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        b = occupancy.shape[0]
        x = torch.nn.functional.avg_pool2d(torch.cat([occupancy, semantics], 1), 4)
        ctx = self.context(x)  # [B, 1, 64, 64], zeros
        drift = self.drift + self.sem_gain * semantics[:, 0].mean(dim=(1, 2))  # [B]
        steps = torch.arange(1, self.pred_steps + 1, dtype=torch.float32).view(1, -1, 1, 1)
        dx = l_obs[:, 0:1]
        dy = l_obs[:, 1:2].expand(b, self.pred_steps, -1, -1)
        p = (l_obs[:, 2:3] * self.p_scale).expand(b, self.pred_steps, -1, -1) + ctx
        shift = drift.view(b, 1, 1, 1) * steps  # [B, T, 1, 1]
        cur_x = dx + shift
        prev_x = dx + shift - drift.view(b, 1, 1, 1)
        loc = torch.stack([cur_x, dy, p], dim=2)
        assoc = torch.stack([prev_x, dy, cur_x, dy, p], dim=2)
        return loc, assoc


def write_model(store: Path, name: str, module: torch.nn.Module, uses_semantics: bool = False,
                spec: RasterSpec | None = None) -> Path:
    """Script ``module`` and write ``<store>/<name>/{model.pt, manifest.json}`` (raster
    ``spec``, default :class:`RasterSpec`)."""
    d = store / name
    d.mkdir(parents=True, exist_ok=True)
    torch.jit.script(module.eval()).save(str(d / "model.pt"))
    manifest = {
        "name": name, "version": "0.0.1-test", "variant": "synthetic",
        "obs_steps": 8, "pred_steps": 12, "step_s": 0.4,
        "raster": (spec or RasterSpec()).to_dict(), "decoder": DecoderConfig().to_dict(),
        "fields": {"localization": LOCALIZATION.to_dict(), "association": ASSOCIATION.to_dict()},
        "uses_semantics": uses_semantics,
    }
    write_manifest(d, manifest)
    return d


PLAZA_WINDOW = Window(100.0, 200.0)  # the test scene bundle's placement


def make_settings(store: Path, **overrides: object) -> Settings:
    base: dict[str, object] = {"model_store": store, "background_load": False,
                               "warmup_passes": 1, "batch_wait_ms": 1.0}
    base.update(overrides)
    return Settings(**base)


def agent(aid: str, last: tuple[float, float], vel: tuple[float, float] = (0.3, 0.0),
          n: int = 8) -> dict:
    """An agent walking at ``vel`` m per step, ``n`` positions ending at ``last``."""
    k = np.arange(n - 1, -1, -1)[:, None]
    pos = np.asarray(last)[None, :] - k * np.asarray(vel)[None, :]
    return {"id": aid, "positions": pos.round(4).tolist()}


def metric_value(text: str, name: str, **labels: str) -> float:
    """Value of the sample ``name{labels...}`` in a Prometheus text exposition (0 if absent)."""
    for line in text.splitlines():
        if not line.startswith(name + "{") and not line.startswith(name + " "):
            continue
        m = re.match(r"^(\w+)(?:\{(.*)\})? (\S+)$", line)
        assert m, line
        got = dict(re.findall(r'(\w+)="([^"]*)"', m.group(2) or ""))
        if m.group(1) == name and all(got.get(k) == v for k, v in labels.items()):
            return float(m.group(3))
    return 0.0


class SyntheticReadout(torch.nn.Module):
    """A read-out model (``readout: agent``, :class:`ssp.models.ssp.predictor.ReadoutPredictor`'s
    contract): every agent moves ``drift_px`` pixels per step along +x from its last observed
    pixel, with the covariance ``(k, 0, k) * var_px2`` px^2 at future step ``k``."""

    def __init__(self, drift_px: float = 1.0, var_px2: float = 4.0, pred_steps: int = 12
                 ) -> None:
        super().__init__()
        self.drift_px = drift_px
        self.var_px2 = var_px2
        self.pred_steps = pred_steps

    def forward(self, occupancy: torch.Tensor, semantics: torch.Tensor, tracks: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        last = tracks[:, :, -1]  # [B, N, 2], "now" (NaN for padding rows)
        k = torch.arange(1, self.pred_steps + 1, dtype=torch.float32).view(1, 1, -1)
        dx = (k * self.drift_px).unsqueeze(-1)
        pos = last.unsqueeze(2) + torch.cat([dx, torch.zeros_like(dx)], -1)
        var = (k * self.var_px2).expand(tracks.shape[0], tracks.shape[1], -1)
        cov = torch.stack([var, torch.zeros_like(var), var], -1)
        return pos, cov


# A calibration block as ssp export writes it (ssp.core.calibration): model scales and the
# constant-velocity covariance of the fallbacks, m^2 per step.
CALIBRATION = {
    "model_scales": [1.5] * 12,
    "cv": {"along": [0.01 * (k + 1) ** 2 for k in range(12)],
           "across": [0.005 * (k + 1) ** 2 for k in range(12)],
           "still": [0.02 * (k + 1) for k in range(12)], "scales": [1.0] * 12},
}


def write_readout_model(store: Path, name: str) -> Path:
    """:class:`SyntheticReadout` as a calibrated read-out model of the store."""
    d = write_model(store, name, SyntheticReadout())
    manifest = json.loads((d / "manifest.json").read_text())
    manifest.update({"readout": "agent", "calibration": CALIBRATION})
    write_manifest(d, manifest)
    return d


# ``python -m app`` (app.__main__.main: settings, workers, server options, metrics directory)
# serving on a listening socket bound to port 0 by the test and handed over as argv[1]: only
# uvicorn's bind is replaced (its ``fd``), so no port is picked, released and bound again by
# the server (a race with any other process, e.g. a parallel test worker).
LAUNCH_ON_FD = ("import sys, uvicorn, app.__main__ as launch; fd = int(sys.argv[1]); "
                "run = uvicorn.run; uvicorn.run = lambda target, **o: run(target, fd=fd, "
                "**{k: v for k, v in o.items() if k not in ('host', 'port')}); launch.main()")


def start_python_m_app(env: dict[str, str], **popen: object
                       ) -> tuple[subprocess.Popen, int]:
    """``python -m app`` as :data:`LAUNCH_ON_FD` runs it, with ``env``, in the repository;
    returns the process and the port it serves on (the socket is closed here: the server holds
    its own copy)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(128)
        proc = subprocess.Popen([sys.executable, "-c", LAUNCH_ON_FD, str(sock.fileno())],
                                cwd=REPO, env=env, pass_fds=(sock.fileno(),), **popen)
        return proc, int(sock.getsockname()[1])


# -- several worker processes (SSP_WORKERS) --------------------------------------------------

def live_worker_pids(mp_dir: Path) -> set[int]:
    """Pids of the workers with live-gauge files in the multiprocess metrics directory."""
    return {int(f.stem.rsplit("_", 1)[1]) for f in mp_dir.glob("gauge_livemin_*.db")}


def scrape(base: str) -> str:
    """``/metrics`` over a new connection (so that scrapes reach either worker)."""
    r = httpx.get(base + "/metrics", headers={"Connection": "close"}, timeout=30)
    assert r.status_code == 200
    return r.text


def wait_two_ready_workers(proc: subprocess.Popen, base: str, mp_dir: Path,
                           timeout_s: float = 90.0, exclude: int = -1) -> set[int]:
    """The pids of two workers once both have set ``ssp_ready`` (``exclude``: a dead one)."""
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
        try:
            # The workers whose files are there before the scrape are the ones it read: a
            # worker that starts while it runs (a replacement) is not in its ssp_ready.
            before = live_worker_pids(mp_dir) - {exclude}
            text = scrape(base)  # a scrape also drops the files of dead workers
            pids = live_worker_pids(mp_dir) - {exclude}
            if len(pids) == 2 and pids == before and metric_value(text, "ssp_ready") == 1:
                return pids
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError("two ready workers not seen in time")


def stop_server(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 30 s."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
