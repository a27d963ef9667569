"""Helpers shared by the command-line tools: the parser, one-line errors, logging, index lists."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from .errors import MganError, UsageError

HELP_OPTIONS = ("-h", "--help")


class ParserError(UsageError):
    """A usage error, found by the parser of ``prog`` (a tool, or a tool's sub-command)."""

    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog


class ArgParser(argparse.ArgumentParser):
    """The parser of every tool and of every sub-command.

    A usage error (unknown option, missing argument, bad value) raises :class:`ParserError`,
    which :func:`parse_cli` prints as one line ``PROG: error: MESSAGE`` (exit status 2), PROG
    being the ``prog`` of the parser that found it: the tool (``mgan-fit``), or the tool and
    the sub-command (``mgan-render sample``). The default command of a tool is named by the
    tool alone (its sub-parser's ``prog`` is the tool's).

    A tool with sub-commands adds them with :meth:`add_subparsers`, which may name a default
    command: argv whose first item is neither a sub-command name nor ``-h``/``--help`` is
    parsed as that command's arguments (``mgan-render SOURCE ...`` is ``mgan-render render
    SOURCE ...``). The sub-command chosen is ``args.command``.
    """

    commands = None             # the sub-parsers action, once add_subparsers is called
    default_command = None      # the command run when argv does not start with a command name

    def error(self, message):
        raise ParserError(self.prog, message)

    def add_subparsers(self, *, default: str | None = None, **kwargs):
        """Sub-commands of this tool, parsed by :class:`ArgParser` too, chosen into
        ``args.command``; ``default``: the command run when none is named (see the class)."""
        kwargs.setdefault("parser_class", ArgParser)
        kwargs.setdefault("dest", "command")
        kwargs.setdefault("required", True)
        kwargs.setdefault("prog", self.prog)     # sub-commands are "PROG NAME"
        self.commands = super().add_subparsers(**kwargs)
        self.default_command = default
        return self.commands

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        if self.default_command is not None and not (
                args and (args[0] in self.commands.choices or args[0] in HELP_OPTIONS)):
            args = [self.default_command, *args]
        return super().parse_known_args(args, namespace)

    def parse_args(self, args=None, namespace=None):
        # argparse reports the arguments a sub-command does not know from the tool's parser:
        # report them from the sub-command's, as every other error of that command
        args, extra = self.parse_known_args(args, namespace)
        if extra:
            self.command_parser(args).error(f"unrecognized arguments: {' '.join(extra)}")
        return args

    def command_parser(self, args: argparse.Namespace) -> ArgParser:
        """The parser of the (sub-)command that ``args`` were parsed for."""
        if self.commands is None:
            return self
        return self.commands.choices[getattr(args, self.commands.dest)].command_parser(args)

    def format_help(self) -> str:
        text = super().format_help()
        if self.default_command is None:
            return text
        default = self.commands.choices[self.default_command]
        return (f"{text}\nthe default command, {self.default_command}, runs when the first "
                f"argument is not a command name\n('{self.prog} {self.default_command} --help' "
                f"lists its options):\n{default.format_usage()}")


def parse_cli(parser: ArgParser, argv: Sequence[str] | None) -> argparse.Namespace | int:
    """``parser.parse_args(argv)``, or the exit status where there is nothing to run: 2 after a
    usage error, printed as one line ``PROG: error: MESSAGE`` on stderr (see
    :class:`ArgParser`), 0 after ``--help``."""
    try:
        return parser.parse_args(argv)
    except ParserError as e:
        print(f"{e.prog}: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)


def pop_command(parser: ArgParser, args: argparse.Namespace) -> tuple[str, str]:
    """``(name, prog)`` of the sub-command ``args`` were parsed for, taken out of ``args`` (so
    that ``vars(args)`` holds the command's own options); ``prog`` is the name its errors are
    reported under."""
    prog = parser.command_parser(args).prog
    return vars(args).pop(parser.commands.dest), prog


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
    # tqdm takes ~0.06 s to import: only where a bar is made, not at every tool's start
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
