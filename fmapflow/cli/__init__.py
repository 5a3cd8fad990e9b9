"""The ``fmapflow`` command line: thin wrappers around the Python API.

Every subcommand parses its options, calls one library function and logs what it did.
Run ``fmapflow <command> --help`` for the options of each command.

Modules: :mod:`~fmapflow.cli.parser` (the options of every command) and
:mod:`~fmapflow.cli.commands` (what each does)."""

from __future__ import annotations

import os
import sys

from ..errors import FmapflowError
from ..log import configure, get_logger
from .parser import build_parser

__all__ = ["build_parser", "main"]

log = get_logger("fmapflow.cli")


def _stdout_closed() -> int:
    """The reader of stdout went away (``fmapflow status --json | head -1``): stop quietly,
    as Unix tools do, with exit status 141 (128 + SIGPIPE)."""
    try:  # the interpreter flushes stdout at exit: into /dev/null, not the closed pipe
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is no file (replaced in-process): nothing to do
        pass
    return 141


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    quiet = args.quiet or getattr(args, "quiet_after", False)
    configure(-1 if quiet else args.verbose + getattr(args, "verbose_after", 0))
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not as a traceback at exit
        return code
    except BrokenPipeError:
        return _stdout_closed()
    except FmapflowError as exc:
        log.error("%s", exc)
        return 1
    except KeyboardInterrupt:
        log.error("interrupted")
        return 130
