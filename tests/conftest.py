"""Fixtures shared by the library tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# One OpenMP (torch intra-op) thread per process, unless the caller says otherwise: the tests
# run in two processes (``make test``: pytest-xdist) beside the servers and tools they start,
# all inherit this, and on a 2-core machine more threads per process only oversubscribe the
# cores (idle OpenMP threads spin and take CPU from the other processes; measured, issue 16:
# half the CPU time on the torch-heavy test files). Set before anything imports torch.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from ssp.data.ethucy import data_dir  # noqa: E402


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The ETH/UCY directory (``SSP_DATA`` or ``../shared/datasets/ethucy``); fails if absent."""
    return data_dir(os.environ.get("SSP_DATA"))
