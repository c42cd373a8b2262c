"""``python -m app``: run uvicorn with the settings' host, port, workers and timeouts.

``HOST``/``PORT`` (or ``SSP_HOST``/``SSP_PORT``) choose the address, as ``make serve`` does. With
``SSP_WORKERS`` > 1 set ``PROMETHEUS_MULTIPROC_DIR`` to an empty directory so /metrics adds up
all workers (it is created, under the system temp dir, when unset). The request-header timeout
(``SSP_HEADER_TIMEOUT_S``, :mod:`app.server`) and the graceful-shutdown timeout
(``SSP_SHUTDOWN_TIMEOUT_S``) are server options: they apply when the service is started this way.
"""

from __future__ import annotations

import os
import tempfile

import uvicorn

from app.server import uvicorn_options
from app.settings import Settings


def main() -> None:
    s = Settings()
    if s.workers > 1 and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="ssp-prom-")
    uvicorn.run("app.main:app", **uvicorn_options(s))


if __name__ == "__main__":
    main()
