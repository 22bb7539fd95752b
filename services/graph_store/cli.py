"""`intap graph ...`: show and edit the stored task graph through the graph-store service over Zenoh."""

from __future__ import annotations

import argparse
import json
import time
import uuid
from typing import Any

from shared import keys
from shared.cli import CliError
from shared.service import RemoteError, call
from shared.session import add_zenoh_args, open_session
from shared.skills import DISPLAY_NAMES, SKILLS

#: attempts of one edit (same idempotency key) when no reply came
ATTEMPTS = 3


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("graph", help="show or edit the stored task graph")
    gsub = p.add_subparsers(dest="graph_command", metavar="ACTION", required=True,
                            parser_class=type(p))

    def action(name: str, help_text: str) -> argparse.ArgumentParser:
        a = gsub.add_parser(name, help=help_text)
        add_zenoh_args(a)
        a.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the store")
        return a

    a = action("show", "print the stored graph")
    a.add_argument("--json", action="store_true", help="print {rev, skills: [Skill]}")
    a.set_defaults(func=_show)
    a = action("relabel", "give a skill another label")
    a.add_argument("index", type=int)
    a.add_argument("label", help="skill id or display name, e.g. press or 'Peg-in-hole'")
    a.set_defaults(func=_edit, op="relabel")
    a = action("delete-from", "delete a skill and all after it")
    a.add_argument("index", type=int)
    a.set_defaults(func=_edit, op="delete_from")
    a = action("merge", "merge consecutive skills of the same label (RELOAD)")
    a.set_defaults(func=_edit, op="merge")
    a = action("clear", "delete the whole graph")
    a.set_defaults(func=_edit, op="clear")
    a = action("remove", "delete one skill")
    a.add_argument("index", type=int)
    a.set_defaults(func=_edit, op="remove")
    a = action("insert", "insert a skill (without recorded samples) at INDEX")
    a.add_argument("index", type=int)
    a.add_argument("label", help="skill id or display name")
    a.add_argument("--start", type=float, help="start time in s (default: where the previous skill ends)")
    a.add_argument("--end", type=float, help="end time in s (default: the start)")
    a.set_defaults(func=_edit, op="insert")
    for name, text in (("undo", "undo the last change"), ("redo", "redo the last undone change")):
        a = action(name, text)
        a.set_defaults(func=_edit, op=name)


def skill_id(text: str) -> str:
    """A skill id from an id or a display name (case and '_'/'-'/' ' insensitive)."""
    def norm(s: str) -> str:
        return s.lower().replace("-", "").replace("_", "").replace(" ", "")

    for sid in SKILLS:
        if norm(text) in (norm(sid), norm(DISPLAY_NAMES[sid])):
            return sid
    raise CliError(f"unknown skill {text!r}; expected one of: {', '.join(SKILLS)}")


def _request(args: argparse.Namespace) -> dict[str, Any]:
    req: dict[str, Any] = {"id": uuid.uuid4().hex}
    if args.op in ("relabel", "delete_from", "remove", "insert"):
        req["index"] = args.index
    if args.op == "relabel":
        req["label"] = skill_id(args.label)
    if args.op == "insert":
        req["skill"] = {"label": skill_id(args.label), "t_start": args.start, "t_end": args.end}
    return req


def _edit(args: argparse.Namespace) -> int:
    req = _request(args)
    with open_session(args) as s:
        for attempt in range(1, ATTEMPTS + 1):
            try:
                reply = call(s, keys.edit(args.op), req, timeout=args.timeout)
                break
            except RemoteError as e:
                if e.code not in ("no_reply", "timeout") or attempt == ATTEMPTS:
                    raise CliError(f"graph {args.op.replace('_', '-')}: {e.message}") from None
                time.sleep(0.2)
    print(f"graph rev {reply['rev']}" + ("" if reply.get("changed", True) else " (nothing changed)"))
    return 0


def format_table(graph: dict[str, Any]) -> str:
    """The graph as a readable table: index, label, start, end, duration, demo."""
    if not graph["skills"]:
        return f"the task graph is empty (rev {graph['rev']})"
    rows = [f"{'#':>3}  {'skill':<16} {'start s':>9} {'end s':>9} {'dur s':>7}  demo"]
    for s in graph["skills"]:
        rows.append(f"{s['index']:>3}  {DISPLAY_NAMES.get(s['label'], s['label']):<16} {s['t_start']:>9.2f} "
                    f"{s['t_end']:>9.2f} {s['t_end'] - s['t_start']:>7.2f}  {s['demo_id']}")
    rows.append(f"{len(graph['skills'])} skills, rev {graph['rev']}")
    return "\n".join(rows)


def _show(args: argparse.Namespace) -> int:
    with open_session(args) as s:
        try:
            graph = call(s, keys.GRAPH_CURRENT, {}, timeout=args.timeout)
        except RemoteError as e:
            raise CliError(f"graph show: {e.message}") from None
    print(json.dumps(graph, indent=2) if args.json else format_table(graph))
    return 0
