"""The ``crhil`` command line: one subcommand per user task.

Every fault a user can cause ends in one line on stderr and a documented
exit code (2: bad input; 3: a driver fault; 1: anything else crhil
detected), never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Callable, Sequence

from crhil.commands import COMMANDS, show_compile_progress
from crhil.errors import CrhilError

Handler = Callable[[argparse.Namespace], int]


# argparse's own pattern knows ``-3`` and ``-3.2`` but not ``-3.2e-22``, so a
# negative number in exponent notation (what ``--json`` prints) was taken
# for an option. This one knows every float spelling, ``-inf`` and ``-nan``
# included, so those reach the number check and get its message.
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line with exit code 2, and ``-1e-9`` is a number."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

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
    remove = show_compile_progress()
    try:
        from crhil.io_paths import check_cache_dir
        from crhil.model.compiled import cache_dir

        check_cache_dir(cache_dir())
        return handler(args)
    except CrhilError as exc:
        sys.stderr.write(f"crhil: error: {exc}\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("crhil: interrupted\n")
        return 130
    finally:
        remove()


if __name__ == "__main__":
    raise SystemExit(main())
