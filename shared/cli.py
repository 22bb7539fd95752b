"""The `intap` command line (ARCHITECTURE.md section 6): one parser, commands contributed by each part.

Each part that has commands exposes `add_commands(subparsers)` in its `cli` module; every command sets
`func(args) -> int`. Errors a user can cause raise `CliError` (or ValueError/OSError from input checks)
and end as one clear line on stderr with a non-zero exit code, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

#: modules that contribute commands, in the order they appear in `intap --help`
COMMAND_MODULES: tuple[str, ...] = (
    "shared.cli_main",
    "shared.bench",
    "shared.demo",
    "services.sensor_sim.cli",
    "shared.recording_cli",
    "services.segmenter.cli",
    "services.segmenter.tool_cli",
    "services.graph_store.cli",
    "services.executor.cli",
    "services.viewer.cli",
    "services.gui.cli",
)


class CliError(Exception):
    """A user-facing failure: printed as `intap: <message>` with exit code 2 (or `code`)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def one_line(text: str) -> str:
    """`text` with its control characters (newlines of an argument or a file name...) shown escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage dump
        raise CliError(one_line(f"{self.prog}: {message} (see --help)"))


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="intap", description="InTAP: teach robots by demonstration, as skills.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # that part is not built yet
                continue
            raise
        module.add_commands(sub)
    return parser


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse a command line; a command that sets `takes_rest` gets what follows it in `args.rest`.

    (The service commands parse their own flags once their module is imported, so `intap --help` and
    every other command never import what they do not run.)
    """
    args, rest = parser.parse_known_args(argv)
    if rest and not getattr(args, "takes_rest", False):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args.rest = rest
    return args


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parse(parser, argv)
        logging.basicConfig(
            level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
            format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        )
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except CliError as e:
        text = str(e)  # a parser's own message starts with its program name ("intap graph: ...")
        print(one_line(text if text.startswith("intap") else f"intap: {text}"), file=sys.stderr)
        return e.code
    except (ValueError, OSError) as e:
        print(one_line(f"intap: {e}"), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("intap: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # `python -m shared.cli`: run the one imported copy, so its CliError is caught
    from shared.cli import main as _main

    sys.exit(_main())
