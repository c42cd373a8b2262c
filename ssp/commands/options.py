"""Options several subcommands share, with the environment variables that set their defaults.

These defaults are the only place outside ``app.settings.Settings`` where the project reads the
environment (docs/architecture.md):

* ``SSP_DATA``: the ETH/UCY directory (``--data``; unset: ``../shared/datasets/ethucy`` next to
  the checkout, :data:`ssp.data.ethucy.DEFAULT_DATA_DIR`).
* ``SSP_THREADS``: torch's intra-op threads of ``ssp train`` (``--threads``; unset: 2).
"""

from __future__ import annotations

import argparse
import os

DEFAULT_THREADS = 2


def add_data_argument(p: argparse.ArgumentParser, what: str = "") -> None:
    """``--data DIR``, default ``$SSP_DATA`` (None: the library's default directory); ``what``
    says what is read from it."""
    p.add_argument("--data", default=os.environ.get("SSP_DATA") or None,
                   help=f"ETH/UCY directory{' of ' + what if what else ''} (default: "
                        "$SSP_DATA, else ../shared/datasets/ethucy)")


def add_threads_argument(p: argparse.ArgumentParser) -> None:
    """``--threads N``, default ``$SSP_THREADS`` or 2."""
    p.add_argument("--threads", type=int,
                   default=int(os.environ.get("SSP_THREADS") or DEFAULT_THREADS),
                   help="torch intra-op threads (default: $SSP_THREADS, else 2)")
