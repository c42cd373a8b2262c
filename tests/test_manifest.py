"""The typed manifest (ssp/contracts/manifest.py): every shipped manifest reads, a malformed one
raises an error that names the file and the field, and what is written reads back the same."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ssp.contracts.manifest import KINDS, Manifest, ManifestError, write_manifest
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec
from ssp.registry import LOADERS

STORE = Path(__file__).resolve().parent.parent / "model_store"
SHIPPED = sorted(STORE.glob("*/manifest.json"))


def test_the_store_ships_every_kind():
    raw = [json.loads(p.read_text()) for p in SHIPPED]
    assert {r.get("kind", "ssp") for r in raw} == set(KINDS)
    assert len(SHIPPED) >= 20


@pytest.mark.parametrize("path", SHIPPED, ids=[p.parent.name for p in SHIPPED])
def test_every_shipped_manifest_reads(path: Path):
    raw = json.loads(path.read_text())
    m = Manifest.read(path.parent)
    assert m.raw == raw
    assert m.kind == raw.get("kind", "ssp") and m.name == raw["name"] == path.parent.name
    assert (m.obs_steps, m.pred_steps, m.step_s) == (raw["obs_steps"], raw["pred_steps"],
                                                     raw["step_s"])
    assert m.raster == RasterSpec.from_dict(raw["raster"])
    assert m.uses_semantics is raw["uses_semantics"]
    assert m.decoder == raw.get("decoder") and m.calibration == raw.get("calibration")
    assert m.readout == raw.get("readout")


def test_defaults_of_an_old_minimal_manifest():
    m = Manifest.from_dict({"name": "x", "raster": DEFAULT_SPEC.to_dict()})
    assert (m.kind, m.version, m.obs_steps, m.pred_steps, m.step_s) == ("ssp", "0", 8, 12, 0.4)
    assert m.readout is None and m.calibration is None


@pytest.mark.parametrize(("change", "field", "problem"), [
    ({"kind": "mystery"}, "kind", "unknown model kind 'mystery'"),
    ({"obs_steps": "8"}, "obs_steps", "expected int, got str"),
    ({"pred_steps": 0}, "pred_steps", "must be positive"),
    ({"step_s": True}, "step_s", "got a boolean"),
    ({"raster": {"size": 256}}, "raster", "not a raster spec"),
    ({"readout": "fields"}, "readout", "expected absent or 'agent'"),
    ({"calibration": [1, 2]}, "calibration", "expected dict, got list"),
    ({"manifest_version": 2}, "manifest_version", "unsupported version 2"),
    ({"uses_semantics": "yes"}, "uses_semantics", "expected bool"),
])
def test_a_malformed_field_is_named_with_the_file(tmp_path: Path, change, field, problem):
    d = {"name": "m", "raster": DEFAULT_SPEC.to_dict(), **change}
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(ManifestError, match=problem) as e:
        Manifest.read(tmp_path)
    assert e.value.field == field and e.value.source == str(tmp_path / "manifest.json")
    assert str(tmp_path / "manifest.json") in str(e.value) and repr(field) in str(e.value)


def test_an_ssp_manifest_needs_its_raster_and_json_must_parse(tmp_path: Path):
    with pytest.raises(ManifestError, match="'raster': missing"):
        Manifest.from_dict({"name": "m"}, "here.json")
    Manifest.from_dict({"name": "m", "kind": "social-lstm"})  # Social-LSTM: default raster
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ManifestError, match="not valid JSON"):
        Manifest.read(tmp_path)


def test_write_validates_and_reads_back(tmp_path: Path):
    d = {"name": "m", "version": "1", "raster": DEFAULT_SPEC.to_dict(), "readout": "agent",
         "calibration": {"cv": {}}, "metrics": {"test": {"ade": 0.5}}}
    written = write_manifest(tmp_path, d)
    assert Manifest.read(tmp_path) == written and Manifest.read(tmp_path).raw == d
    with pytest.raises(ManifestError, match="'kind'"):
        write_manifest(tmp_path / "bad", {**d, "kind": "other"})
    assert not (tmp_path / "bad").exists()


def test_the_registry_has_one_loader_per_kind():
    assert set(LOADERS) == set(KINDS)


@pytest.mark.parametrize("name", ["ssp-i3-eth", "slstm-eth"])
def test_every_loaded_model_is_a_predictor(name: str):
    """What the registry returns honours the contract the service and ``ssp eval`` use."""
    from ssp.contracts.predictor import Predictor, StagedPredictor
    from ssp.registry import load_predictor

    pred = load_predictor(STORE / name)
    assert isinstance(pred, Predictor) and isinstance(pred, StagedPredictor)
    assert pred.meta == Manifest.read(STORE / name) and pred.manifest == pred.meta.raw
    assert (pred.name, pred.obs_steps, pred.pred_steps, pred.step_s) == (name, 8, 12, 0.4)
