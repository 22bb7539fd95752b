"""`intap`: the one parser of the command line, built from every part's commands, and `main`.

Each part's command module is imported here by name (they import little at the top: a command imports what
it runs when it runs); the services themselves are imported only by `cli.system`, when one is run.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from cli import system
from lab import active_cli, bench, dataset, demo, tool_eval
from services.executor import cli as executor_cli
from services.graph_store import cli as graph_store_cli
from services.graph_store.answers import load_examples
from services.gui import cli as gui_cli
from services.segmenter import cli as segmenter_cli
from services.tool_estimator import cli as tool_cli
from shared import recording_cli
from shared.cli import CliError, Parser, one_line


def build_parser() -> argparse.ArgumentParser:
    """Every command, in the order `intap --help` lists them."""
    parser = Parser(prog="intap", description="InTAP: teach robots by demonstration, as skills.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    system.add_commands(sub)
    bench.add_commands(sub)
    demo.add_commands(sub)
    recording_cli.add_commands(sub)
    dataset.add_commands(sub)
    segmenter_cli.add_commands(sub, read_answers=load_examples)
    active_cli.add_commands(sub)
    tool_cli.add_commands(sub, more=tool_eval.add_commands)
    graph_store_cli.add_commands(sub)
    executor_cli.add_commands(sub)
    gui_cli.add_commands(sub)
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


if __name__ == "__main__":  # `python -m cli.main`: run the one imported copy, so its CliError is caught
    from cli.main import main as _main

    sys.exit(_main())
