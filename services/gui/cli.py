"""`intap study export`: the study mode's results (`study.py`) as CSV, from the results file the gui service
appends to (no service needs to run)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.gui import study
from shared.cli import CliError


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="the study mode's results (the page's /study)")
    ssub = p.add_subparsers(dest="study_command", metavar="ACTION", required=True, parser_class=type(p))
    e = ssub.add_parser("export", help="write the results as CSV: one row per participant and measure")
    e.add_argument("--out", type=Path, help="the CSV file to write (default: print to stdout)")
    e.add_argument("--study-file", type=Path, default=None,
                   help="the results file of `intap gui` (default $INTAP_DATA/study.jsonl)")
    e.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    log = study.StudyLog(args.study_file or study.default_path())
    if not log.path.exists():
        raise CliError(f"there are no study results at {log.path}: nothing was saved on the page's /study yet, "
                       "or `intap gui` keeps them elsewhere (--study-file)")
    submissions = log.read()
    text = study.export_csv(submissions)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
        rows = text.count("\n") - 1
        print(f"intap: {rows} rows of {len(submissions)} saved forms written to {args.out}"
              + (f" ({log.unreadable} unreadable lines of {log.path} skipped)" if log.unreadable else ""),
              file=sys.stderr)
    return 0
