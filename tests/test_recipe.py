"""The README's recipe end to end on a tiny budget: `ssp train` (a few seconds, stopped inside
its epoch by --max-minutes with the validation inside the budget), `ssp export` (the served
name is the directory's name; overwriting refused; an untrained export flagged), then the
running service picks the model up with POST /v1/models/reload and answers by its name."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from ssp.cli import EXIT_USAGE, main
from ssp.core.calibration import BLEND_LAMBDAS
from ssp.data.windows import split_files

REPO = Path(__file__).resolve().parents[1]
BUDGET_MIN = 0.05  # 3 s
WALKERS = {"scenes": [{"agents": [  # hotel, biwi_hotel.txt-like walkers (metres)
    {"id": "a", "positions": [[1.0 + 0.35 * k, -3.0] for k in range(8)]},
    {"id": "b", "positions": [[4.0, -8.0 + 0.3 * k] for k in range(8)]}]}]}


VAL_FRAMES = 24  # frames kept of each val file in ``short_val_data``


@pytest.fixture
def short_val_data(tmp_path: Path, data_root: Path) -> Path:
    """The data set with the hotel split's val files cut to their first :data:`VAL_FRAMES`
    frames (27 protocol windows instead of 621; everything else linked): the export's
    calibration runs the network on every val window, which on the full files is most of the
    test's time."""
    root = tmp_path / "ethucy"
    (root / "trajectories").mkdir(parents=True)
    for name in ("splits.json", "scenes.json", "scenes"):
        (root / name).symlink_to(data_root / name)
    val = set(split_files("hotel", "val", data_root))
    for f in (data_root / "trajectories").iterdir():
        rel = f"trajectories/{f.name}"
        if rel not in val:
            (root / rel).symlink_to(f)
            continue
        lines = f.read_text().splitlines()
        frames = sorted({float(line.split()[0]) for line in lines if line.strip()})
        keep = set(frames[:VAL_FRAMES])
        (root / rel).write_text("".join(line + "\n" for line in lines
                                        if line.strip() and float(line.split()[0]) in keep))
    return root


@pytest.fixture
def store(tmp_path: Path) -> Path:
    """A model store holding the shipped default model (linked) and nothing else."""
    s = tmp_path / "model_store"
    s.mkdir()
    (s / "ssp-all").symlink_to(REPO / "model_store" / "ssp-all")
    return s


def test_train_export_reload_predict(tmp_path: Path, store: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    settings = Settings(model_store=store, background_load=False, warmup_passes=1,
                        allow_reload=True)
    with TestClient(create_app(settings), raise_server_exceptions=False) as service:
        assert service.get("/readyz").json()["models"] == ["ssp-all"]

        run = tmp_path / "runs" / "my-i3-hotel"
        assert main(["train", "--split", "hotel", "--variant", "i3", "--conf-weight", "0",
                     "--max-minutes", str(BUDGET_MIN), "--epochs", "3", "--epoch-windows",
                     "2000", "--batch-size", "2", "--val-windows", "4", "--threads", "1",
                     "--no-progress", "--out", str(run)]) == 0
        history = json.loads((run / "history.json").read_text())
        last = history[-1]
        assert [r["epoch"] for r in history] == [0, 1]  # stopped inside epoch 1 of 3
        assert last["partial"] is True and 0 < last["step"] < 1000
        assert last["elapsed_min"] * 60 <= BUDGET_MIN * 60 + 1.5  # validation included
        assert (run / "epoch001.pt").is_file() and (run / "best.pt").is_file()

        # the untrained epoch 0 exported: said loudly, and flagged in the manifest
        assert main(["export", str(run / "epoch000.pt"), str(store / "my-untrained"),
                     "--no-metrics"]) == 0
        assert "WARNING: my-untrained is the UNTRAINED network" in capsys.readouterr().err
        man = json.loads((store / "my-untrained" / "manifest.json").read_text())
        assert man["untrained"] is True and man["name"] == "my-untrained"

        assert main(["export", str(run / "epoch001.pt"), str(store / "my-i3-hotel"),
                     "--no-metrics"]) == 0
        printed = json.loads(capsys.readouterr().out)
        assert printed["name"] == "my-i3-hotel" and printed["untrained"] is False
        man = json.loads((store / "my-i3-hotel" / "manifest.json").read_text())
        assert man["name"] == "my-i3-hotel" and man["training"]["epoch"] == 1
        assert main(["export", str(run / "epoch000.pt"), str(store / "my-i3-hotel"),
                     "--no-metrics"]) == EXIT_USAGE  # no silent overwrite
        assert "--force" in capsys.readouterr().err
        assert json.loads((store / "my-i3-hotel" / "manifest.json").read_text()) == man

        rep = service.post("/v1/models/reload").json()
        assert sorted(rep["loaded"]) == ["my-i3-hotel", "my-untrained"]
        assert service.get("/v1/models/my-i3-hotel").json()["manifest"]["untrained"] is False
        r = service.post("/predict", json={**WALKERS, "model": "my-i3-hotel"})
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["model"]["name"] == "my-i3-hotel"
        agents = out["scenes"][0]["agents"]
        assert [a["id"] for a in agents] == ["a", "b"]
        assert all(len(a["positions"]) == 12 and a["source"] == "model" for a in agents)
        assert agents[0]["positions"][-1][0] > 1.0 + 0.35 * 7  # keeps walking along +x


def test_readout_recipe_serves_covariances(tmp_path: Path, store: Path, short_val_data: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """The README's recipe with the shipped kind of model (``--readout agent``): trained a few
    steps, exported (covariances calibrated on the split's val files, here shortened:
    ``short_val_data``), reloaded, asked by name: every agent comes back with 12 finite
    positions and 12 covariances."""
    settings = Settings(model_store=store, background_load=False, warmup_passes=1,
                        allow_reload=True)
    with TestClient(create_app(settings), raise_server_exceptions=False) as service:
        run = tmp_path / "runs" / "my-hotel"
        assert main(["train", "--readout", "agent", "--split", "hotel", "--variant", "ed",
                     "--epochs", "1", "--epoch-windows", "8", "--batch-size", "4",
                     "--val-windows", "4", "--threads", "1", "--no-progress",
                     "--data", str(short_val_data), "--out", str(run)]) == 0
        assert main(["export", str(run / "best.pt"), str(store / "my-hotel"),
                     "--no-metrics", "--data", str(short_val_data)]) == 0
        man = json.loads((store / "my-hotel" / "manifest.json").read_text())
        block = man["calibration"]["model"]
        assert man["readout"] == "agent" and len(block["scales"]) == 12
        assert block["lambda"] in BLEND_LAMBDAS
        assert len(block["along"]) == len(block["across"]) == len(block["still"]) == 12
        assert man["calibration"]["fitted_on"] == "hotel val files, 27 protocol windows"
        capsys.readouterr()
        assert "my-hotel" in service.post("/v1/models/reload").json()["loaded"]
        r = service.post("/predict", json={**WALKERS, "model": "my-hotel"})
        assert r.status_code == 200, r.text
        for a in r.json()["scenes"][0]["agents"]:
            assert a["source"] == "model"
            cov = np.asarray(a["covariance"])
            assert cov.shape == (12, 3) and np.isfinite(cov).all()
            assert (cov[:, 0] > 0).all() and (cov[:, 0] * cov[:, 2] > cov[:, 1] ** 2).all()
            assert np.isfinite(np.asarray(a["positions"])).all()
