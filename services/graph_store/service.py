"""The graph-store service: Zenoh wiring of the stored task graph (ARCHITECTURE.md section 3).

Queryables `graph/current`, `graph/edit/<op>` and `skills/<index>`; `graph/current` is also published after
every change (and once at start). Active learning (issue 8, `questions.py`): when a demonstration is appended,
the questions about it are stored with it and published on `graph/questions`, one message per state change
(open, answered, withdrawn); `graph/questions` is also a queryable giving the open ones; `graph/answer/<id>`
answers one (its edit is one undoable change) and publishes the confirmed label on `graph/labelled`.
`graph/keyframes` gives the time-line view of a stored demonstration (issue 24: the keyframes of
`shared.keyframes` from its skills' samples, beside the skills). The robot streams of a demonstration (by
time: from its `teach/state` recording=true to recording=false, since Zenoh keeps the order per key only) are
buffered; when `graph/final` for that demo arrives and the streams have passed its end, its skills are
appended with their slices of the samples. The robot streams are judged by their times (`shared.clock`: an
outlier is rejected and counted); when the robot's clock restarts, the recent samples of the old time line are
dropped and a recording open then ends at its last sample (the segmenter closes it the same way), so a
demonstration started soon after the restart has its own samples. A store that hears of a demonstration late
(it restarted in the middle of one) asks `teach/samples/*` (the segmenter) for the samples it missed
(`shared.demo_samples`), and answers `teach/samples/graph-store` with what it buffers, for a segmenter that
restarted. All logic is in `graph.py`, `store.py` and `samples.py`.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.graph_store import graph as g
from services.graph_store import questions as qs
from services.graph_store import samples as smp
from services.graph_store.store import GraphStore
from shared import demo_samples, keyframes, keys, schema
from shared.service import QueryError, Service
from shared.session import SessionSettings, settings_from_args
from shared.skills import skill_number
from shared.streams import PreRoll

#: the robot streams buffered during a demonstration (robot/tool: announcements, not ordered by time)
ROBOT_STREAMS: tuple[str, ...] = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER)
BUFFERED_KEYS: tuple[str, ...] = (*ROBOT_STREAMS, keys.ROBOT_TOOL)


def default_db(env: dict[str, str] | None = None) -> Path:
    """`$INTAP_DATA/graph.db`, INTAP_DATA defaulting to ~/.local/share/intap."""
    env = dict(os.environ if env is None else env)
    return Path(env.get("INTAP_DATA") or Path.home() / ".local/share/intap") / "graph.db"


@dataclass
class StoreSettings:
    """How the graph store keeps its data; each field has a flag of `intap graph-store`."""

    db: Path = field(default_factory=default_db)  # the SQLite file (--db; default $INTAP_DATA/graph.db)
    history_limit: int = 1000  # undo steps kept (--history-limit)
    final_grace_s: float = 1.0  # how long a graph/final waits for samples up to its end still on their way
    keep_unfinished_s: float = 300.0  # a recorded demo whose graph/final never comes is dropped after this
    max_samples: int = 1_000_000  # per stream and demonstration, 33 min at 500 Hz (--max-samples)
    preroll: int = 3000  # latest robot samples kept outside recordings (a teach/state may come late)
    ask_margin: float = qs.ASK_MARGIN  # label questions when the top two scores are closer than this
    max_questions: int = qs.MAX_PER_DEMO  # questions per demonstration, 0: ask none (--max-questions)


class GraphStoreService(Service):
    name = "graph-store"
    tick_period = 0.1

    def __init__(self, settings: SessionSettings | None = None, store: StoreSettings | None = None) -> None:
        super().__init__(settings)
        self.store_settings = store or StoreSettings()
        self.store: GraphStore | None = None
        self.buffers: dict[str, smp.DemoBuffer] = {}  # demo_id -> its samples (recording or awaiting final)
        self.ended: dict[str, float] = {}  # demo_id -> monotonic time its recording ended
        self.pending: dict[str, tuple[dict[str, Any], float]] = {}  # demo_id -> (graph/final, since)
        self.preroll = PreRoll(max_messages=self.store_settings.preroll)
        self.tool: dict[str, Any] | None = None
        self.time_line = 0  # the robot clock's restarts seen (DemoBuffer.line)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        d = StoreSettings
        parser.add_argument("--db", type=Path, help="the SQLite file (default $INTAP_DATA/graph.db, "
                            "INTAP_DATA defaulting to ~/.local/share/intap)")
        parser.add_argument("--history-limit", type=int, default=d.history_limit,
                            help="undo steps kept (default %(default)s)")
        parser.add_argument("--max-samples", type=int, default=d.max_samples,
                            help="samples buffered per stream and demonstration (default %(default)s)")
        parser.add_argument("--max-questions", type=int, default=d.max_questions,
                            help="active-learning questions per demonstration, 0: none (default %(default)s)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> GraphStoreService:
        if args.history_limit < 1 or args.max_samples < 1:
            raise ValueError("--history-limit and --max-samples must be at least 1")
        if args.max_questions < 0:
            raise ValueError("--max-questions must be 0 or more")
        store = StoreSettings(history_limit=args.history_limit, max_samples=args.max_samples,
                              max_questions=args.max_questions)
        if args.db is not None:
            store.db = args.db
        return cls(settings_from_args(args), store)

    # ---- lifecycle -------------------------------------------------------------------------------
    def setup(self) -> None:
        self.store = GraphStore(self.store_settings.db, history_limit=self.store_settings.history_limit)
        self.log.info("graph store %s: rev %d, %d skills", self.store.path, self.store.rev,
                      len(self.store.graph))
        for key in BUFFERED_KEYS:
            self.subscribe(key, self.on_robot, time_checked=key in ROBOT_STREAMS)
        self.subscribe(keys.TEACH_STATE, self.on_teach_state)
        self.subscribe(keys.GRAPH_FINAL, self.on_final)
        self.queryable(keys.GRAPH_CURRENT, self.query_current)
        self.queryable(keys.edit("*"), self.query_edit, acts=True)
        self.queryable(keys.skill("*"), self.query_skill)
        self.queryable(keys.GRAPH_KEYFRAMES, self.query_keyframes)
        self.queryable(keys.GRAPH_QUESTIONS, self.query_questions)
        self.queryable(keys.teach_samples(self.name), self.query_samples)
        self.queryable(keys.answer("*"), self.query_answer, acts=True)
        self.publish(keys.GRAPH_CURRENT, self.store.current())

    def teardown(self) -> None:
        if self.store is not None:
            self.store.close()

    def health_details(self) -> dict[str, Any]:
        st = self.store
        return {
            "db": str(self.store_settings.db),
            "rev": st.rev if st else None,
            "skills": len(st.graph) if st else None,
            "can_undo": st.can_undo() if st else False,
            "can_redo": st.can_redo() if st else False,
            "recording": [d for d, b in self.buffers.items() if b.t1 is None],
            "buffered_samples": sum(map(len, self.buffers.values())),
            "awaiting_final": sorted(self.ended),
            "pending_final": sorted(self.pending),
            "open_questions": len(st.open) if st else None,
        }

    # ---- samples of demonstrations ---------------------------------------------------------------
    def on_robot(self, msg: dict[str, Any]) -> None:
        key = msg["_key"]
        if key == keys.ROBOT_TOOL:
            self.tool = smp.tool_info(msg)
        else:
            self.preroll.append((key, msg))
        for buf in self.buffers.values():
            if buf.line == self.time_line and buf.offer(key, msg) == "full":
                self.counters[f"rejected.{key}.full"] += 1

    def on_clock_restart(self) -> None:
        """The recent samples are of the old time line: dropped; a recording open then ends at its last sample."""
        self.time_line += 1
        self.preroll.clear()
        for demo, b in self.buffers.items():
            if b.t1 is None:
                b.close(max(b.seen.values(), default=b.t0))
                self.ended[demo] = time.monotonic()
                self.counters["demos_cut_by_restart"] += 1
                self.log.warning("demonstration %s: the robot's clock restarted before its end; its samples end "
                                 "at t=%.3f s", demo, b.t1)

    def on_teach_state(self, msg: dict[str, Any]) -> None:
        demo, t = msg["demo_id"], msg["t"]
        buf = self.buffers.get(demo)
        if msg["recording"]:
            if buf is not None or self.store.appended(demo):
                return  # a repeated state
            for other, b in self.buffers.items():
                if b.t1 is None:  # a recording whose end we missed ends here
                    b.close(t)
                    self.ended[other] = time.monotonic()
            t0 = msg.get("t_start", t)
            buf = self.buffers[demo] = smp.DemoBuffer(demo, t0, self.tool, self.store_settings.max_samples,
                                                      self.time_line)
            for key, sample in self.preroll:
                buf.offer(key, sample)
            self.log.info("buffering the samples of demonstration %s", demo)
            if t - t0 > demo_samples.MISSED_S and demo_samples.missed(t0, buf.first()):
                self._fill(buf, late=t)
        elif buf is not None and buf.t1 is None:
            buf.close(t)
            self.ended[demo] = time.monotonic()
        self._store_ready()

    def on_final(self, msg: dict[str, Any]) -> None:
        if self.store.appended(msg["demo_id"]):
            self.counters["duplicate_final"] += 1
            self.log.info("demonstration %s was stored before; graph/final ignored", msg["demo_id"])
            return
        self.pending[msg["demo_id"]] = (msg, time.monotonic())
        self._store_ready()

    def on_tick(self) -> None:
        self._store_ready()
        now = time.monotonic()
        for demo, since in list(self.ended.items()):
            if demo not in self.pending and now - since > self.store_settings.keep_unfinished_s:
                self.log.warning("demonstration %s: no graph/final came; dropping its samples", demo)
                self.counters["dropped.unfinished_demo"] += 1
                del self.ended[demo], self.buffers[demo]

    def _store_ready(self) -> None:
        """Append each pending graph/final whose samples are all in (or that waited long enough)."""
        now = time.monotonic()
        for demo, (msg, since) in list(self.pending.items()):
            buf = self.buffers.get(demo)
            until = max((s["t_end"] for s in msg["skills"]), default=0.0)
            waited = now - since > self.store_settings.final_grace_s
            if buf is not None and not buf.complete(until) and not waited:
                continue
            del self.pending[demo]
            self._append(msg, self.buffers.pop(demo, None))
            self.ended.pop(demo, None)

    def _fill(self, buf: smp.DemoBuffer, late: float | None = None) -> None:
        """Heard of demonstration `buf` late (this store restarted, or started after it began): the samples it
        missed, asked of the services that buffer it (the segmenter); what nobody holds is logged and counted."""
        first = buf.first_per_stream(default=late)
        held, problems = demo_samples.fetch(self.session, buf.demo_id, not_from=self.name)
        for p in problems:
            self.log.warning("demonstration %s: asking for the samples missed: %s", buf.demo_id, p)
        n = buf.add_earlier(demo_samples.before(held.rec, first)) if held is not None else 0
        if n:
            self.counters["demos_filled"] += 1
            self.log.warning("demonstration %s began at t=%.3f s before this store heard of it: %d samples taken "
                             "from %s", buf.demo_id, buf.t0, n, held.service)
        start = buf.first()
        if demo_samples.missed(buf.t0, start):
            buf.missing_until = start if start is not None else late
            self.counters["demos_missing_samples"] += 1
            self.log.warning("demonstration %s: no samples of t=%.3f..%s s (the store was not running then, and "
                             "no service held them): the skills there are stored without samples", buf.demo_id,
                             buf.t0, "?" if buf.missing_until is None else f"{buf.missing_until:.3f}")

    def query_samples(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """`teach/samples/graph-store`: the samples buffered of a demonstration in progress (or awaiting its
        graph/final), for a segmenter that joined it late."""
        buf = self.buffers.get(args["demo_id"])
        if buf is None:
            raise QueryError("unknown_demo", f"the graph store buffers no demonstration {args['demo_id']!r}")
        return demo_samples.samples_reply(buf.demo_id, buf.t0, buf.recording())

    def _append(self, msg: dict[str, Any], buf: smp.DemoBuffer | None) -> None:
        demo = msg["demo_id"]
        skills = msg["skills"]
        if buf is None:  # this store did not hear of the demonstration at all: asked of those that did
            held, problems = demo_samples.fetch(self.session, demo, not_from=self.name)
            for p in problems:
                self.log.warning("demonstration %s: asking for its samples: %s", demo, p)
            if held is not None:
                buf = smp.DemoBuffer(demo, held.rec.t0 if held.first < float("inf") else 0.0, None,
                                     self.store_settings.max_samples, self.time_line)
                buf.add_earlier(held.rec)
                self.counters["demos_filled"] += 1
                self.log.warning("demonstration %s: its samples taken from %s (this store did not buffer it)",
                                 demo, held.service)
        if buf is None:
            self.counters["final_without_samples"] += 1
            self.log.warning("demonstration %s: no samples were buffered; its skills will have no data", demo)
            parts: list[Any] = [None] * len(skills)
        else:
            rec = buf.recording()
            parts = [smp.slice_samples(rec, s["t_start"], s["t_end"]) for s in skills]
        empty = [i for i, p in enumerate(parts) if p is None or not (len(p.ft_t) or len(p.pose_t))]
        if empty:
            self.counters["skills_without_samples"] += len(empty)
            why = ("this store was not running when they were demonstrated, and no service held their samples"
                   if buf is None or buf.missing_until is not None else "no robot samples arrived in their spans")
            self.log.warning("demonstration %s: skill(s) %s stored without samples (%s): they cannot be executed",
                             demo, ", ".join(str(i + 1) for i in empty), why)
        cfg = self.store_settings
        reply = self.store.append_demo(demo, skills, parts,
                                       lambda new: qs.ask(new, demo, cfg.ask_margin, cfg.max_questions))
        self.log.info("demonstration %s: %d skills appended (rev %d), %d questions", demo, len(skills),
                      reply["rev"], len(self.store.changes))
        self._published()

    def _published(self, graph: bool = True) -> None:
        """Publish the graph (after a change) and the question state changes."""
        if graph:
            self.publish(keys.GRAPH_CURRENT, self.store.current())
        for q in self.store.take_changes():
            self.publish(keys.GRAPH_QUESTIONS, q)

    # ---- queries ---------------------------------------------------------------------------------
    def _refuse(self, e: g.EditError) -> QueryError:
        self.counters[f"refused.{e.code}"] += 1
        return QueryError(e.code, e.message)

    def query_current(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        return self.store.current()

    def query_edit(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        op = key.rsplit("/", 1)[-1]
        try:
            reply = self.store.edit(op, args)
        except g.EditError as e:
            raise self._refuse(e) from None
        if reply["changed"]:
            self._published()
        return schema.EDIT_REPLY(reply, key)  # the reply the page checks it against

    def query_questions(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """`{questions: [the open questions]}` for late joiners (the page, `intap ask`)."""
        return {"questions": self.store.open_questions()}

    def query_answer(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """Answer question `graph/answer/<id>` with `{choice[, id]}`: `{ok, rev, changed, question}`."""
        try:
            reply, labelled = self.store.answer(key.rsplit("/", 1)[-1], args)
        except g.EditError as e:
            raise self._refuse(e) from None
        if labelled is not None:
            self.log.info("question %s answered %r: %s is %s", reply["question"]["id"], labelled["choice"],
                          labelled["skill_id"], labelled["label"])
            self.publish(keys.GRAPH_LABELLED, labelled)
        self._published(graph=reply["changed"])
        return reply

    def query_skill(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """One skill's data for execution: its Skill fields, `rev`, `has_data`, the samples as lists
        (ft_t [N], ft [N][6], pose_t [M], pose [M][7], grip_t [K], grip [K][2]) and `tool`."""
        try:
            index = g.parse_index(key.rsplit("/", 1)[-1], "skills/<index>")
            g.check_rev(args, self.store.rev)
            if index >= len(self.store.graph):
                raise g.EditError("bad_index", f"there is no skill {skill_number(index)} (index {index}); "
                                                  f"the graph has {len(self.store.graph)}")
        except g.EditError as e:
            raise self._refuse(e) from None
        skill = self.store.graph[index]
        rec = self.store.samples(index)
        return {**skill.to_msg(index), "rev": self.store.rev, "has_data": rec is not None,
                **smp.samples_msg(rec)}

    def query_keyframes(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """`graph/keyframes` `{demo_id?, position_tol?, rotation_tol?}`: the time-line view (TBTG) of a stored
        demonstration (default: the last one the graph holds skills of), `schema.KEYFRAMES_REPLY`."""
        demos = self.store.demos()
        demo = args.get("demo_id", demos[-1] if demos else None)
        try:
            if demo is None:
                raise g.EditError("no_demo", "the stored graph is empty: there is no demonstration to show as "
                                             "a time line; teach one first")
            if demo not in demos:
                shown = ", ".join(demos[-5:]) or "none"
                raise g.EditError("unknown_demo", f"the stored graph holds no skill of demonstration {demo!r} "
                                                  f"(its demonstrations, the last 5: {shown}); query one of those")
            at, rec = self.store.demo_samples(demo)
            if rec is None or not len(rec.pose_t):
                raise g.EditError("no_samples", f"demonstration {demo!r} is stored without pose samples (the store "
                                                "did not hear them): it has no path to take keyframes from")
        except g.EditError as e:
            raise self._refuse(e) from None
        pos_tol = args.get("position_tol", keyframes.POSITION_TOL_M)
        rot_tol = args.get("rotation_tol", keyframes.ROTATION_TOL_RAD)
        frames = keyframes.keyframes(rec, pos_tol, rot_tol)
        self.counters["keyframes_served"] += 1
        return schema.KEYFRAMES_REPLY({
            "demo_id": demo, "rev": self.store.rev, "position_tol": pos_tol, "rotation_tol": rot_tol,
            "t_start": float(rec.pose_t[0]), "t_end": float(rec.pose_t[-1]),
            "keyframes": [k.to_msg() for k in frames], "demos": demos,
            "skills": [{"index": i, "label": self.store.graph[i].label, "t_start": self.store.graph[i].t_start,
                        "t_end": self.store.graph[i].t_end} for i in at]})
