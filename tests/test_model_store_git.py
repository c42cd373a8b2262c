"""Models and scenes a user exports into model_store/ (the README's training recipe, the
client docs' own scene) are ignored by git, while the shipped ones stay tracked."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True,
                          timeout=60)


@pytest.fixture(scope="module", autouse=True)
def _a_git_checkout() -> None:
    if _git("rev-parse", "--is-inside-work-tree").stdout.strip() != "true":
        pytest.skip("not a git checkout (e.g. the Docker image): nothing to ignore")


@pytest.mark.parametrize("path", ["model_store/my-zara1/model.pt",
                                  "model_store/my-zara1/manifest.json",
                                  "model_store/scenes/my-plaza/mask.npz",
                                  "model_store/ssp-mine/model.pt"])
def test_a_users_export_is_ignored(path: str) -> None:
    r = _git("check-ignore", "-q", "--no-index", path)
    assert r.returncode == 0, f"{path} would show as an untracked file of the repository"


def test_the_shipped_models_are_still_tracked() -> None:
    tracked = _git("ls-files", "model_store").stdout.split()
    assert "model_store/ssp-all/model.pt" in tracked
    assert "model_store/scenes/eth/replay.json" in tracked or any(
        p.startswith("model_store/scenes/eth/") for p in tracked)


def test_the_recipe_says_where_the_model_goes() -> None:
    readme = (REPO / "README.md").read_text()
    assert "model_store/.gitignore" in readme
