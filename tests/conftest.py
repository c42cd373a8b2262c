"""Fixtures shared by the library tests."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

# One OpenMP (torch intra-op) thread per process, unless the caller says otherwise: the tests
# run in two processes (``make test``: pytest-xdist) beside the servers and tools they start,
# all inherit this, and on a 2-core machine more threads per process only oversubscribe the
# cores (idle OpenMP threads spin and take CPU from the other processes; measured, issue 16:
# half the CPU time on the torch-heavy test files). Set before anything imports torch.
os.environ.setdefault("OMP_NUM_THREADS", "1")
# no gRPC port unless a test asks for one (every app a test starts would bind 8001)
os.environ.setdefault("SSP_GRPC_PORT", "0")
# the repository's own scripts (tools/, e.g. tools.doc_answers) importable however pytest runs
_REPO = str(Path(__file__).resolve().parents[1])
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

from ssp.data.ethucy import data_dir  # noqa: E402


@pytest.fixture(autouse=True)
def _torch_threads_kept() -> Iterator[None]:
    """Each test leaves torch's thread count (of the test process) as it found it: ``ssp train``
    and ``ssp export`` run in-process (``ssp.cli.main``) set it (``--threads``, default 2), which
    made every later torch test of that process run on two threads (up to 50x slower on a
    loaded machine, issue 16)."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    yield
    if before is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The ETH/UCY directory (``SSP_DATA`` or ``../shared/datasets/ethucy``); fails if absent."""
    return data_dir(os.environ.get("SSP_DATA"))


# The longest test files (servers, browser, Prometheus, benchmarks, training; measured, issue
# 16), longest first. They run first: ``make test`` hands each of its two processes one file at
# a time (``--dist loadfile --no-loadscope-reorder``: in this order), so the run does not end
# with one process busy with a long file while the other has nothing left. Every other file
# keeps its place after them, in the usual order.
LONG_FILES = (
    "app/test_mixed_traffic.py", "app/test_worker_faults.py", "app/test_openapi_fuzz.py",
    "app/test_access_server.py", "app/test_grpc.py", "test_mixed_run.py",
    "app/test_batching_crowds.py",
    "app/test_added_latency.py", "app/test_demo.py", "app/test_hardening_server.py",
    "test_monitoring.py", "app/test_workers.py", "test_bench_contention.py", "app/test_client.py",
    "test_social_lstm.py", "app/test_server.py", "test_recipe.py", "test_cli_errors.py",
    "app/test_oip.py",
)
TESTS = Path(__file__).resolve().parent


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONG_FILES)}

    def key(item: pytest.Item) -> int:
        try:
            return rank.get(item.path.resolve().relative_to(TESTS).as_posix(), len(rank))
        except ValueError:  # a test outside tests/
            return len(rank)

    items.sort(key=key)  # stable: within a file, and among the other files, the order stays
