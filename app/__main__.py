"""``python -m app``: run uvicorn with the settings' host, port, workers and timeouts (``make
serve``, the Docker image).

``HOST``/``PORT`` (or ``SSP_HOST``/``SSP_PORT``) choose the address. The request-header timeout
(``SSP_HEADER_TIMEOUT_S``, :mod:`app.server`) and the graceful-shutdown timeout
(``SSP_SHUTDOWN_TIMEOUT_S``) are server options: they apply when the service is started this way.
``PROMETHEUS_MULTIPROC_DIR`` (``Settings.prometheus_multiproc_dir``), when set, is created if
missing and emptied of the ``*.db`` files a previous run left there, before any worker starts;
with ``SSP_WORKERS`` > 1 and no directory set one is created under the system temp dir. The
workers inherit it through the environment (prometheus-client reads it when it is imported), so
``/metrics`` on any worker adds up all of them. This process imports neither ``app.main`` nor
prometheus-client: a metric created here would be a live process of its own in the directory.
``SSP_MALLOC_ARENA_MAX`` (2) caps glibc's malloc arenas in this process and its workers: with
glibc's default (8 per core) the request threads' arenas kept growing the resident memory of
a long mixed run (docs/operations.md, the soak).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import tempfile
from pathlib import Path

import uvicorn

from app.server import uvicorn_options
from app.settings import Settings

log = logging.getLogger("app.launch")

M_ARENA_MAX = -8  # glibc's mallopt parameter number (malloc.h)


def prepare_multiprocess_dir(path: Path) -> int:
    """Create ``path`` if needed and remove the ``*.db`` files left in it (stale samples of
    processes of an earlier run); returns how many were removed."""
    path.mkdir(parents=True, exist_ok=True)
    stale = list(path.glob("*.db"))
    for f in stale:
        f.unlink(missing_ok=True)
    return len(stale)


def limit_malloc_arenas(n: int) -> bool:
    """At most ``n`` glibc malloc arenas in this process (``mallopt(M_ARENA_MAX)``, before any
    thread exists) and in the workers it starts (``MALLOC_ARENA_MAX``, read by glibc when they
    start); 0 or a libc without mallopt: unchanged. True when this process was set."""
    if n <= 0:
        return False
    os.environ.setdefault("MALLOC_ARENA_MAX", str(n))
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_ARENA_MAX, n))
    except (OSError, AttributeError):
        return False


def main() -> None:
    s = Settings()
    limit_malloc_arenas(s.malloc_arena_max)
    mp_dir = s.prometheus_multiproc_dir
    if mp_dir is None and s.workers > 1:
        mp_dir = Path(tempfile.mkdtemp(prefix="ssp-prom-"))
    if mp_dir is not None:
        removed = prepare_multiprocess_dir(mp_dir)
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(mp_dir)  # for the workers
        logging.basicConfig(level=s.log_level.upper())
        log.info("multiprocess metrics in %s (%d stale files removed)", mp_dir, removed)
    uvicorn.run("app.main:app", **uvicorn_options(s))


if __name__ == "__main__":
    main()
