"""Helpers shared by the command-line tools: the parser, one-line errors, logging, index lists."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from .errors import MganError, UsageError


class ArgParser(argparse.ArgumentParser):
    """The parser of every tool: a usage error raises :class:`UsageError` (an ``MganError``)
    instead of printing the usage, so that it is reported as one line ``prog: error: ...`` with
    exit status 2 (by :func:`run_cli` or :func:`parse_cli`). Sub-parsers are of this class too."""

    def error(self, message):
        raise UsageError(message)


def split_command(argv: Sequence[str], commands: Sequence[str],
                  default: str) -> tuple[str, list[str]]:
    """``(command, its arguments)`` of a tool with a default command and named sub-commands.

    The first argument picks a sub-command when it is one of ``commands`` or ``default``;
    anything else is the default command's first argument. Naming the default command is the
    explicit form that reaches a path spelled like a sub-command (``prog DEFAULT sample``).
    """
    argv = list(argv)
    if argv and (argv[0] == default or argv[0] in commands):
        return argv[0], argv[1:]
    return default, argv


def parse_cli(prog: str, parser: argparse.ArgumentParser,
              argv: Sequence[str] | None) -> argparse.Namespace | int:
    """``parser.parse_args(argv)``, or the exit status where there is nothing to run: 2 after a
    usage error printed as one line ``prog: error: ...``, 0 after ``--help``."""
    try:
        return parser.parse_args(argv)
    except UsageError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help, --version
        return int(e.code or 0)


def run_cli(prog: str, body: Callable[[], int | None]) -> int:
    """Run a CLI body; user errors become one line on stderr and exit status 2.

    ``MganError`` (bad input), ``OSError`` (disk, permissions) and ``KeyboardInterrupt``
    never show a traceback; anything else is a bug and keeps its traceback.
    """
    try:
        return int(body() or 0)
    except MganError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"{prog}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def progress_bar(total: int, desc: str, *, quiet: bool = False, initial: int = 0,
                 unit: str = "it"):
    """A tqdm bar on stderr, shown only on a terminal (and not with ``quiet``)."""
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=False,
                dynamic_ncols=True, file=sys.stderr, disable=quiet or not sys.stderr.isatty())


def setup_logging(verbose: int = 0, quiet: bool = False) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(message)s", stream=sys.stderr, force=True)


def parse_index_list(text: str, what: str = "index list") -> list[int]:
    """Parse ``"0-6"``, ``"7,8"`` or ``"0-2,5"`` into a list of ints (order kept)."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                a, b = part.split("-", 1) if part[0] != "-" else (part, "")
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise MganError(f"{what}: expected numbers and ranges like '0-6,8', found "
                            f"{text!r}") from None
    if not out:
        raise MganError(f"{what}: empty")
    return out
