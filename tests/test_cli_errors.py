"""Every `ssp` command answers a missing data directory, model, checkpoint or scene file with
one `ssp: error: ...` line and exit code 2, never a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ssp.cli import EXIT_USAGE, main

REPO = Path(__file__).resolve().parents[1]


def _one_error_line(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("ssp: error: ")]
    assert len(errors) == 1, err
    assert "Traceback" not in "\n".join(err)
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


@pytest.mark.parametrize("argv", [
    ["eval", "--method", "cv", "--splits", "hotel", "--data", "{missing}"],
    ["train", "--split", "hotel", "--data", "{missing}", "--out", "{tmp}/run"],
])
def test_missing_data_directory(argv: list[str], tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "no-such-data"
    argv = [a.format(missing=missing, tmp=tmp_path) for a in argv]
    assert main(argv) == EXIT_USAGE
    _one_error_line(capsys, str(missing), "SSP_DATA")


def test_missing_model_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "model_store" / "nope"
    assert main(["eval", "--method", "model", "--model", str(missing), "--splits",
                 "hotel"]) == EXIT_USAGE
    _one_error_line(capsys, "no model at", str(missing), "manifest.json")


def test_model_directory_without_weights(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "manifest.json").write_text("{}")
    assert main(["eval", "--method", "model", "--model", str(tmp_path / "m"), "--splits",
                 "hotel"]) == EXIT_USAGE
    _one_error_line(capsys, "no model.pt")


def test_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(tmp_path / "best.pt"), str(tmp_path / "m")]) == EXIT_USAGE
    _one_error_line(capsys, str(tmp_path / "best.pt"))
    assert not (tmp_path / "m").exists()


def test_export_refuses_to_overwrite_a_model(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "model_store" / "ssp-all"
    model.mkdir(parents=True)
    (model / "manifest.json").write_text('{"name": "ssp-all"}')
    assert main(["export", str(tmp_path / "best.pt"), str(model)]) == EXIT_USAGE
    _one_error_line(capsys, "already holds a model", "--force")
    assert json.loads((model / "manifest.json").read_text()) == {"name": "ssp-all"}
    assert main(["export", str(tmp_path / "best.pt")]) == EXIT_USAGE
    _one_error_line(capsys, "OUT_DIR", "--name")


def test_missing_scene_definition(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scene", "build", str(tmp_path / "my_scene.json"), "--store",
                 str(tmp_path)]) == EXIT_USAGE
    _one_error_line(capsys, "my_scene.json")


def test_console_command_prints_one_line(tmp_path: Path) -> None:
    env = {**os.environ, "SSP_DATA": str(tmp_path / "nothing-here"), "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-m", "ssp.cli", "eval", "--method", "cv", "--splits",
                        "hotel"], capture_output=True, text=True, env=env, cwd=tmp_path,
                       timeout=120)
    assert r.returncode == EXIT_USAGE
    assert r.stderr.strip().splitlines() == [
        f"ssp: error: no ETH/UCY data at {tmp_path / 'nothing-here'} (expected splits.json); "
        "pass --data DIR or set SSP_DATA"]


def test_scene_tool_missing_data(tmp_path: Path) -> None:
    env = {**os.environ, "SSP_DATA": str(tmp_path / "nothing-here"), "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, str(REPO / "tools" / "scene_tool.py"), "check"],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == EXIT_USAGE
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("scene_tool: error: no ETH/UCY data at ")


# One convention for every subcommand: a usage mistake (argparse's own) and a refused input
# (the command's) both print one `ssp: error: ...` line and exit 2.
USAGE_MISTAKES = [
    (["eval"], "eval: the following arguments are required: --method"),
    (["eval", "--method", "model", "--splits", "hotel"], "eval: --method model needs --model"),
    (["eval", "--method", "cv", "--decoder", "nonsense"], "eval: "),
    (["eval", "--method", "nope"], "eval: argument --method: invalid choice"),
    (["train", "--split", "nowhere", "--variant", "i3"], "train: argument --split"),
    (["train", "--split", "hotel", "--epochs", "many"], "train: argument --epochs"),
    (["export"], "export: the following arguments are required"),
    (["export", "best.pt", "out", "--no-such-option"], "unrecognized arguments"),
    (["scene"], "the following arguments are required"),
    (["scene", "build"], "scene build: the following arguments are required"),
    (["no-such-command"], "argument COMMAND: invalid choice"),
]


@pytest.mark.parametrize("argv,needle", USAGE_MISTAKES, ids=[" ".join(a) for a, _ in
                                                              USAGE_MISTAKES])
def test_every_subcommand_reports_mistakes_one_way(argv: list[str], needle: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's usage errors exit from parse_args
        code = e.code
    assert code == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ssp: error: "), err
    assert needle in err[0], err[0]
