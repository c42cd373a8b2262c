"""The ``ssp`` console command: one argparse subcommand per module.

Each entry of :data:`SUBCOMMANDS` names a module exposing ``add_parser(subparsers)``, which
registers its subcommand and sets ``func`` (``func(args) -> int`` exit code) as a default.
Modules are imported lazily: ``ssp NAME ...`` imports only NAME's module (so ``ssp eval`` never
pays for, or breaks on, the others); ``ssp --help`` imports all of them and leaves out those that
do not exist yet. To add a subcommand, append ``(name, module)`` here.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from types import ModuleType

from ssp.core.errors import UserError

log = logging.getLogger("ssp.cli")

SUBCOMMANDS: list[tuple[str, str]] = [
    ("eval", "ssp.commands.eval"),
    ("train", "ssp.commands.train"),
    ("export", "ssp.commands.export"),
    ("scene", "ssp.data.scene_def"),
]

#: Exit code of a command that failed on its inputs (as argparse's own usage errors).
EXIT_USAGE = 2


class Parser(argparse.ArgumentParser):
    """argparse with the command's one error convention: a usage mistake of any subcommand
    prints one ``ssp: error: ...`` line (naming the subcommand and where its help is) and exits
    with :data:`EXIT_USAGE`, as the errors :func:`main` catches do."""

    def error(self, message: str) -> None:  # type: ignore[override]
        where = self.prog.removeprefix("ssp").strip()
        text = f"{where}: {message}" if where else message
        self.exit(EXIT_USAGE, f"ssp: error: {' '.join(text.split())} (see `{self.prog} "
                              "--help`)\n")


def error_line(exc: BaseException) -> str:
    """The one-line message :func:`main` prints for ``exc`` (file errors name the path)."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        msg = str(exc.args[-1]) if len(exc.args) == 1 else f"{exc.strerror}: {exc.filename}"
    else:
        msg = str(exc) or type(exc).__name__
    return "ssp: error: " + " ".join(msg.split())


def _import(module: str, required: bool) -> ModuleType | None:
    """Import a subcommand module; a module that does not exist is skipped unless required."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        if required:
            raise
        if isinstance(e, ModuleNotFoundError) and e.name == module:
            log.debug("subcommand module %s not available", module)
        else:
            log.warning("subcommand module %s failed to import: %s", module, e)
        return None


def _requested(argv: Sequence[str]) -> str | None:
    """The subcommand named on the command line (first non-option argument), if known."""
    names = {n for n, _ in SUBCOMMANDS}
    for a in argv:
        if not a.startswith("-"):
            return a if a in names else None
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The ``ssp`` parser with the subcommand(s) needed to parse ``argv``."""
    parser = Parser(prog="ssp", description="SSP single-shot trajectory "
                                     "prediction: evaluation, training, export")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    wanted = _requested(argv)
    for name, module in SUBCOMMANDS:
        if wanted is not None and name != wanted:
            continue
        mod = _import(module, required=wanted is not None)
        if mod is not None:
            mod.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``ssp`` command; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    args.argv = list(argv)  # the command line, recorded by `ssp train` in checkpoints
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)
    try:
        return int(args.func(args) or 0)
    except (OSError, UserError) as e:  # missing data, model store, checkpoint, scene files
        log.debug("command failed", exc_info=True)
        print(error_line(e), file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
