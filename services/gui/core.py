"""Pure logic of the tablet page: the view of the task graph, the page's commands, errors in words, access.

Nothing here touches Zenoh, sockets or threads, so the tests run it directly:

- `GuiState` folds the stored graph (`graph/current`), the running demonstration (`graph/preliminary`,
  `graph/final`), `teach/state`, `executor/status` and the open questions (`graph/questions`, active
  learning) into the one snapshot the page draws: a row of nodes with names a person understands, each with
  its stage colour (thesis section 4.1, fig. 4.3; red while executed, section 4.2), and each question with
  the node it concerns and its choices.
- `read_question` checks one question message (`graph/questions`) for what the page needs of it.
- `parse_command` checks one websocket message from the page and returns a `Command` or raises
  `CommandError` with what is wrong.
- `say` turns an error code of another service into a sentence for a shop-floor worker.
- `check_host`, `check_origin`, `check_token` decide whether a websocket connection is allowed.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
from dataclasses import dataclass, field
from typing import Any

from services.gui import study
from shared import schema
from shared import skills as sk

#: longest websocket message the page may send
MAX_MESSAGE_BYTES = 16 * 1024
#: longest idempotency key (the graph store's limit)
MAX_ID_LEN = schema.MAX_KEY_LEN
#: the services the page reports on, with the words it uses for them
SERVICE_NAMES: dict[str, str] = {
    "graph-store": "task store",
    "segmenter": "skill recognition",
    "executor": "robot program runner",
    "sim": "simulated cell",
}
EXECUTOR_STATES = ("idle", "learning", "running", "waiting", "done", "error")
#: the executor's states while a run is under way (learning its skills, then moving the robot, or holding it
#: softly for the person in a User Interaction hand-over)
ACTIVE_STATES = ("learning", "running", "waiting")
#: most warnings of one run kept (the executor sends up to 32 per message)
MAX_RUN_WARNINGS = 32
#: what the page says when the executor vanished in the middle of a run (it cannot say so itself)
EXECUTOR_LOST = ("The robot program runner is gone (its process stopped or lost the network) in the middle "
                 "of the run. Make sure the robot stands still, then start the runner again (intap executor).")
QUESTION_KINDS = ("label", "merge")
QUESTION_STATES = ("open", "answered", "withdrawn")
#: the choices of a merge question, as the page words them
MERGE_CHOICES: dict[str, str] = {"merge": "Merge", "keep": "Keep"}
#: longest answer choice (a skill id, "merge" or "keep")
MAX_CHOICE_LEN = 64
#: ids of closed questions remembered, so a late copy of an open one does not bring it back
CLOSED_MEMORY = 1000


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def page_config() -> dict[str, Any]:
    """What the page needs to know of the vocabulary: skills in order, names, skill and stage colours."""
    return {
        "skills": list(sk.SKILLS),
        "names": {s: sk.DISPLAY_NAMES[s] for s in sk.SKILLS},
        "colours": {s: _hex(sk.COLOURS[s]) for s in sk.SKILLS},
        "status_colours": {s: _hex(c) for s, c in sk.STATUS_COLOURS.items()},
        "contact_skills": list(sk.CONTACT_SKILLS),
        "execution": {s: sk.EXECUTION[s] for s in sk.SKILLS},  # what the robot does for each: a relabel warns
        "services": SERVICE_NAMES,
        # the parameters of each skill (issue 21): the page's panel; the store checks what is set
        "parameters": {s: [{"name": p.name, "kind": p.kind, "unit": p.unit, "lo": p.lo, "hi": p.hi, "text": p.text,
                            "direction": p.direction} for p in sk.PARAMETERS[s].values()] for s in sk.SKILLS},
        "study": study.page_config(),  # the study mode's instruments (thesis chapter 5)
    }


# ---- questions (active learning) ----------------------------------------------------------------------------
def read_question(msg: Any) -> dict[str, Any]:
    """The fields of a `graph/questions` message the page uses, checked; ValueError says what is wrong."""
    if not isinstance(msg, dict):
        raise ValueError(f"a question must be a map, got {type(msg).__name__}")
    q = {}
    words = {str: "a string", int: "an integer", list: "a list", dict: "a map"}
    for name, kind in (("id", str), ("kind", str), ("skill_index", int), ("skill_id", str), ("demo_id", str),
                       ("options", list), ("scores", dict), ("state", str), ("text", str)):
        v = msg.get(name, "" if name == "text" else None)
        if not isinstance(v, kind) or isinstance(v, bool):
            raise ValueError(f"question {msg.get('id')!r}: '{name}' must be {words[kind]}, got {v!r}")
        q[name] = v
    if not 0 < len(q["id"]) <= MAX_ID_LEN:
        raise ValueError(f"question id must have 1..{MAX_ID_LEN} characters, got {q['id']!r}")
    if q["kind"] not in QUESTION_KINDS or q["state"] not in QUESTION_STATES:
        raise ValueError(f"question {q['id']!r}: kind {q['kind']!r} / state {q['state']!r} unknown")
    allowed = sk.SKILLS if q["kind"] == "label" else tuple(MERGE_CHOICES)
    if not q["options"] or any(o not in allowed for o in q["options"]):
        raise ValueError(f"question {q['id']!r}: options {q['options']!r} must be some of {', '.join(allowed)}")
    q["scores"] = {o: float(v) for o, v in q["scores"].items()
                   if o in q["options"] and isinstance(v, int | float) and not isinstance(v, bool)}
    return q


def _question_text(q: dict[str, Any], node: dict[str, Any] | None) -> str:
    """A label question in the page's own short words (its buttons carry the scores); a merge question in the
    asker's words, which say what it would be merged into."""
    if q["kind"] == "label":
        return "Is this " + " or ".join(sk.DISPLAY_NAMES[o] for o in q["options"]) + "?"
    if q["text"]:
        return q["text"]
    return f"Was this short {node['name'] if node else 'skill'} meant?"


def choice_name(kind: str, choice: str) -> str:
    """An answer as the page words it: a skill's display name, or Merge / Keep."""
    return sk.DISPLAY_NAMES[choice] if kind == "label" else MERGE_CHOICES[choice]


def _choice_view(q: dict[str, Any], choice: str) -> dict[str, Any]:
    return {"choice": choice, "name": choice_name(q["kind"], choice), "score": q["scores"].get(choice)}


# ---- the view --------------------------------------------------------------------------------------------
@dataclass
class GuiState:
    """Everything the page shows, updated from the services' messages (handlers return True on a change)."""

    stored: list[dict[str, Any]] = field(default_factory=list)  # the Skill maps of graph/current
    rev: int | None = None  # the stored graph's revision, None until it is known
    preliminary: dict[str, Any] | None = None  # {demo_id, rev, skills, final} of the running demonstration
    recording: bool = False
    demo_id: str = ""
    executor: dict[str, Any] = field(default_factory=lambda: {"state": "idle", "skill_index": -1})
    #: {scenario, seed[, forceful_setdown]} while the simulated person demonstrates
    teaching: dict[str, Any] | None = None
    services: dict[str, bool] = field(default_factory=lambda: dict.fromkeys(SERVICE_NAMES, False))
    scenarios: list[dict[str, str]] = field(default_factory=list)  # [{name, description}] in simulation
    questions: dict[str, dict[str, Any]] = field(default_factory=dict)  # the open questions by id
    #: {demo_id, warnings} of the last finished demonstration whose segmentation worked around something (a
    #: bridged gap, a stream that stopped: graph/final `warnings`), shown until the next one is taught
    demo_warnings: dict[str, Any] | None = None
    #: what the current or last run does differently from what was taught (executor/status `warnings`, e.g. a
    #: force clamped to a limit), in words; kept after the run ends, until the next run starts
    run_warnings: list[str] = field(default_factory=list)
    _closed: dict[str, None] = field(default_factory=dict, repr=False)  # answered ids, oldest first

    def _stored_demos(self) -> set[str]:
        return {s["demo_id"] for s in self.stored}

    def on_current(self, msg: dict[str, Any]) -> bool:
        """The stored graph; an older revision than the one shown is ignored."""
        if self.rev is not None and msg["rev"] < self.rev:
            return False
        changed = msg["rev"] != self.rev or msg["skills"] != self.stored
        self.rev, self.stored = msg["rev"], list(msg["skills"])
        if self.preliminary is not None and self.preliminary["demo_id"] in self._stored_demos():
            self.preliminary = None  # the demonstration is in the store now: show it from there
            changed = True
        return changed

    def on_preliminary(self, msg: dict[str, Any]) -> bool:
        """The skills of the running demonstration so far; stale or already stored ones are ignored."""
        demo = msg["demo_id"]
        p = self.preliminary
        if demo in self._stored_demos():
            return False
        if p is not None and p["demo_id"] == demo and (p["final"] or msg["rev"] <= p["rev"]):
            return False
        self.preliminary = {"demo_id": demo, "rev": msg["rev"], "skills": list(msg["skills"]), "final": False}
        return True

    def on_final(self, msg: dict[str, Any]) -> bool:
        """The demonstration's final skills, shown until the store has appended them (and its warnings until
        the next demonstration)."""
        demo = msg["demo_id"]
        warned = self._warn(demo, list(msg.get("warnings", [])))
        if demo in self._stored_demos() or not msg["skills"]:
            changed = self.preliminary is not None and self.preliminary["demo_id"] == demo
            if changed:
                self.preliminary = None
            return changed or warned
        rev = self.preliminary["rev"] if self.preliminary and self.preliminary["demo_id"] == demo else 0
        self.preliminary = {"demo_id": demo, "rev": rev, "skills": list(msg["skills"]), "final": True}
        return True

    def _warn(self, demo: str, warnings: list[str]) -> bool:
        new = {"demo_id": demo, "warnings": warnings} if warnings else None
        if new is None and (self.demo_warnings is None or self.demo_warnings["demo_id"] != demo):
            return False
        changed = new != self.demo_warnings
        self.demo_warnings = new
        return changed

    def on_teach_state(self, msg: dict[str, Any]) -> bool:
        changed = (msg["recording"], msg["demo_id"]) != (self.recording, self.demo_id)
        self.recording, self.demo_id = msg["recording"], msg["demo_id"]
        if self.recording and self.demo_warnings is not None and self.demo_warnings["demo_id"] != self.demo_id:
            self.demo_warnings, changed = None, True  # a new demonstration: the last one's warnings go
        return changed

    def on_executor(self, msg: dict[str, Any]) -> bool:
        """The executor's state; the warnings of a run gather from its messages until the next run starts."""
        new = {"state": msg["state"], "skill_index": msg.get("skill_index", -1),
               "label": msg.get("label", ""), "message": msg.get("message", "")}
        starts = new["state"] in ACTIVE_STATES and self.executor["state"] not in ACTIVE_STATES
        warnings = [] if starts else list(self.run_warnings)
        for w in msg.get("warnings", []):
            if w not in warnings and len(warnings) < MAX_RUN_WARNINGS:
                warnings.append(w)
        changed = new != self.executor or warnings != self.run_warnings
        self.executor, self.run_warnings = new, warnings
        return changed

    def executor_gone(self) -> bool:
        """The executor's liveliness went: a run it was doing is shown as failed (it cannot say so any more),
        not as running forever. True if the view changed."""
        if self.executor["state"] not in ACTIVE_STATES:
            return False
        self.executor = {**self.executor, "state": "error", "message": EXECUTOR_LOST}
        return True

    @property
    def run_active(self) -> bool:
        return self.executor["state"] in ACTIVE_STATES

    def on_question(self, msg: dict[str, Any]) -> bool:
        """One question's new state: open ones are shown, answered ones disappear for good, withdrawn ones until
        they open again (an undo reopens the questions its edit withdrew)."""
        q = read_question(msg)
        if q["state"] == "withdrawn":
            return self.withdraw_question(q["id"])
        if q["state"] != "open":
            return self.close_question(q["id"])
        if q["id"] in self._closed or self.questions.get(q["id"]) == q:
            return False
        self.questions[q["id"]] = q
        return True

    def on_questions(self, msg: dict[str, Any]) -> bool:
        """The open questions as the store lists them (`graph/questions` queried): they replace those shown.
        Invalid entries are skipped; returns whether anything changed."""
        items = msg.get("questions")
        if not isinstance(items, list):
            raise ValueError("the list of questions must be a map with a list 'questions'")
        now: dict[str, dict[str, Any]] = {}
        for item in items:
            try:
                q = read_question(item)
            except ValueError:
                continue
            if q["state"] == "open" and q["id"] not in self._closed:
                now[q["id"]] = q
        changed = now != self.questions
        self.questions = now
        return changed

    def withdraw_question(self, question_id: str) -> bool:
        """Hide a withdrawn question (an undo of the edit that withdrew it opens it again); True if it was shown."""
        return self.questions.pop(question_id, None) is not None

    def close_question(self, question_id: str) -> bool:
        """Forget a question (answered, withdrawn, or unknown to the store); True if it was shown."""
        self._closed[question_id] = None
        while len(self._closed) > CLOSED_MEMORY:
            del self._closed[next(iter(self._closed))]
        return self.questions.pop(question_id, None) is not None

    def question_node(self, q: dict[str, Any], nodes: list[dict[str, Any]] | None = None) -> int | None:
        """The position of the node a question concerns: the skill with its id, else the stored skill at its
        index if it is of the same demonstration; None if the skill is not shown."""
        nodes = self.nodes() if nodes is None else nodes
        for n in nodes:
            if n["id"] == q["skill_id"]:
                return n["index"]
        i = q["skill_index"]
        if 0 <= i < len(self.stored) and nodes[i]["demo_id"] == q["demo_id"]:
            return i
        return None

    def question_views(self, nodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The open questions as the page draws them: the node each is beside, the text, the choices."""
        out = []
        for q in self.questions.values():
            at = self.question_node(q, nodes)
            out.append({"id": q["id"], "kind": q["kind"], "node": at,
                        "text": _question_text(q, None if at is None else nodes[at]),
                        "choices": [_choice_view(q, o) for o in q["options"]]})
        return out

    def nodes(self) -> list[dict[str, Any]]:
        """The row of nodes: the stored skills, then those of the running demonstration."""
        running = self.executor["state"] in ("running", "waiting")
        out = []
        for i, s in enumerate(self.stored):
            status = "executing" if running and self.executor.get("skill_index") == i else "final"
            out.append(_node(len(out), s, status, stored=True))
        for s in (self.preliminary or {}).get("skills", []):
            out.append(_node(len(out), s, s["status"], stored=False))
        return out

    def snapshot(self) -> dict[str, Any]:
        """The `state` message the page draws."""
        nodes = self.nodes()
        return {
            "type": "state",
            "rev": self.rev,
            "stored": len(self.stored),
            "nodes": nodes,
            "questions": self.question_views(nodes),
            "demo": None if self.preliminary is None else {
                "demo_id": self.preliminary["demo_id"], "final": self.preliminary["final"]},
            "recording": self.recording,
            "demo_id": self.demo_id,
            "executor": dict(self.executor),
            "teaching": self.teaching,
            "services": dict(self.services),
            "scenarios": self.scenarios if self.services.get("sim") else [],
            "demo_warnings": None if self.demo_warnings is None else dict(self.demo_warnings),
            "run_warnings": list(self.run_warnings),
        }


def _node(position: int, skill: dict[str, Any], status: str, *, stored: bool) -> dict[str, Any]:
    label = skill["label"]
    return {"index": position, "id": skill["id"], "label": label, "name": sk.DISPLAY_NAMES.get(label, label),
            "status": status, "stored": stored, "demo_id": skill["demo_id"],
            "duration": round(max(0.0, skill["t_end"] - skill["t_start"]), 2), "params": skill.get("params") or {}}


# ---- commands from the page ------------------------------------------------------------------------------
class CommandError(ValueError):
    """A websocket message from the page that is not a valid command; the text says why. `req` and `op` are
    the message's own where they could be read, so the page can tell which of its requests was refused."""

    def __init__(self, text: str, req: int | None = None, op: str | None = None) -> None:
        super().__init__(text)
        self.req = req
        self.op = op


class RefusedError(CommandError):
    """A command another service refused: the text in words for the person, `code` the service's error code."""

    def __init__(self, text: str, code: str) -> None:
        super().__init__(text)
        self.code = code


@dataclass(frozen=True)
class Command:
    """One checked command: `op`, its arguments, and the page's request number `req` for the reply."""

    op: str
    args: dict[str, Any]
    req: int | None = None


def _index(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 100_000:
        raise CommandError(f"{where} must be a skill position 0..100000, got {v!r}")
    return v


def _optional_index(v: Any, where: str) -> int | None:
    return None if v is None else _index(v, where)


def _edit_field(name: str) -> Any:
    """A field of the graph edits, checked as the store checks it (shared.schema.EDIT_FIELDS)."""
    check = schema.EDIT_FIELDS[name]

    def checked(v: Any, where: str) -> Any:
        try:
            return check(v, where)
        except schema.SchemaError as e:
            raise CommandError(str(e)) from None
    return checked


_key = _edit_field("id")


def _seed(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2**32:
        raise CommandError(f"{where} must be an integer 0..4294967295, got {v!r}")
    return v


def _scenario(v: Any, where: str) -> str:
    if not isinstance(v, str) or not 0 < len(v) <= 64:
        raise CommandError(f"{where} must be a scenario name")
    return v


def _share(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
        raise CommandError(f"{where} must be a number 0..1, got {v!r}")
    return float(v)


def _tolerance(lo: float, hi: float, unit: str) -> Any:
    def check(v: Any, where: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
            raise CommandError(f"{where} must be a number {lo:g}..{hi:g} {unit}, got {v!r}")
        return float(v)
    return check


def _demo(v: Any, where: str) -> str:
    if not isinstance(v, str) or not 0 < len(v) <= MAX_ID_LEN:
        raise CommandError(f"{where} must be a demonstration id of 1..{MAX_ID_LEN} characters")
    return v


def _word(v: Any, where: str) -> str:
    if not isinstance(v, str) or not len(v) <= 64:
        raise CommandError(f"{where} must be a string of at most 64 characters")
    return v


def _values(v: Any, where: str) -> dict[str, Any]:
    """A study form's values: item names to numbers (`study.check_submission` checks them per instrument)."""
    if not isinstance(v, dict) or len(v) > 16 or not all(isinstance(k, str) and len(k) <= 64 for k in v):
        raise CommandError(f"{where} must be a map of at most 16 item names to numbers")
    return v


def _choice(v: Any, where: str) -> str:
    if not isinstance(v, str) or not 0 < len(v) <= MAX_CHOICE_LEN:
        raise CommandError(f"{where} must be a string of 1..{MAX_CHOICE_LEN} characters")
    return v


_FIELD_CHECKS = {"index": _edit_field("index"), "from_index": _optional_index, "label": _edit_field("label"),
                 "rev": _edit_field("rev"), "id": _key,
                 "seed": _seed, "scenario": _scenario, "forceful_setdown": _share, "question": _key,
                 "choice": _choice, "name": _edit_field("name"), "value": _edit_field("value"), "demo_id": _demo,
                 # the time-line view's tolerances (metres, radians), the ranges graph/keyframes takes
                 "position_tol": _tolerance(1e-4, 0.5, "m"), "rotation_tol": _tolerance(1e-3, math.pi, "rad"),
                 "participant": _word, "representation": _word, "task": _word, "instrument": _word,
                 "values": _values}
#: op -> (required fields, optional fields); every op may carry `req`
COMMANDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "relabel": (("index", "label", "rev", "id"), ()),
    "delete_from": (("index", "rev", "id"), ()),
    "remove": (("index", "rev", "id"), ()),
    "insert": (("index", "label", "rev", "id"), ()),
    "set": (("index", "name", "value", "rev", "id"), ()),  # a skill's parameter (graph/edit/set)
    "clear": (("rev", "id"), ()),
    "undo": (("id",), ("rev",)),
    "redo": (("id",), ("rev",)),
    "reload": (("id",), ("rev",)),  # fetch the stored graph again and merge consecutive equal skills
    "play": (("rev",), ("from_index",)),  # execute the stored graph
    "stop": ((), ()),  # stop the execution (never starts one, whatever the executor's state)
    "continue": ((), ()),  # the person is done with a User Interaction hand-over (executor/continue)
    "pedal": ((), ()),  # press the teach pedal (start/stop recording)
    #: simulation: the simulated person demonstrates; `forceful_setdown` (0..1, the teacher knob) is how often
    #: they push a set-down into the table (a surplus Press before the Place)
    "demonstrate": (("scenario",), ("seed", "forceful_setdown")),
    #: active learning: answer an open question (`graph/answer/<question>`) with one of its options
    "answer": (("question", "choice", "id"), ()),
    #: the time-line view (TBTG, issue 24) of a stored demonstration (default: the last one): graph/keyframes
    "keyframes": ((), ("demo_id", "position_tol", "rotation_tol")),
    #: the study mode (/study, `study.py`): one instrument's results of a participant, appended to the results
    "study": (("participant", "representation", "instrument", "values"), ("task",)),
    "exit": ((), ()),
}
#: commands that change the stored graph at a position of the page's view, which must be current
INDEXED_EDITS = ("relabel", "delete_from", "remove", "insert", "set")
#: the page's commands that are graph edits -> the op of `graph/edit/<op>` they send
EDIT_COMMANDS: dict[str, str] = {**{op: op for op in INDEXED_EDITS}, "clear": "clear", "undo": "undo",
                                 "redo": "redo", "reload": "merge"}


def parse_command(text: str | bytes) -> Command:
    """Check one websocket message from the page; raises CommandError saying what is wrong."""
    if isinstance(text, bytes):
        raise CommandError("binary messages are not accepted; send JSON text")
    if len(text.encode("utf-8", "replace")) > MAX_MESSAGE_BYTES:
        raise CommandError(f"message longer than {MAX_MESSAGE_BYTES} bytes")
    try:
        msg = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise CommandError(f"not JSON: {e}") from None
    if not isinstance(msg, dict):
        raise CommandError(f"expected a JSON object, got {type(msg).__name__}")
    req = msg.get("req")
    if req is not None and (isinstance(req, bool) or not isinstance(req, int) or not 0 <= req < 2**53):
        raise CommandError(f"req must be a non-negative integer, got {req!r}")
    try:
        return _parse_fields(msg, req)
    except CommandError as e:
        op = msg.get("op")
        raise CommandError(str(e), req, op if isinstance(op, str) and op in COMMANDS else None) from None


def _parse_fields(msg: dict[str, Any], req: int | None) -> Command:
    op = msg.get("op")
    if op not in COMMANDS:
        raise CommandError(f"unknown op {op!r}; expected one of: {', '.join(COMMANDS)}")
    required, optional = COMMANDS[op]
    missing = [f for f in required if f not in msg]
    if missing:
        raise CommandError(f"{op}: missing field(s) {', '.join(missing)}")
    unknown = sorted(set(msg) - set(required) - set(optional) - {"op", "req"})
    if unknown:
        raise CommandError(f"{op}: unknown field(s) {', '.join(unknown)}")
    args = {f: _FIELD_CHECKS[f](msg[f], f"{op}.{f}") for f in (*required, *optional) if f in msg}
    return Command(op, args, req)


def edit_request(cmd: Command) -> tuple[str, dict[str, Any]]:
    """The graph edit a page's command sends, `(op, args)` of `graph/edit/<op>`, checked with the store's own
    schema (shared.schema.EDIT_ARGS) before it is sent, so the page never sends what the store refuses for its
    form; `rev` (the graph the page shows) goes along, and the store refuses the edit once its graph moved on."""
    args = {k: v for k, v in cmd.args.items() if k in schema.EDIT_FIELDS}
    if cmd.op == "insert":
        args["skill"] = {"label": args.pop("label")}
    op = EDIT_COMMANDS[cmd.op]
    return op, check_edit(op, args)


def check_edit(op: str, args: dict[str, Any]) -> dict[str, Any]:
    """The arguments of `graph/edit/<op>` as the store checks them (shared.schema.edit_args), or CommandError."""
    try:
        return schema.edit_args(op, args)
    except schema.SchemaError as e:
        raise CommandError(f"The page's {op} is not an edit the task store takes ({e}).") from None


def check_command(state: GuiState, cmd: Command) -> None:
    """Refuse a command that does not fit what is shown now (CommandError in words for the person)."""
    a = cmd.args
    if "rev" in a:
        if state.rev is None:
            raise CommandError("The task is not loaded yet. Is the task store running?")
        if a["rev"] != state.rev:
            raise CommandError("The task changed meanwhile. Look at it again and repeat.")
    n = len(state.stored)
    if cmd.op in INDEXED_EDITS:
        hi = n if cmd.op == "insert" else n - 1
        if a["index"] > hi:
            if a["index"] < len(state.nodes()):
                raise CommandError("This skill is still being taught. Wait until the demonstration ends.")
            raise CommandError(f"There is no skill {a['index'] + 1}.")
    if cmd.op == "play":
        if state.run_active:
            raise CommandError("The robot is already running the task. Tap STOP to stop it first.")
        if n == 0:
            raise CommandError("There is nothing to run yet. Teach the task first.")
        if a.get("from_index") is not None and a["from_index"] >= n:
            raise CommandError(f"There is no skill {a['from_index'] + 1} to start from.")
    if cmd.op == "continue" and state.executor["state"] != "waiting":
        raise CommandError("The robot is not waiting for you now: there is nothing to continue.")
    if cmd.op == "demonstrate" and not state.services.get("sim"):
        raise CommandError("There is no simulated cell: demonstrate by hand.")
    if cmd.op == "keyframes" and not state.stored:
        raise CommandError("There is no stored demonstration yet: teach one to see it as a time line.")
    if cmd.op == "answer":
        q = state.questions.get(a["question"])
        if q is None:
            raise CommandError("This question is not asked any more (answered or withdrawn).")
        if a["choice"] not in q["options"]:
            raise CommandError(f"{a['choice']!r} is not one of the answers offered "
                               f"({', '.join(q['options'])}).")


# ---- errors in words -------------------------------------------------------------------------------------
_SAYINGS = {
    "nothing_to_undo": "There is nothing to undo.",
    "nothing_to_redo": "There is nothing to redo.",
    "bad_index": "That skill is not there any more: the task changed. Look at it again.",
    "conflict": "The task changed meanwhile. Look at it again and repeat.",
    "stale_rev": "The task changed meanwhile (on another tablet?). Look at it again and repeat.",
    "busy": "Busy: {message}",
    "unknown_scenario": "Unknown demonstration: {message}",
    "stopped": "The simulation stopped during the demonstration.",
    "unknown_question": "This question is not asked any more.",
    "already_answered": "This question was already answered.",
    "withdrawn": "This question was withdrawn: the task changed meanwhile.",
    "bad_choice": "That answer is not one of those offered: {message}",
    "not_waiting": "The robot is not waiting for you any more.",
}


def say(code: str, message: str, service: str) -> str:
    """An error of `service` (a key of SERVICE_NAMES) in words a shop-floor worker understands."""
    who = SERVICE_NAMES.get(service, service)
    if code in ("no_reply", "timeout"):
        return f"The {who} is not answering. Is it running?"
    template = _SAYINGS.get(code)
    if template is not None:
        return template.format(message=message)
    first = message[:1].upper() + message[1:] if message else f"failed ({code})"
    return f"The {who} refused: {first}"


# ---- who may connect -------------------------------------------------------------------------------------
def is_loopback(host: str) -> bool:
    """Whether `host` (a name or address, [::1] brackets allowed) is this machine only."""
    h = host.strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _split_host(host_port: str) -> str:
    if host_port.startswith("["):
        return host_port[:host_port.find("]") + 1]
    return host_port.rsplit(":", 1)[0] if host_port.count(":") == 1 else host_port


def check_host(host_header: str | None, loopback_only: bool) -> str | None:
    """Why a request's Host header is refused (None if fine): a server bound to loopback answers only
    to loopback names, so a foreign page cannot reach it through DNS rebinding."""
    if not host_header:
        return "no Host header"
    if loopback_only and not is_loopback(_split_host(host_header)):
        return f"host {host_header!r} is not this machine"
    return None


def check_origin(origin: str | None, host_header: str | None,
                 allowed: frozenset[str] = frozenset()) -> str | None:
    """Why a websocket's Origin is refused (None if fine): it must be the page's own origin
    (`http://<Host>`) or one of `allowed`."""
    if not origin:
        return "no Origin header"
    if origin in allowed or (host_header and origin.lower() in (f"http://{host_header}".lower(),
                                                                f"https://{host_header}".lower())):
        return None
    return f"origin {origin!r} is not allowed"


def check_token(expected: str | None, given: str | None) -> bool:
    """Whether the operator token is right (always, when none is configured); constant-time."""
    if not expected:
        return True
    return given is not None and hmac.compare_digest(expected.encode(), given.encode())
