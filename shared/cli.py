"""What every part's commands of the `intap` command line share (the command line itself is `cli.main`).

Each part that has commands exposes `add_commands(subparsers)` in its `cli` module; every command sets
`func(args) -> int`. Errors a user can cause raise `CliError` (or ValueError/OSError from input checks)
and end as one clear line on stderr with a non-zero exit code, never a traceback. `Parser` is the
argparse parser of every (sub)command: its errors are one line, not argparse's usage dump.
"""

from __future__ import annotations

import argparse


class CliError(Exception):
    """A user-facing failure: printed as `intap: <message>` with exit code 2 (or `code`)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def one_line(text: str) -> str:
    """`text` with its control characters (newlines of an argument or a file name...) shown escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage dump
        raise CliError(one_line(f"{self.prog}: {message} (see --help)"))

