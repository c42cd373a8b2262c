"""Fixtures shared by the library tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from ssp.data.ethucy import data_dir


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The ETH/UCY directory (``SSP_DATA`` or ``../shared/datasets/ethucy``); fails if absent."""
    return data_dir(os.environ.get("SSP_DATA"))
