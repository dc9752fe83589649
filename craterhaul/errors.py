"""Errors that are the user's to fix: the CLI prints their one-line message and exits 2."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn


class UserError(Exception):
    """Bad input (a file, a flag, a command): the message names the field and the value."""


def one_line(text: str) -> str:
    """`text` on one line: a value holding a newline or another control character is shown escaped."""
    return "".join(c if c.isprintable() or c == " " else repr(c)[1:-1] for c in text)


def one_line_errors(parser: argparse.ArgumentParser, command: str) -> None:
    """Make `parser` (and every subparser under it) report a bad flag as argparse does, in one line on stderr
    without the usage text (`craterhaul CMD: argument --seed: invalid int value: 'x'`), and exit 2."""

    def error(message: str) -> NoReturn:
        name = f"craterhaul {command}" if command else "craterhaul"
        print(f"{name}: {one_line(message)} (see {name} --help)", file=sys.stderr)
        sys.exit(2)

    parser.error = error  # type: ignore[method-assign]
    for action in parser._actions:  # noqa: SLF001 - argparse keeps its subparsers only there
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for subparser in set(action.choices.values()):
                one_line_errors(subparser, command)
