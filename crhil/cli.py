"""The ``crhil`` command line: one subcommand per user task.

Every fault a user can cause ends in one line on stderr and a documented
exit code (2: bad input; 3: a driver fault; 1: anything else crhil
detected), never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from crhil.commands import COMMANDS
from crhil.errors import CrhilError

Handler = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"crhil: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from crhil import __version__

    parser = _Parser(prog="crhil", description="Hardware-in-the-loop control of tendon-driven continuum robots.")
    parser.add_argument("--version", action="version", version=f"crhil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except CrhilError as exc:
        sys.stderr.write(f"crhil: error: {exc}\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("crhil: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
