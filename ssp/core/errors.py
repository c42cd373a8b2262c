"""Errors the library raises for the user's own mistakes (no traceback at the command line)."""

from __future__ import annotations


class UserError(Exception):
    """A mistake in what the user asked for (a refused overwrite, a malformed input file):
    reported by :func:`ssp.cli.main` as one ``ssp: error: ...`` line, exit code 2, no traceback."""
