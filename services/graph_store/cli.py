"""`intap graph ...` and `intap ask`: show and edit the stored task graph, list and answer the active-learning
questions, through the graph-store service over Zenoh."""

from __future__ import annotations

import argparse
import json
import time
import uuid
from typing import Any

from services.graph_store import ask
from services.graph_store.questions import MERGE_OPTIONS
from shared import keys
from shared.cli import CliError
from shared.service import RemoteError, call
from shared.session import add_zenoh_args, open_session
from shared.skills import DISPLAY_NAMES, PARAMETERS, label_from_text, skill_index, skill_number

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
        if name not in ("show", "params"):
            a.add_argument("--rev", type=int, default=None, metavar="REV",
                           help="the graph's rev this edit is meant for (as `intap graph show` prints it): the "
                                "store refuses it (stale_rev) if the graph changed since")
        return a

    a = action("show", "print the stored graph")
    a.add_argument("--json", action="store_true", help="print {rev, skills: [Skill]}")
    a.set_defaults(func=_show)
    a = action("relabel", "give a skill another label")
    a.add_argument("index", type=_skill_number, metavar="N", help="the skill's number (from 1)")
    a.add_argument("label", help="skill id or display name, e.g. press or 'Peg-in-hole'")
    a.set_defaults(func=_edit, op="relabel")
    a = action("delete-from", "delete a skill and all after it")
    a.add_argument("index", type=_skill_number, metavar="N", help="the skill's number (from 1)")
    a.set_defaults(func=_edit, op="delete_from")
    a = action("merge", "merge consecutive skills of the same label (RELOAD)")
    a.set_defaults(func=_edit, op="merge")
    a = action("clear", "delete the whole graph")
    a.set_defaults(func=_edit, op="clear")
    a = action("remove", "delete one skill")
    a.add_argument("index", type=_skill_number, metavar="N", help="the skill's number (from 1)")
    a.set_defaults(func=_edit, op="remove")
    a = action("insert", "insert a skill (without recorded samples) as skill N")
    a.add_argument("index", type=_skill_number, metavar="N", help="the new skill's number (from 1)")
    a.add_argument("label", help="skill id or display name")
    a.add_argument("--start", type=float, help="start time in s (default: where the previous skill ends)")
    a.add_argument("--end", type=float, help="end time in s (default: the start)")
    a.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter it runs from (repeatable), e.g. target=0.4,0,0.3 or force=15; "
                        "`intap graph params` lists them")
    a.set_defaults(func=_edit, op="insert")
    a = action("set", "set a parameter of a skill (it replaces what was learned); VALUE none takes it away")
    a.add_argument("index", type=_skill_number, metavar="N", help="the skill's number (from 1)")
    a.add_argument("name", help="the parameter, e.g. target, force, direction, duration, depth, timeout")
    a.add_argument("value", help="a number, x,y,z (e.g. 0.4,0,0.3), or none")
    a.set_defaults(func=_edit, op="set")
    p_params = gsub.add_parser("params", help="the parameters each skill takes, with their units and ranges")
    p_params.set_defaults(func=_params)
    for name, text in (("undo", "undo the last change"), ("redo", "redo the last undone change")):
        a = action(name, text)
        a.set_defaults(func=_edit, op=name)

    a = sub.add_parser("ask", help="list the open questions of active learning, or answer one",
                       description="Without arguments: list the open questions. With ID CHOICE: answer one "
                                   "(ID: the id or a unique start of it; CHOICE: one of its options).")
    add_zenoh_args(a)
    a.add_argument("id", nargs="?", metavar="ID", help="the question to answer")
    a.add_argument("choice", nargs="?", metavar="CHOICE", help="merge / keep, or a skill id or display name")
    a.add_argument("--json", action="store_true", help="print {questions: [...]} or the answer's reply")
    a.add_argument("--wait", type=float, nargs="?", const=30.0, metavar="S",
                   help="list once a question is open, waiting up to S seconds (default 30)")
    a.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the store")
    a.set_defaults(func=_ask)


def skill_id(text: str) -> str:
    """A skill id from an id or a display name (shared.skills.label_from_text), as a CliError if unknown."""
    try:
        return label_from_text(text)
    except ValueError as e:
        raise CliError(str(e)) from None


def _skill_number(text: str) -> int:
    """A skill's number as people read it (from 1, as `intap graph show` prints it), as the 0-based index."""
    try:
        number = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a skill number") from None
    if number < 1:
        raise argparse.ArgumentTypeError(f"skills are numbered from 1 (as `intap graph show` prints them), "
                                         f"got {number}")
    return skill_index(number)


def _request(args: argparse.Namespace) -> dict[str, Any]:
    req: dict[str, Any] = {"id": uuid.uuid4().hex}
    if args.rev is not None:
        req["rev"] = args.rev
    if args.op in ("relabel", "delete_from", "remove", "insert", "set"):
        req["index"] = args.index
    if args.op == "relabel":
        req["label"] = skill_id(args.label)
    if args.op == "insert":
        req["skill"] = {"label": skill_id(args.label), "t_start": args.start, "t_end": args.end}
        if args.param:
            req["skill"]["params"] = dict(_param_pair(text) for text in args.param)
    if args.op == "set":
        req["name"], req["value"] = args.name, None if args.value.lower() == "none" else args.value
    return req


def _param_pair(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise CliError(f"graph insert: --param takes NAME=VALUE (e.g. force=15), got {text!r}")
    return name.strip(), value.strip()


def _params(args: argparse.Namespace) -> int:
    for label, params in PARAMETERS.items():
        print(f"{DISPLAY_NAMES[label]}:")
        for p in params.values():
            rng = "a direction" if p.direction else (f"{p.lo:g}..{p.hi:g} {p.unit}" if p.kind == "number"
                                                     else f"x,y,z each {p.lo:g}..{p.hi:g} {p.unit}")
            print(f"  {p.name:<10} {rng:<24} {p.text}")
    return 0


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
        rows.append(f"{skill_number(s['index']):>3}  {DISPLAY_NAMES.get(s['label'], s['label']):<16} "
                    f"{s['t_start']:>9.2f} {s['t_end']:>9.2f} {s['t_end'] - s['t_start']:>7.2f}  {s['demo_id']}")
        if s.get("params"):
            rows[-1] += "  " + " ".join(f"{k}={_shown(v)}" for k, v in s["params"].items())
    rows.append(f"{len(graph['skills'])} skills, rev {graph['rev']}")
    return "\n".join(rows)


def _shown(value: Any) -> str:
    return ",".join(f"{x:g}" for x in value) if isinstance(value, list) else f"{value:g}"


def _show(args: argparse.Namespace) -> int:
    with open_session(args) as s:
        try:
            graph = call(s, keys.GRAPH_CURRENT, {}, timeout=args.timeout)
        except RemoteError as e:
            raise CliError(f"graph show: {e.message}") from None
    print(json.dumps(graph, indent=2) if args.json else format_table(graph))
    return 0


def format_questions(questions: list[dict[str, Any]]) -> str:
    """The open questions as a table: short id, kind, skill index and label, options, the question."""
    if not questions:
        return "no open questions"
    rows = [f"{'id':<8}  {'kind':<5} {'skill':>5}  {'label':<12} {'options':<28} question"]
    for q in questions:
        options = " | ".join(f"{o} {q['scores'][o]:.2f}" if o in q["scores"] else o for o in q["options"])
        number = skill_number(q["skill_index"]) if q["skill_index"] >= 0 else "-"
        rows.append(f"{q['id'][:8]:<8}  {q['kind']:<5} {number:>5}  "
                    f"{DISPLAY_NAMES.get(q.get('label', ''), q.get('label', '')):<12} {options:<28} {q['text']}")
    rows.append(f"{len(questions)} open; answer with: intap ask ID CHOICE")
    return "\n".join(rows)


def _resolve(questions: list[dict[str, Any]], given: str) -> dict[str, Any] | None:
    """The open question whose id is `given` or starts with it (CliError if that is ambiguous)."""
    found = [q for q in questions if q["id"] == given] or [q for q in questions if q["id"].startswith(given)]
    if len(found) > 1:
        raise CliError(f"ask: {given!r} fits {len(found)} questions; give more of the id")
    return found[0] if found else None


def _choice(question: dict[str, Any] | None, text: str) -> str:
    """The option meant by `text`: merge/keep as given, a label question's skill by id or display name."""
    if question is None or tuple(question["options"]) == MERGE_OPTIONS or text in question["options"]:
        return text
    try:
        return skill_id(text)
    except CliError:
        raise CliError(f"ask: {text!r} is not an option; options: {', '.join(question['options'])}") from None


def _ask(args: argparse.Namespace) -> int:
    if args.id is not None and args.choice is None:
        raise CliError("ask: give the CHOICE too (intap ask ID CHOICE), or no ID to list the questions")
    if args.id is not None and args.wait is not None:
        raise CliError("ask: --wait lists questions; it does not go with ID CHOICE")
    with open_session(args) as s:
        try:
            if args.id is None:
                if args.wait is not None:
                    try:
                        ask.wait_question(s, timeout=args.wait)
                    except TimeoutError as e:
                        raise CliError(f"ask: {e}") from None
                questions = ask.open_questions(s, timeout=args.timeout)
                print(json.dumps({"questions": questions}, indent=2) if args.json else format_questions(questions))
                return 0
            question = _resolve(ask.open_questions(s, timeout=args.timeout), args.id)
            reply = ask.answer(s, question["id"] if question else args.id, _choice(question, args.choice),
                               timeout=args.timeout)
        except RemoteError as e:
            raise CliError(f"ask: {e.message}") from None
    if args.json:
        print(json.dumps(reply, indent=2))
    else:
        q = reply["question"]
        print(f"question {q['id'][:8]} answered {q.get('choice')!r}; graph rev {reply['rev']}"
              + ("" if reply.get("changed") else " (graph unchanged)"))
    return 0
