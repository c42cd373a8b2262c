"""``python -m app``: run uvicorn with the settings' host, port and workers.

``HOST``/``PORT`` (or ``SSP_HOST``/``SSP_PORT``) choose the address, as ``make serve`` does. With
``SSP_WORKERS`` > 1 set ``PROMETHEUS_MULTIPROC_DIR`` to an empty directory so /metrics adds up
all workers (it is created, under the system temp dir, when unset).
"""

from __future__ import annotations

import os
import tempfile

import uvicorn

from app.settings import Settings


def main() -> None:
    s = Settings()
    if s.workers > 1 and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="ssp-prom-")
    uvicorn.run("app.main:app", host=s.host, port=s.port, workers=s.workers,
                log_level=s.log_level.lower())


if __name__ == "__main__":
    main()
