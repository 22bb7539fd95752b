"""`intap gui`: the tablet page's service — Zenoh on one side, the page server (`web.py`) on the other.

Subscriptions (`graph/current`, `graph/preliminary`, `graph/final`, `teach/state`, `executor/status`,
`graph/questions`) feed a `core.GuiState` on the worker thread; the open questions are also queried from
`graph/questions` whenever the store comes up (the page may start after they were asked). On each tick the
worker handles the pages' commands (edits with an idempotency key, RELOAD = fetch + merge, PLAY = teach
pedal or `executor/run`, STOP, CONTINUE = `executor/continue` (a User Interaction hand-over is done), EXIT,
ANSWER = `graph/answer/<id>`, KEYFRAMES = `graph/keyframes`, the time-line view, STUDY = a study
instrument's results, appended to the results file, exported at /study.csv) and, when something changed, broadcasts
the state; a change of the executor's state is broadcast at once, so the page draws every skill the robot
does, however short. The simulated person's demonstration (`sim/teacher`, answered
only when it is over) is asked from a thread of its own, so the worker never waits for it.

The operator (issue 16, the dead-man of ARCHITECTURE.md section 9): each connected page is an operator with
a liveliness token `operator/<id>` of its own, declared when its websocket is admitted and undeclared when it
closes (on the page server's thread, so a busy worker never delays it). PLAY passes the id of the page that
pressed it, so the run is bound to that page: when that tablet is closed or drops off the network the robot
holds, even if another page is still open.
"""

from __future__ import annotations

import argparse
import os
import queue
import secrets
import threading
import time
from pathlib import Path
from typing import Any

from services.gui import core, study
from services.gui.web import Inbound, WebServer, WebSettings, parse_origins
from shared import keys, schema
from shared.service import RemoteError, Service, call
from shared.session import SessionSettings, settings_from_args

#: how long the worker waits for a reply of the store or the executor
CALL_TIMEOUT_S = 3.0
#: seconds between tries to load the graph while the store is up but has not answered
FETCH_RETRY_S = 2.0
#: longest demonstration of the simulated person waited for
TEACHER_TIMEOUT_S = 900.0
#: the store's refusals of an answer that mean the question is not open there
CLOSED_CODES = ("unknown_question", "already_answered", "withdrawn")


class GuiService(Service):
    name = "gui"
    tick_period = 0.05

    def __init__(self, settings: SessionSettings | None = None, web: WebSettings | None = None,
                 study_file: Path | None = None) -> None:
        super().__init__(settings)
        #: the study mode's results (`study.py`), exported at /study.csv
        self.study = study.StudyLog(study_file or study.default_path())
        self.web_settings = web or WebSettings()
        self.web_settings.check()
        self.state = core.GuiState()
        self.inbox: queue.Queue[Inbound] = queue.Queue(1000)
        self.web: WebServer | None = None
        self._dirty = True
        self._next_fetch = 0.0  # monotonic time of the next try to load the graph while it is unknown
        self._graph_loaded = False  # graph/current fetched since the store was last seen (it may have changed)
        self._questions_loaded = False  # the open questions were listed by the store since it came up
        self._next_questions = 0.0  # monotonic time of the next try to list them
        self._next_scenarios = 0.0  # monotonic time of the next try to list the simulated person's scenarios
        self._teacher_done: queue.Queue[tuple[dict[str, Any] | None, str | None]] = queue.Queue()
        #: page -> (operator id, its liveliness token), while the page is connected; written by the page server's
        #: thread, read by the worker
        self._operators: dict[int, tuple[str, Any]] = {}
        self._operators_lock = threading.Lock()
        #: operator ids are this prefix and the page's number: unique per run of the service, so a token left
        #: by an earlier run (until its lease ends) never stands for a page of this one
        self._operator_prefix = f"gui-{secrets.token_hex(4)}"

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        d = WebSettings
        parser.add_argument("--host", default=d.host,
                            help="address to serve the page on (default %(default)s; others need --token)")
        parser.add_argument("--port", type=int, default=d.port, help="TCP port (default %(default)s)")
        parser.add_argument("--token", default=None,
                            help="operator token the page must present (or INTAP_GUI_TOKEN); "
                                 "open the page as http://HOST:PORT/?token=TOKEN")
        parser.add_argument("--study-file", type=Path, default=None,
                            help="the study mode's results, JSON lines (default $INTAP_DATA/study.jsonl)")
        parser.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                            help="another origin (scheme://host[:port]) whose pages may connect, repeatable")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> GuiService:
        token = args.token if args.token is not None else os.environ.get("INTAP_GUI_TOKEN") or None
        web = WebSettings(args.host, args.port, token, parse_origins(args.allow_origin))
        return cls(settings_from_args(args), web, args.study_file)

    # ---- lifecycle -----------------------------------------------------------------------------
    def setup(self) -> None:
        self.web = WebServer(self.web_settings, self.inbox, core.page_config(), on_page=self._on_page,
                             downloads={"/study.csv": ("intap-study.csv", self.study.csv)})
        self.web.start()  # first: a port in use ends the service before it declares anything
        self.watch_services(core.SERVICE_NAMES)
        self.subscribe(keys.GRAPH_CURRENT, self._on(self.state.on_current))
        self.subscribe(keys.GRAPH_PRELIMINARY, self._on(self.state.on_preliminary))
        self.subscribe(keys.GRAPH_FINAL, self._on(self.state.on_final))
        self.subscribe(keys.TEACH_STATE, self._on(self.state.on_teach_state))
        self.subscribe(keys.EXECUTOR_STATUS, self._on_executor)
        self.subscribe(keys.GRAPH_QUESTIONS, self._on_question)
        self.log.info("the tablet page is at %s", self.web.url)

    def teardown(self) -> None:
        if self.web is not None:
            self.web.stop()
        with self._operators_lock:
            left, self._operators = list(self._operators.values()), {}
        for _, token in left:
            token.undeclare()

    def health_details(self) -> dict[str, Any]:
        return {"url": self.web.url if self.web else None, "pages": self.web.clients if self.web else 0,
                "operators": len(self._operators), "rev": self.state.rev, "recording": self.state.recording,
                "executor": self.state.executor["state"], "questions": len(self.state.questions),
                "busy_refusals": self.web.busy if self.web else 0}

    # ---- the pages as operators -------------------------------------------------------------------
    def _on_page(self, page: int, connected: bool) -> None:  # the page server's thread
        """A page came (its operator token is declared) or went (the token goes: a run it started holds)."""
        if connected:
            operator = f"{self._operator_prefix}-{page}"
            token = self.session.liveliness().declare_token(keys.operator_token(operator))
            with self._operators_lock:
                self._operators[page] = (operator, token)
            self.log.info("page %d connected: operator %s", page, operator)
            return
        with self._operators_lock:
            gone = self._operators.pop(page, None)
        if gone is not None:
            gone[1].undeclare()
            self.log.info("page %d gone: operator %s ended", page, gone[0])

    def operator_of(self, page: int) -> str | None:
        """The operator id of a connected page (None once it is gone)."""
        with self._operators_lock:
            entry = self._operators.get(page)
        return None if entry is None else entry[0]

    def _on(self, handler: Any) -> Any:
        def on(msg: dict[str, Any]) -> None:
            msg.pop("_key", None)
            if handler(msg):
                self._dirty = True
        return on

    def _on_executor(self, msg: dict[str, Any]) -> None:
        msg.pop("_key", None)
        if self.state.on_executor(msg):
            self._broadcast()

    def _broadcast(self) -> None:
        self._dirty = False
        if self.web is not None:
            self.web.broadcast(self.state.snapshot())

    def _on_question(self, msg: dict[str, Any]) -> None:
        msg.pop("_key", None)
        try:
            if self.state.on_question(msg):
                self._dirty = True
        except ValueError as e:
            self.counters["rejected.question"] += 1
            self.log.warning("ignored a question: %s", e)

    # ---- the tick: services, commands, broadcast -------------------------------------------------
    def on_tick(self) -> None:
        services = {n: self.is_alive(n) for n in core.SERVICE_NAMES}
        if services != self.state.services:
            self.state.services = services
            self._dirty = True
        if not services["executor"] and self.state.executor_gone():
            self.log.warning("the executor is gone in the middle of a run")
            self._dirty = True
        if services["sim"] and not self.state.scenarios and time.monotonic() >= self._next_scenarios:
            self._next_scenarios = time.monotonic() + FETCH_RETRY_S
            self._fetch_scenarios()
        # loaded again whenever the store comes back: a change it published while this page's router was cut
        # off from it (a router restart in a mesh) reached nobody here
        if not self._graph_loaded and services["graph-store"] and time.monotonic() >= self._next_fetch:
            self._next_fetch = time.monotonic() + FETCH_RETRY_S
            self._fetch()
        if not services["graph-store"]:
            self._graph_loaded = False
            self._questions_loaded = False
        elif not self._questions_loaded and time.monotonic() >= self._next_questions:
            self._next_questions = time.monotonic() + FETCH_RETRY_S
            self._fetch_questions()
        while not self._teacher_done.empty():
            self._teacher_finished(*self._teacher_done.get_nowait())
        for _ in range(100):
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                break
            self._handle(item)
        if self._dirty:
            self._broadcast()

    def _fetch(self) -> None:
        try:
            if self.state.on_current(call(self.session, keys.GRAPH_CURRENT, timeout=CALL_TIMEOUT_S)):
                self._dirty = True
            self._graph_loaded = True
        except RemoteError as e:
            self.log.warning("cannot load the task graph: %s", e)

    def _fetch_scenarios(self) -> None:
        """The simulated person's scenarios, from the sim's health (asked only while the `sim` service is
        alive, i.e. in simulation)."""
        try:
            health = call(self.session, keys.service_health("sim"), timeout=CALL_TIMEOUT_S)
        except RemoteError as e:
            self.log.warning("cannot list the simulated person's scenarios: %s", e)
            return
        got = health.get("scenarios")
        if not isinstance(got, list) or not all(isinstance(s, dict) and isinstance(s.get("name"), str)
                                                for s in got):
            self.log.warning("the sim's health lists no scenarios (got %r): is it an older sim?", got)
            return
        self.state.scenarios = [{"name": s["name"], "description": str(s.get("description", ""))} for s in got]
        self._dirty = True

    def _fetch_questions(self) -> None:
        try:
            if self.state.on_questions(call(self.session, keys.GRAPH_QUESTIONS, timeout=CALL_TIMEOUT_S)):
                self._dirty = True
            self._questions_loaded = True
        except (RemoteError, ValueError) as e:
            self.log.warning("cannot list the open questions: %s", e)

    def _handle(self, item: Inbound) -> None:
        if item.command is None:
            self.counters["rejected.ws"] += 1
            self.log.warning("refused a message from page %d: %s", item.client, item.error)
            self.web.send(item.client, {"type": "error", "message": f"The page sent a bad request: {item.error}",
                                        **({"req": item.req} if item.req is not None else {}),
                                        **({"op": item.op} if item.op is not None else {})})
            return
        cmd = item.command
        try:
            core.check_command(self.state, cmd)
            if cmd.op in ("play", "continue"):  # the commands bound to the page that sent them
                reply = getattr(self, f"_do_{cmd.op}")(cmd.args, item.client)
            elif cmd.op in core.EDIT_COMMANDS and cmd.op != "reload":
                reply = self._edit(*core.edit_request(cmd))
            else:
                reply = getattr(self, f"_do_{cmd.op}")(cmd.args)
        except core.CommandError as e:
            self.counters[f"refused.{cmd.op}"] += 1
            self.web.send(item.client, {"type": "error", "req": cmd.req, "op": cmd.op, "message": str(e)})
            return
        self.counters[f"commands.{cmd.op}"] += 1
        self.web.send(item.client, {"type": "reply", "req": cmd.req, "op": cmd.op, **reply})

    def _call(self, key: str, args: dict[str, Any], service: str) -> dict[str, Any]:
        """A query whose failure becomes a CommandError in words; an edit with an `id` is retried once."""
        for attempt in (1, 2):
            try:
                return call(self.session, key, args, timeout=CALL_TIMEOUT_S)
            except RemoteError as e:
                if attempt == 1 and "id" in args and e.code in ("no_reply", "timeout"):
                    continue  # the same idempotency key: the store applies it at most once
                raise core.RefusedError(core.say(e.code, e.message, service), e.code) from None
        raise AssertionError("unreachable")

    def _edit(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        """Send one edit (`core.edit_request` checked its arguments) and read the store's reply."""
        if not self.state.services["graph-store"]:
            raise core.CommandError("The task store is not running: changes cannot be saved now.")
        try:
            reply = self._call(keys.edit(op), args, "graph-store")
        except core.RefusedError as e:
            if e.code == "stale_rev":
                self._fetch()  # the graph moved on (another tablet): show the one the store holds
            raise
        self._fetch()  # show the result now, not only when graph/current comes
        try:
            reply = schema.EDIT_REPLY(reply, keys.edit(op))
        except schema.SchemaError as e:
            self.counters["rejected.edit_reply"] += 1
            raise core.CommandError(f"The task store saved the change but its reply is unreadable ({e}).") from None
        return {"rev": reply["rev"], "changed": reply["changed"]}

    # ---- commands ------------------------------------------------------------------------------
    def _do_reload(self, a: dict[str, Any]) -> dict[str, Any]:
        """RELOAD (thesis section 4.4): the graph again from the store, consecutive equal skills merged."""
        before = len(self.state.stored)
        reply = self._edit(*core.edit_request(core.Command("reload", a)))
        return {**reply, "merged": before - len(self.state.stored)}

    def _do_keyframes(self, a: dict[str, Any]) -> dict[str, Any]:
        """The time-line view (TBTG) of a stored demonstration, as the store's `graph/keyframes` gives it."""
        if not self.state.services["graph-store"]:
            raise core.CommandError("The task store is not running: the time line cannot be loaded now.")
        reply = self._call(keys.GRAPH_KEYFRAMES, a, "graph-store")
        try:
            return schema.KEYFRAMES_REPLY(reply, keys.GRAPH_KEYFRAMES)
        except schema.SchemaError as e:
            self.counters["rejected.keyframes_reply"] += 1
            raise core.CommandError(f"The task store sent a time line this page cannot read ({e}).") from None

    def _do_study(self, a: dict[str, Any]) -> dict[str, Any]:
        """The study mode: one instrument's results, checked and appended (fsynced) before the page hears so."""
        try:
            submission = study.check_submission(a)
        except study.StudyError as e:
            raise core.CommandError(f"Not saved: {e}.") from None
        stored = self.study.append(submission)
        self.log.info("study: %s %s saved for participant %s", submission["instrument"],
                      submission["values"], submission["participant"])
        return {"instrument": submission["instrument"], "rows": len(study.rows(stored))}

    def _do_play(self, a: dict[str, Any], page: int) -> dict[str, Any]:
        """PLAY: the run is the operator's of `page`, whose token the executor watches (it holds when it goes)."""
        if not self.state.services["executor"]:
            raise core.CommandError("The robot program runner is not running, so the robot cannot execute "
                                    "the task. Start it (intap executor) and try again.")
        operator = self.operator_of(page)
        if operator is None:
            raise core.CommandError("This page is not connected any more, so it cannot watch the robot. "
                                    "Reload the page and try again.")
        start = a.get("from_index") or 0
        self._call(keys.EXECUTOR_RUN, {"from_index": start, "operator": operator}, "executor")
        return {"from_index": start}

    def _do_continue(self, a: dict[str, Any], page: int) -> dict[str, Any]:
        """CONTINUE: the person at the robot is done with the User Interaction hand-over; the page that tapped
        it is who says so (its operator token)."""
        operator = self.operator_of(page)
        if operator is None:
            raise core.CommandError("This page is not connected any more. Reload the page, or press the teach "
                                    "pedal by the robot.")
        reply = self._call(keys.EXECUTOR_CONTINUE, {"operator": operator}, "executor")
        return {"skill_index": reply.get("skill_index", -1)}

    def _do_stop(self, a: dict[str, Any]) -> dict[str, Any]:
        """STOP only ever stops: it calls executor/stop, never executor/run, whatever the state shown."""
        self._call(keys.EXECUTOR_STOP, {}, "executor")
        return {}

    def _do_pedal(self, a: dict[str, Any]) -> dict[str, Any]:
        if self.state.teaching is not None:
            raise core.CommandError("The simulated person is demonstrating; wait until they are done.")
        self.publish(keys.TEACH_PEDAL, {"t": time.time(), "pedal": "teach"})
        return {"recording": not self.state.recording}

    def _do_demonstrate(self, a: dict[str, Any]) -> dict[str, Any]:
        if self.state.teaching is not None:
            raise core.CommandError("The simulated person is already demonstrating.")
        if self.state.recording:
            raise core.CommandError("A recording is running. Stop it first.")
        if a["scenario"] not in {s["name"] for s in self.state.scenarios}:
            raise core.CommandError(f"Unknown demonstration {a['scenario']!r}.")
        request = {"scenario": a["scenario"], "seed": a.get("seed", 0)}
        if "forceful_setdown" in a:  # a teacher knob (the sim then takes the default of the others)
            request["forceful_setdown"] = a["forceful_setdown"]
        self.state.teaching = request
        self._dirty = True
        threading.Thread(target=self._ask_teacher, args=(request,), name="gui-teacher", daemon=True).start()
        return {"scenario": a["scenario"]}

    def _ask_teacher(self, request: dict[str, Any]) -> None:  # own thread: may wait for minutes
        try:
            reply = call(self.session, keys.SIM_TEACHER, request, timeout=TEACHER_TIMEOUT_S)
            self._teacher_done.put((reply, None))
        except RemoteError as e:
            self._teacher_done.put((None, core.say(e.code, e.message, "sim")))
        except Exception as e:  # the session closed under us at shutdown
            self._teacher_done.put((None, f"The demonstration was interrupted ({type(e).__name__})."))

    def _teacher_finished(self, reply: dict[str, Any] | None, error: str | None) -> None:
        self.state.teaching = None
        self._dirty = True
        if error is not None:
            self.web.broadcast({"type": "error", "message": error})
        else:
            self.web.broadcast({"type": "info", "message": "The simulated person finished the demonstration "
                                                           f"({reply.get('duration_s', 0):.0f} s)."})

    def _do_answer(self, a: dict[str, Any]) -> dict[str, Any]:
        """Active learning: the person's answer to an open question, relabelling or merging in the store."""
        if not self.state.services["graph-store"]:
            raise core.CommandError("The task store is not running: the answer cannot be saved now.")
        qid, choice = a["question"], a["choice"]
        question = self.state.questions[qid]
        at = self.state.question_node(question)
        try:  # with the page's idempotency key: a retry after a lost reply is applied once
            reply = self._call(keys.answer(qid), {"choice": choice, "id": a["id"]}, "graph-store")
        except core.RefusedError as e:
            gone = self.state.withdraw_question if e.code == "withdrawn" else self.state.close_question
            if e.code in CLOSED_CODES and gone(qid):
                self._dirty = True  # the store does not ask it (any more): the card goes
            raise
        self.state.close_question(qid)  # answered: gone now, not only when graph/questions says so
        self._dirty = True
        self._fetch()  # the relabel or merge, shown now
        return {"rev": reply.get("rev"), "question": qid, "kind": question["kind"], "choice": choice,
                "name": core.choice_name(question["kind"], choice), "node": at}

    def _do_exit(self, a: dict[str, Any]) -> dict[str, Any]:
        """EXIT (thesis section 4.6): stop what moves, check that the task is saved, say so."""
        if self.state.run_active and self.state.services["executor"]:
            self._call(keys.EXECUTOR_STOP, {}, "executor")
        if self.state.recording and self.state.teaching is None:
            self.publish(keys.TEACH_PEDAL, {"t": time.time(), "pedal": "teach"})
        if not self.state.services["graph-store"]:
            raise core.CommandError("The task store is not running: the task may not be saved.")
        self._fetch()
        return {"saved": len(self.state.stored), "rev": self.state.rev}
