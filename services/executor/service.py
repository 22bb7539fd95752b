"""`intap executor`: learns the skills of the stored task graph and executes them on the robot (thin wiring).

`executor/run {from_index, operator}` checks the request (a live operator, services present, graph not empty,
index in range, robot streaming), replies at once and learns the skills from `from_index` on in a background
thread (fetching `skills/<i>` at the graph's revision; a learned skill is kept while its id, label and span are
unchanged). Ahead of that, every stored graph (`graph/current`) is learned in the background while no run is
active, only the skills not learned yet, so PLAY finds them learned and starts at once. Then the command loop
(`execution.Execution`) runs on the service's 100 Hz tick, on the robot's clock, and publishes `robot/cmd` with
congestion control BLOCK. `executor/status` says what happens, and its `warnings` what the run does differently
from what was taught (a push limited, a skill slowed).

The run's operator is the client that commands it (`intap run`, the page's service): it holds the liveliness
token `operator/<id>` while the run lasts, its dead-man. The robot is stopped (told to hold where it is) when
`executor/stop` comes, when that token goes, when the robot is gone (`safety.RobotPresence`: its token went,
or its stream stopped for the watchdog time of this process's running time), when a needed service is missing
for more than 3 s, or when the task graph changes. `executor/stop` only ever stops: in any state it starts
nothing, and after an error the state is `error`, never left `running`.

A User Interaction is a hand-over: the status says `waiting` (the robot holds softly where the skill began)
until the person says done, with the teach pedal (`teach/pedal` `{pedal: "teach"}`) or `executor/continue
{operator}` (the page's CONTINUE; `operator` a live operator token), or until `--handover-timeout` (the run
then stops, saying so). Every check above stays on while it waits.
"""

from __future__ import annotations

import argparse
import queue
import threading
import time
from typing import Any

import numpy as np

from services.executor.execution import HANDOVER_TIMEOUT_S, Execution, RobotState, hold_command
from services.executor.learning import LearnedSkill, LearningError, learn_parts
from services.executor.parametric import ParametricSkill, with_parameters
from services.executor.plan import plan_graph, plan_skill
from services.executor.safety import Limits, RobotPresence, SafetyError
from shared import keys
from shared.recording import Recording
from shared.service import QueryError, RemoteError, Service, call
from shared.session import SessionSettings, settings_from_args
from shared.skills import skill_number, skill_ref

GRAPH_STORE = "graph-store"
#: how long a query to the graph store may take (s)
QUERY_TIMEOUT_S = 5.0
#: how long `executor/run` looks for its operator's token when its own watch has not seen it yet (s): the client
#: declares the token just before the query, whose route to this executor may be faster
OPERATOR_LOOKUP_S = 1.0
#: learned skills kept (an undo brings an edited-away skill back: it is not learned again)
MAX_LEARNED = 200
#: how long closing waits for the learning ahead to stop (s; it stops between skills)
AHEAD_JOIN_S = 3.0
#: the most warnings one status message carries (the schema's bound)
MAX_WARNINGS = 32
HOW_TO_OPERATE = ("run `intap run [--from N]`, or press RUN on the page: each holds an operator token while the "
                  "run lasts")


def samples_from_reply(reply: dict[str, Any]) -> Recording:
    """The `skills/<index>` reply's samples as a Recording (its tool announced at the start)."""
    def arr(name: str, cols: int) -> np.ndarray:
        a = np.asarray(reply.get(name) or [], float)
        return a.reshape(-1, cols) if cols > 1 else a.reshape(-1)

    tool = reply.get("tool")
    return Recording(arr("ft_t", 1), arr("ft", 6), arr("pose_t", 1), arr("pose", 7), arr("grip_t", 1),
                     arr("grip", 2), tools=[(0.0, tool)] if tool else [])


def _skill_key(skill: dict[str, Any]) -> tuple[Any, ...]:
    return skill["id"], skill["label"], skill["t_start"], skill["t_end"]


#: what a learning job gives the command loop: per skill its graph index, its Skill map (graph/current) and its
#: learned parts in order (none: it runs from its parameters)
LearnedGraph = list[tuple[int, dict[str, Any], list[LearnedSkill]]]


class ExecutorService(Service):
    name = "executor"
    tick_period = 0.01

    def __init__(self, settings: SessionSettings | None = None, limits: Limits | None = None,
                 robot: str = "sim", handover_timeout_s: float = HANDOVER_TIMEOUT_S) -> None:
        super().__init__(settings)
        if not handover_timeout_s > 0:
            raise ValueError(f"--handover-timeout must be > 0 s, got {handover_timeout_s}")
        self.limits = limits or Limits()
        self.handover_timeout_s = handover_timeout_s
        self.robot_name = robot
        self.robot = RobotState()
        self.state = "idle"
        self.skill_index = -1
        self.label = ""
        self.rev: int | None = None
        self.execution: Execution | None = None
        self.presence = RobotPresence(self.limits.watchdog_s, 2 * self.tick_period, keys.ROBOT_FT,
                                      keys.service_token(robot))
        self.operator: str | None = None  # the id of the current run's operator token
        self.warnings: list[str] = []  # of the current run
        self._operators: set[str] = set()  # ids of the operator tokens alive
        self._learned: dict[tuple[Any, ...], list[LearnedSkill]] = {}  # a skill's parts, in order
        self._graph_keys: set[tuple[Any, ...]] = set()  # the skills of the newest graph/current
        self._learned_lock = threading.Lock()  # the command loop, the run's learning and the learning ahead
        self._results: queue.Queue[tuple[int, LearnedGraph | str]] = queue.Queue()
        self._job = 0  # number of the current learning job (a stopped one's result is ignored)
        # the newest stored graph to learn ahead of a run (one slot: a newer graph replaces an older one)
        self._ahead: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=1)
        self._ahead_thread: threading.Thread | None = None

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--reduced", action="store_true",
                            help=f"reduced mode: tool speed at most {Limits.reduced_speed:g} m/s")
        parser.add_argument("--robot", default="sim",
                            help="the service name of the robot (driver or simulator) to watch (default sim)")
        parser.add_argument("--handover-timeout", type=float, default=HANDOVER_TIMEOUT_S, metavar="S",
                            help="how long a User Interaction hand-over waits for the person's teach pedal or "
                                 "CONTINUE before the run stops (s of robot time, default %(default)g)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ExecutorService:
        return cls(settings_from_args(args), Limits(reduced=args.reduced), robot=args.robot,
                   handover_timeout_s=args.handover_timeout)

    def setup(self) -> None:
        self._ahead_thread = threading.Thread(target=self._learn_ahead, name="executor-learning-ahead", daemon=True)
        self._ahead_thread.start()
        for key in (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL):
            self.subscribe(key, self._on_robot)
        self.subscribe(keys.GRAPH_CURRENT, self._on_graph)
        self.subscribe(keys.TEACH_PEDAL, self._on_pedal)
        self.queryable(keys.EXECUTOR_RUN, self._on_run, acts=True)
        self.queryable(keys.EXECUTOR_STOP, self._on_stop, acts=True)
        self.queryable(keys.EXECUTOR_CONTINUE, self._on_continue, acts=True)
        self.watch_services([self.robot_name, GRAPH_STORE])
        self.watch_tokens(f"{keys.OPERATOR}/*", self._on_operator)
        self._status("idle")

    def health_details(self) -> dict[str, Any]:
        with self._learned_lock:
            learned = len(self._graph_keys & self._learned.keys())  # of the current graph's skills
        return {"state": self.state, "skill_index": self.skill_index, "label": self.label, "rev": self.rev,
                "learned_skills": learned, "reduced": self.limits.reduced,
                "stalls": self.execution.stalls if self.execution is not None else 0,
                "operator": self.operator, "operators": len(self._operators), "warnings": len(self.warnings),
                "handover_timeout_s": self.handover_timeout_s,
                "robot_silence_max_s": round(self.presence.longest_silence_s, 3)}

    # ---- status ----------------------------------------------------------------------------------
    def _status(self, state: str, skill_index: int | None = None, label: str | None = None,
                message: str = "") -> None:
        self.state = state
        if skill_index is not None:
            self.skill_index = skill_index
        if label is not None:
            self.label = label
        msg: dict[str, Any] = {"t": max(0.0, self.robot.t or 0.0), "state": state,
                               "skill_index": self.skill_index, "label": self.label}
        if message:
            msg["message"] = message[:1024]
        if self.warnings:
            msg["warnings"] = self.warnings
        self.publish(keys.EXECUTOR_STATUS, msg)

    def _send(self, cmd: dict[str, Any] | None) -> None:
        if cmd is not None:
            self.publish(keys.ROBOT_CMD, cmd)  # BLOCK: commands are never dropped silently

    def _flush_events(self) -> None:
        ex = self.execution
        for ev in ex.events:
            state = "idle" if ev["state"] == "stopped" else ev["state"]
            self._status(state, ev["skill_index"], ev["label"], ev.get("message", ""))
        ex.events.clear()

    def _fail(self, message: str) -> None:
        """Stop whatever is going on with an error status; the robot holds where it is."""
        self._job += 1
        if self.execution is not None and not self.execution.finished:
            obs = self.robot.observation() if self.robot.ready else None
            self._send(self.execution.fail(message, obs))
            self._flush_events()
        else:
            self._status("error", message=message)
        self.log.warning("%s", message)

    @property
    def _active(self) -> bool:
        return self.state in ("learning", "running", "waiting")

    # ---- inputs ----------------------------------------------------------------------------------
    def _on_robot(self, msg: dict[str, Any]) -> None:
        key = msg["_key"]
        self.robot.offer(key, msg)
        if key == keys.ROBOT_FT:
            self.presence.sample(float(msg["t"]), time.monotonic())

    def _on_graph(self, msg: dict[str, Any]) -> None:
        if self._active and self.rev is not None and msg["rev"] != self.rev:
            self._fail(f"the task graph changed while {self.state} (rev {self.rev} -> {msg['rev']}); stopped")
        wanted = {_skill_key(x) for x in msg.get("skills", [])}
        self._graph_keys = wanted
        with self._learned_lock:  # skills edited away are forgotten, the oldest first, beyond MAX_LEARNED
            for key in [k for k in self._learned if k not in wanted][:max(0, len(self._learned) - MAX_LEARNED)]:
                del self._learned[key]
        try:
            self._ahead.get_nowait()  # an older graph not learned yet: this one replaces it
        except queue.Empty:
            pass
        self._ahead.put_nowait(msg)

    def _on_operator(self, token: str, alive: bool) -> None:
        operator = token.removeprefix(f"{keys.OPERATOR}/")
        if alive:
            self._operators.add(operator)
            return
        self._operators.discard(operator)
        if operator == self.operator and self._active:
            self._fail(self._operator_gone())

    def _on_pedal(self, msg: dict[str, Any]) -> None:
        """The teach pedal during a hand-over is the person's "done" (at any other time it is the robot's)."""
        if msg["pedal"] == "teach" and self.execution is not None and self.execution.hand_back("the teach pedal"):
            self.counters["handover.pedal"] += 1

    def _on_continue(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """CONTINUE: the person is done with the hand-over; the run goes on from where the robot is."""
        operator = args["operator"]  # checked by the base: one key chunk
        if not self._operator_alive(operator):
            raise QueryError("no_operator", f"no live operator token {keys.operator_token(operator)}: only a "
                                            "client that holds one (a page, `intap run`) may say a hand-over is done")
        ex = self.execution
        if self.state != "waiting" or ex is None or not ex.hand_back(f"CONTINUE of operator {operator}"):
            what = f" ({skill_ref(self.skill_index, self.label)})" if self.skill_index >= 0 else ""
            raise QueryError("not_waiting", f"no hand-over waits for the person: the executor is {self.state}{what}; "
                                            "CONTINUE answers a User Interaction while the status says waiting")
        self.counters["handover.continue"] += 1
        return {"ok": True, "skill_index": self.skill_index}

    def _operator_gone(self) -> str:
        return (f"the operator's client went away (its token {keys.operator_token(self.operator or '?')} is gone: "
                f"`intap run` ended or was killed, or the page closed); the robot holds where it is. To go on, "
                f"{HOW_TO_OPERATE.replace('[--from N]', f'--from {skill_number(max(self.skill_index, 0))}')}")

    def _operator_alive(self, operator: str) -> bool:
        """Whether operator/<operator> is alive: seen by the watch, else asked of the network (the client
        declares its token just before it queries, and the query may arrive first)."""
        if operator in self._operators:
            return True
        # asked again until the deadline: the router answers at once from what it knows, and the token's
        # declaration may still be on its way (Zenoh keeps no order between a declaration and a query)
        deadline = time.monotonic() + OPERATOR_LOOKUP_S
        while True:
            for reply in self.session.liveliness().get(keys.operator_token(operator), timeout=OPERATOR_LOOKUP_S):
                if reply.ok is not None:
                    self._operators.add(operator)
                    return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)

    def _on_run(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        # checked by the base against schema.QUERY_ARGS: from_index an integer >= 0, operator one key chunk
        from_index, operator = args.get("from_index", 0), args.get("operator")
        if self._active:
            raise QueryError("busy", f"the executor is {self.state} ({skill_ref(self.skill_index, self.label)}); "
                                     f"stop it first")
        if operator is None:
            raise QueryError("no_operator", "a run needs an operator: `operator` names the live liveliness token "
                                            f"{keys.OPERATOR}/<id> of the client that commands it (its dead-man: "
                                            f"the robot holds when it goes); {HOW_TO_OPERATE}")
        if not self._operator_alive(operator):
            raise QueryError("no_operator", f"no live operator token {keys.operator_token(operator)}: the client "
                                            "that commands a run must hold it while the run lasts; "
                                            f"{HOW_TO_OPERATE}")
        missing = self.missing()
        if missing:
            raise QueryError("service_missing", f"refusing to move: {', '.join(missing)} missing for more than 3 s")
        self.presence.token_alive = self.is_alive(self.robot_name)
        absent = self.presence.problem(time.monotonic()) or ("" if self.robot.ready else "no robot/pose yet")
        if absent:
            raise QueryError("no_robot", f"refusing to move: the robot ({self.robot_name}) is not there: {absent}")
        try:
            graph = call(self.session, keys.GRAPH_CURRENT, timeout=QUERY_TIMEOUT_S)
        except RemoteError as e:
            raise QueryError("graph_store", f"cannot read the task graph: {e.message}") from None
        skills = graph.get("skills", [])
        if not skills:
            raise QueryError("empty_graph", "the task graph is empty: teach a task first")
        if not 0 <= from_index < len(skills):
            raise QueryError("bad_index", f"from_index {from_index} (skill {skill_number(from_index)}) is outside the "
                                          f"graph: it has {len(skills)} skills, from_index 0..{len(skills) - 1}")
        self.rev = int(graph["rev"])
        self.operator = operator
        self.warnings = []
        self._job += 1
        job = self._job
        self._status("learning", from_index, skills[from_index]["label"],
                     f"learning {len(skills) - from_index} skills")
        threading.Thread(target=self._learn, args=(job, self.rev, skills[from_index:]), daemon=True,
                         name="executor-learning").start()
        return {"ok": True, "rev": self.rev, "from_index": from_index, "skills": len(skills) - from_index}

    def _on_stop(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """Stop a run that learns or moves (the robot holds where it is); in any other state nothing happens:
        a stop never starts anything."""
        if args:
            raise QueryError("bad_request", f"executor/stop takes no fields, got {', '.join(map(str, args))}")
        was = self.state
        self._job += 1  # a learning job in flight is dropped
        if self.execution is not None and not self.execution.finished:
            obs = self.robot.observation() if self.robot.ready else None
            self._send(self.execution.stop(obs))
            self._flush_events()
        elif was == "learning":
            self._status("idle", message="stopped on request")
        return {"ok": True, "was": was, "state": self.state}

    # ---- learning (background thread: only Zenoh queries and numpy, results through a queue) ----
    def _learned_parts(self, s: dict[str, Any], rev: int, why: str) -> list[LearnedSkill]:
        """Skill `s` of the graph at `rev`, learned (from the cache when its id, label and span are known;
        otherwise learned now and counted as `learned.<why>`: `run` or `ahead`)."""
        key = _skill_key(s)
        with self._learned_lock:
            parts = self._learned.get(key)
        if parts is not None:
            return parts
        reply = call(self.session, keys.skill(s["index"]), {"rev": rev}, timeout=QUERY_TIMEOUT_S)
        if not reply.get("has_data"):
            if s.get("params"):
                return []  # it runs from its parameters (`_start`)
            raise LearningError(
                f"{skill_ref(s['index'], s['label'])} has no samples to learn from: it was inserted by an "
                "edit, or the graph store got none of its demonstration's samples (its log says "
                "why); give it parameters to run from (`intap graph params`; e.g. `intap graph set "
                f"{skill_number(s['index'])} target X,Y,Z`), teach it again, or remove it")
        try:
            parts = learn_parts(s["label"], samples_from_reply(reply))
        except LearningError as e:
            raise LearningError(f"{skill_ref(s['index'], s['label'])}: {e}") from None
        with self._learned_lock:
            self._learned[key] = parts
        self.counters[f"learned.{why}"] += 1
        return parts

    def _learn(self, job: int, rev: int, skills: list[dict[str, Any]]) -> None:
        out: LearnedGraph = []
        try:
            for s in skills:
                out.append((s["index"], s, self._learned_parts(s, rev, "run")))
                if job != self._job:
                    return
            self._results.put((job, out))
        except (RemoteError, LearningError) as e:
            self._results.put((job, f"learning failed: {e}"))
        except Exception as e:  # never lose the job silently
            self.log.exception("learning failed")
            self._results.put((job, f"learning failed: {type(e).__name__}: {e}"))

    def _learn_ahead(self) -> None:
        """Learn each stored graph's new skills while no run is active (a run learns what it needs itself,
        and its command loop keeps the CPU). A skill that cannot be learned is left to the run, which says why;
        a graph changed meanwhile (stale rev) is dropped for the newer one."""
        while not self._stop.is_set():
            try:
                graph = self._ahead.get(timeout=0.2)
            except queue.Empty:
                continue
            for s in graph.get("skills", []):
                while self._active and not self._stop.is_set() and self._ahead.empty():
                    time.sleep(0.1)
                if self._stop.is_set() or not self._ahead.empty():
                    break  # closing, or a newer graph is waiting
                with self._learned_lock:
                    if _skill_key(s) in self._learned:
                        continue
                try:
                    self._learned_parts(s, int(graph["rev"]), "ahead")
                except (RemoteError, LearningError) as e:
                    self.counters["learned.ahead_skipped"] += 1
                    self.log.debug("not learned ahead: %s", e)
                except Exception:
                    if self._stop.is_set():  # the session closed under it: nothing is lost
                        break
                    self.counters["learned.ahead_failed"] += 1
                    self.log.exception("learning ahead failed")
                    break

    def _skill_plans(self, index: int, skill: dict[str, Any], parts: list[LearnedSkill]) -> list[tuple[Any, ...]]:
        """The plans of one skill for `plan_graph`: its learned parts with the parameters set by hand, or (no
        samples) a plan from its parameters made from where the robot will be."""
        params = skill.get("params") or {}
        if not parts:
            made = ParametricSkill(index, skill["label"], params)
            return [(index, skill["label"], lambda here: made.plan(here, self.limits))]
        scale = None
        if "duration" in params:
            scale = float(params["duration"]) / max(sum(p.duration for p in parts), 1e-9)
        out = []
        for k, part in enumerate(parts):
            plan = plan_skill(index, part, self.limits)
            if params:
                plan = with_parameters(plan, params, last=k == len(parts) - 1, time_scale=scale)
            out.append((index, part.label, plan))
        return out

    def _start(self, learned: LearnedGraph) -> None:
        obs = self.robot.observation()
        try:
            plans = plan_graph([p for i, skill, parts in learned for p in self._skill_plans(i, skill, parts)],
                               obs.pose, self.limits)
        except LearningError as e:
            self._status("error", message=f"learning failed: {e}")
            return
        except SafetyError as e:
            self._status("error", message=f"refused: {e}")
            return
        warnings = list(dict.fromkeys(w for p in plans for w in p.warnings))
        for w in warnings:
            self.log.warning("%s", w)
        if len(warnings) > MAX_WARNINGS:
            warnings = [*warnings[:MAX_WARNINGS - 1], f"... and {len(warnings) - MAX_WARNINGS + 1} more (see the "
                                                      "executor's log)"]
        self.warnings = [w[:300] for w in warnings]
        self.execution = Execution(plans, self.limits, self.handover_timeout_s)

    # ---- the command loop ------------------------------------------------------------------------
    def on_tick(self) -> None:
        self.drain()
        now = time.monotonic()
        self.presence.tick(now)
        self.presence.token_alive = self.is_alive(self.robot_name)
        try:
            self._step(now)
        except Exception as e:  # never leave a run "running" (or "learning") that no longer steps
            self.counters["errors.run"] += 1
            self.log.exception("the command loop failed")
            self._fail(f"internal error in the command loop ({type(e).__name__}: {e}); the robot holds where it is")

    def _step(self, now: float) -> None:
        try:
            job, result = self._results.get_nowait()
        except queue.Empty:
            job, result = -1, None
        if result is not None and job == self._job and self.state == "learning":
            if isinstance(result, str):
                self._status("error", message=result)
            else:
                self._start(result)
        if self._active and self.operator not in self._operators:
            self._fail(self._operator_gone())
            return
        ex = self.execution
        if ex is None or ex.finished:
            return
        missing = self.missing()
        if missing:
            self._fail(f"{', '.join(missing)} missing for more than 3 s; stopped")
            return
        gone = self.presence.problem(now)
        if gone:
            self._fail(f"the robot stopped answering: {gone}. The robot is told to hold where it is; check the "
                       f"robot ({self.robot_name}, `intap status`), then run again (`intap run --from "
                       f"{skill_number(max(self.skill_index, 0))}`)")
            return
        self._send(ex.update(self.robot.observation()))
        self._flush_events()

    def teardown(self) -> None:
        if self.execution is not None and not self.execution.finished and self.robot.ready:
            self._send(hold_command(self.robot.observation()))
        if self._ahead_thread is not None:  # it stops at its next skill (at most one skill's learning away)
            self._ahead_thread.join(timeout=AHEAD_JOIN_S)
