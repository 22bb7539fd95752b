"""SQLite persistence of the task graph: the skills, their samples, a persistent undo/redo history.

One file in WAL mode with `synchronous=FULL`; every change is one `BEGIN IMMEDIATE` transaction and a
method returns only after its commit, so an acknowledged edit survives a kill -9 (ARCHITECTURE.md section
9). One writer: an exclusive lock on `<db>.lock` keeps a second store off the same file. `PRAGMA
integrity_check` runs at open.

Tables: `skills` (the graph, by position), `skill_data` (sample blocks as raw float64 blobs, see
`samples.py`; a skill refers to the blocks whose concatenation is its data), `history` (each change as a
forward `Splice`; `meta.head` is the last applied one: undo applies its inverse, redo the next one; a new
change drops the redo branch), `replies` (first reply per idempotency key), `meta` (rev, head),
`questions` (the active-learning questions, see `questions.py`, with their state) and `answers` (each answer
as a labelled example: the confirmed label of a span, and the sample blocks of its whole demonstration,
which stay stored while an answer refers to them; read by `answers.load_examples`). An answer, its edit and
the question's new state are one transaction; an edit withdraws, in its transaction, the open questions it
made void, and `withdrawals` keeps which (per history entry, done or undone): undoing the edit reopens those
of them that stand again, redoing it withdraws them again (and reopens what its undo withdrew, e.g. the
questions of an appended demonstration whose append was undone). They go with the history entry.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import sqlite3
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

from services.graph_store import graph as g
from services.graph_store import questions as qs
from services.graph_store import samples as smp
from shared.recording import Recording

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2  # 2: questions and answers (a version-1 file gains the two tables)
_TABLES = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS skills (
    position INTEGER PRIMARY KEY, id TEXT NOT NULL, label TEXT NOT NULL, t_start REAL NOT NULL,
    t_end REAL NOT NULL, demo_id TEXT NOT NULL, data TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS skill_data (
    block TEXT PRIMARY KEY, ft_t BLOB NOT NULL, ft BLOB NOT NULL, pose_t BLOB NOT NULL, pose BLOB NOT NULL,
    grip_t BLOB NOT NULL, grip BLOB NOT NULL, tool TEXT);
CREATE TABLE IF NOT EXISTS history (seq INTEGER PRIMARY KEY, op TEXT NOT NULL, splice TEXT NOT NULL,
    at REAL NOT NULL);
CREATE TABLE IF NOT EXISTS replies (key TEXT PRIMARY KEY, request TEXT NOT NULL, reply TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS questions (id TEXT PRIMARY KEY, state TEXT NOT NULL, body TEXT NOT NULL,
    at REAL NOT NULL);
CREATE TABLE IF NOT EXISTS withdrawals (seq INTEGER NOT NULL, undone INTEGER NOT NULL, question_id TEXT NOT NULL,
    PRIMARY KEY (seq, undone, question_id));
CREATE TABLE IF NOT EXISTS answers (question_id TEXT PRIMARY KEY, demo_id TEXT NOT NULL, skill_id TEXT NOT NULL,
    label TEXT NOT NULL, t_start REAL NOT NULL, t_end REAL NOT NULL, kind TEXT NOT NULL, choice TEXT NOT NULL,
    blocks TEXT NOT NULL, at REAL NOT NULL);
"""
#: an answer's arguments besides the optional idempotency key `id`
ANSWER_FIELDS = ("choice",)
#: (skills of a new demonstration with their stored ids) -> the questions to ask about them
Asker = Callable[[list[dict[str, Any]]], list[qs.Question]]


class StoreError(ValueError):
    """The database cannot be used (locked by another store, corrupt, from a newer version)."""


class GraphStore:
    """The stored graph; all methods run on one thread (the service's worker)."""

    def __init__(self, path: str | os.PathLike[str], *, history_limit: int = 1000,
                 replies_limit: int = 10_000) -> None:
        self.path = Path(path)
        self.history_limit = history_limit
        self.replies_limit = replies_limit
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = open(f"{self.path}.lock", "w")  # held, with its flock, for the store's lifetime
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise StoreError(f"{self.path} is in use by another graph store (one writer only)") from None
        try:
            self._db = self._open()
            self.graph, self.rev, self.head = self._load()
            self.open = self._load_open()  # id -> open question, in the order asked
            self.changes: list[qs.Question] = []  # question state changes not yet taken (`take_changes`)
        except BaseException:
            self._lock.close()
            raise

    def _open(self) -> sqlite3.Connection:
        try:
            db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            problems = [r[0] for r in db.execute("PRAGMA integrity_check")]
            if problems != ["ok"]:
                db.close()
                raise StoreError(f"{self.path} failed the integrity check: {'; '.join(problems[:3])}")
            version = db.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                db.close()
                raise StoreError(f"{self.path} has store schema {version}; this build knows {SCHEMA_VERSION}")
            mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode != "wal":
                log.warning("%s: journal mode is %s, not WAL", self.path, mode)
            db.execute("PRAGMA synchronous=FULL")
            db.executescript(_TABLES)
            db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        except sqlite3.DatabaseError as e:
            raise StoreError(f"cannot use {self.path} as the graph store: {e}") from None
        return db

    def _load(self) -> tuple[g.Graph, int, int]:
        rows = self._db.execute("SELECT position, id, label, t_start, t_end, demo_id, data FROM skills "
                                "ORDER BY position").fetchall()
        if [r[0] for r in rows] != list(range(len(rows))):
            raise StoreError(f"{self.path}: skill positions are not 0..{len(rows) - 1}")
        graph = tuple(g.Skill(r[1], r[2], r[3], r[4], r[5], tuple(json.loads(r[6]))) for r in rows)
        meta = dict(self._db.execute("SELECT name, value FROM meta").fetchall())
        return graph, meta.get("rev", 0), meta.get("head", 0)

    def _load_open(self) -> dict[str, qs.Question]:
        rows = self._db.execute("SELECT body FROM questions WHERE state='open' ORDER BY rowid").fetchall()
        return {q.id: q for q in (qs.Question.from_row(json.loads(r[0])) for r in rows)}

    def close(self) -> None:
        self._db.close()
        self._lock.close()

    # ---- reading ---------------------------------------------------------------------------------
    def current(self) -> dict[str, Any]:
        """The `graph/current` payload."""
        return g.graph_msg(self.graph, self.rev)

    def samples(self, index: int) -> Recording | None:
        """The samples of skill `index` (its blocks joined), or None if it has none."""
        blocks = self.graph[index].data
        if not blocks:
            return None
        return smp.join_samples(read_blocks(self._db, blocks, f"{self.path}: skill {index}"))

    def demo_samples(self, demo_id: str) -> tuple[list[int], Recording | None]:
        """The positions of the skills the graph holds of demonstration `demo_id` (in time order) and their
        samples joined (None if none of them has samples): the demonstration as it is stored now, so a span
        edited out of the graph is not part of it."""
        at = sorted((i for i, s in enumerate(self.graph) if s.demo_id == demo_id), key=lambda i: self.graph[i].t_start)
        blocks = [b for i in at for b in self.graph[i].data]
        if not blocks:
            return at, None
        return at, smp.join_samples(read_blocks(self._db, blocks, f"{self.path}: demonstration {demo_id}"))

    def demos(self) -> list[str]:
        """The demonstrations the graph holds skills of, in the order of their first skill."""
        return list(dict.fromkeys(s.demo_id for s in self.graph))

    def open_questions(self) -> list[dict[str, Any]]:
        """The open questions as `graph/questions` payloads, in the order asked."""
        return [q.to_msg(self.graph) for q in self.open.values()]

    def question(self, question_id: str) -> qs.Question | None:
        """A question in any state, None if there never was one with this id."""
        if question_id in self.open:
            return self.open[question_id]
        row = self._db.execute("SELECT body FROM questions WHERE id=?", (question_id,)).fetchone()
        return qs.Question.from_row(json.loads(row[0])) if row else None

    def take_changes(self) -> list[dict[str, Any]]:
        """The question state changes (asked, answered, withdrawn) since the last call, as payloads."""
        changes, self.changes = self.changes, []
        return [q.to_msg(self.graph) for q in changes]

    def can_undo(self) -> bool:
        return self._entry(self.head) is not None

    def can_redo(self) -> bool:
        return self._entry(self.head + 1) is not None

    # ---- changing --------------------------------------------------------------------------------
    def edit(self, op: str, args: Mapping[str, Any]) -> dict[str, Any]:
        """Apply `graph/edit/<op>` with its wire arguments (an `id` makes it idempotent); the reply
        `{ok, rev, changed}` after commit. Raises `graph.EditError` and changes nothing on bad input."""
        args = g.check_args(op, args)  # the schema the page checks its edits with (shared.schema.EDIT_ARGS)
        key = args.get("id")
        request = json.dumps({"op": op, "args": {k: v for k, v in args.items() if k != "id"}},
                             sort_keys=True, default=repr)
        key = None if key is None else f"edit:{key}"  # apart from the keys of appended demonstrations
        with self._transaction():
            if key is not None:
                first = self._first_reply(key, request)
                if first is not None:
                    return first  # a repeat is answered as the first time, whatever the graph's rev is now
            g.check_rev(args, self.rev)
            reopen: tuple[int, bool] | None = None  # the questions to reopen: those withdrawn by (seq, undone)
            if op == "undo":
                seq = self.head
                reply = self._step(back=True)
                reopen, withdraw = (seq, False), (seq, True)
            elif op == "redo":
                reply = self._step(back=False)
                reopen, withdraw = (self.head, True), (self.head, False)
            else:
                new, inverse = g.apply_edit(self.graph, op, args)
                reply = self._record(op, new, inverse.inverted())
                withdraw = (self.head, False)
            if reply["changed"]:
                if reopen is not None:
                    self._reopen(*reopen)
                self._withdraw_void(*withdraw)
            if key is not None:
                self._db.execute("INSERT INTO replies (key, request, reply) VALUES (?, ?, ?)",
                                 (key, request, json.dumps(reply)))
                self._db.execute("DELETE FROM replies WHERE rowid <= (SELECT max(rowid) FROM replies) - ?",
                                 (self.replies_limit,))
        return reply

    def appended(self, demo_id: str) -> bool:
        """Whether this demonstration was appended before (it is never appended twice)."""
        row = self._db.execute("SELECT 1 FROM replies WHERE key=?", (f"final:{demo_id}",)).fetchone()
        return row is not None

    def append_demo(self, demo_id: str, skills: Sequence[Mapping[str, Any]],
                    samples: Sequence[Recording | None], ask: Asker | None = None) -> dict[str, Any]:
        """Append a final demonstration's skills (label, t_start, t_end) with their samples, once per
        demo_id (a repeat returns the first reply); `ask` gets the skills (their fields and the stored `id`)
        and returns the questions to store with them, in the same transaction."""
        key = f"final:{demo_id}"
        request = json.dumps({"op": "append", "demo_id": demo_id})
        with self._transaction():
            first = self._first_reply(key, request)
            if first is not None:
                return first
            new_skills = []
            for s, rec in zip(skills, samples, strict=True):
                blocks: tuple[str, ...] = ()
                if rec is not None and any(len(getattr(rec, t)) for t, _ in smp.STREAMS):
                    blocks = (self._put_block(rec),)
                new_skills.append(g.Skill(g.new_id(), g.parse_label(s["label"]), float(s["t_start"]),
                                          float(s["t_end"]), demo_id, blocks))
            new, inverse = g.append(self.graph, tuple(new_skills))
            reply = self._record("append", new, inverse.inverted())
            self._db.execute("INSERT INTO replies (key, request, reply) VALUES (?, ?, ?)",
                             (key, request, json.dumps(reply)))
            if ask is not None:
                for q in ask([{**s, "id": n.id} for s, n in zip(skills, new_skills, strict=True)]):
                    self._db.execute("INSERT INTO questions (id, state, body, at) VALUES (?, ?, ?, ?)",
                                     (q.id, q.state, json.dumps(q.to_row()), time.time()))
                    self.open[q.id] = q
                    self.changes.append(q)
        return reply

    def answer(self, question_id: str, args: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
        """Answer a question with `{choice[, id]}`: apply its edit (relabel, merge, or none for "keep"),
        mark it answered and store the labelled example, in one transaction. Returns the reply `{ok, rev,
        changed, question}` and the `graph/labelled` payload (None for a repeat). Raises `graph.EditError`
        (unknown_question, bad_choice, already_answered, withdrawn, bad_request) and changes nothing."""
        unknown = sorted(set(args) - {*ANSWER_FIELDS, "id"})
        if unknown:
            raise g.EditError("bad_request", f"answer: unknown field(s) {', '.join(map(str, unknown))}")
        if "choice" not in args:
            raise g.EditError("bad_request", "answer: missing field 'choice'")
        choice, key = args["choice"], g.parse_key(args.get("id"))
        if not isinstance(choice, str):
            raise g.EditError("bad_request", f"answer: 'choice' must be a string, got {type(choice).__name__}")
        request = json.dumps({"op": "answer", "question": question_id, "choice": choice})
        key = None if key is None else f"answer:{key}"
        with self._transaction():
            if key is not None:
                first = self._first_reply(key, request)
                if first is not None:
                    return first, None
            q = self.open.get(question_id)
            if q is None:
                return self._answered_before(question_id, choice), None
            if choice not in q.options:
                raise g.EditError("bad_choice", f"{choice!r} is not an option of question {question_id}; "
                                                f"options: {', '.join(q.options)}")
            index = qs.index_of(self.graph, q.skill_id)
            if q.kind == "label":
                new, inverse = g.relabel(self.graph, index, choice)
                confirmed_id = q.skill_id
            elif choice == "merge":
                new, inverse = g.merge_into(self.graph, index, qs.index_of(self.graph, q.into or ""))
                confirmed_id = q.into or ""
            else:
                new, inverse, confirmed_id = self.graph, g.Splice(index), q.skill_id
            reply = self._record(f"answer_{q.kind}", new, inverse.inverted())
            answered = replace(q, state="answered", choice=choice)
            del self.open[q.id]
            self._set_state(answered)
            confirmed = self.graph[qs.index_of(self.graph, confirmed_id)]
            labelled = {"question_id": q.id, "demo_id": q.demo_id, "skill_id": confirmed.id,
                        "label": confirmed.label, "t_start": confirmed.t_start, "t_end": confirmed.t_end,
                        "kind": q.kind, "choice": choice}
            blocks = [b for s in self.graph if s.demo_id == q.demo_id for b in s.data]
            self._db.execute(
                "INSERT INTO answers (question_id, demo_id, skill_id, label, t_start, t_end, kind, choice, "
                "blocks, at) VALUES (?,?,?,?,?,?,?,?,?,?)",
                (q.id, q.demo_id, confirmed.id, confirmed.label, confirmed.t_start, confirmed.t_end, q.kind,
                 choice, json.dumps(blocks), time.time()))
            if reply["changed"]:
                self._withdraw_void(self.head, False)
            reply["question"] = answered.to_msg(self.graph)
            if key is not None:
                self._db.execute("INSERT INTO replies (key, request, reply) VALUES (?, ?, ?)",
                                 (key, request, json.dumps(reply)))
        return reply, labelled

    # ---- internals -------------------------------------------------------------------------------
    @contextmanager
    def _transaction(self) -> Iterator[None]:
        """One durable transaction; the in-memory state is restored if it fails."""
        saved = (self.graph, self.rev, self.head, dict(self.open), list(self.changes))
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            self.graph, self.rev, self.head, self.open, self.changes = saved
            raise

    def _answered_before(self, question_id: str, choice: str) -> dict[str, Any]:
        """The reply to an answer for a question that is not open: the same choice again is a repeat."""
        q = self.question(question_id)
        if q is None:
            raise g.EditError("unknown_question", f"there is no question {question_id!r}")
        if q.state == "withdrawn":
            raise g.EditError("withdrawn", f"question {question_id} was withdrawn: its skill was edited")
        if q.choice != choice:
            raise g.EditError("already_answered", f"question {question_id} was answered {q.choice!r} before")
        return {"ok": True, "rev": self.rev, "changed": False, "question": q.to_msg(self.graph)}

    def _set_state(self, q: qs.Question) -> None:
        self._db.execute("UPDATE questions SET state=?, body=? WHERE id=?", (q.state, json.dumps(q.to_row()), q.id))
        self.changes.append(q)

    def _withdraw_void(self, seq: int, undone: bool) -> None:
        """Withdraw the open questions the graph no longer fits (their skill edited away or relabelled) after
        history entry `seq` was applied (or `undone`), and note them with it."""
        for q in [q for q in self.open.values() if not qs.stands(q, self.graph)]:
            del self.open[q.id]
            self._set_state(replace(q, state="withdrawn"))
            self._db.execute("INSERT OR REPLACE INTO withdrawals (seq, undone, question_id) VALUES (?, ?, ?)",
                             (seq, int(undone), q.id))

    def _reopen(self, seq: int, undone: bool) -> None:
        """Reopen the questions history entry `seq` (or its undoing) withdrew, those that stand again."""
        rows = self._db.execute("SELECT question_id FROM withdrawals WHERE seq=? AND undone=? ORDER BY rowid",
                                (seq, int(undone))).fetchall()
        self._db.execute("DELETE FROM withdrawals WHERE seq=? AND undone=?", (seq, int(undone)))
        for (question_id,) in rows:
            q = self.question(question_id)
            if q is not None and q.state == "withdrawn" and qs.stands(q, self.graph):
                reopened = replace(q, state="open")
                self.open[q.id] = reopened
                self._set_state(reopened)

    def _first_reply(self, key: str, request: str) -> dict[str, Any] | None:
        row = self._db.execute("SELECT request, reply FROM replies WHERE key=?", (key,)).fetchone()
        if row is None:
            return None
        if row[0] != request:
            raise g.EditError("id_reused", f"idempotency key {key.partition(':')[2]!r} was used before "
                                           "for a different edit")
        return json.loads(row[1])

    def _put_block(self, rec: Recording) -> str:
        block = g.new_id()
        blobs = smp.to_blobs(rec)
        tool = rec.tools[0][1] if rec.tools else None
        self._db.execute(
            "INSERT INTO skill_data (block, ft_t, ft, pose_t, pose, grip_t, grip, tool) "
            "VALUES (?,?,?,?,?,?,?,?)",
            (block, *(blobs[n] for n in smp.COLUMNS), json.dumps(tool) if tool is not None else None))
        return block

    def _entry(self, seq: int) -> g.Splice | None:
        row = self._db.execute("SELECT splice FROM history WHERE seq=?", (seq,)).fetchone()
        return g.Splice.from_row(json.loads(row[0])) if row else None

    def _record(self, op: str, new: g.Graph, forward: g.Splice) -> dict[str, Any]:
        """Persist a new change (dropping the redo branch) and return the reply."""
        if not forward:
            return {"ok": True, "rev": self.rev, "changed": False}
        dropped = self._db.execute("DELETE FROM history WHERE seq > ?", (self.head,)).rowcount
        self._db.execute("DELETE FROM withdrawals WHERE seq > ?", (self.head,))
        self.head += 1
        self._db.execute("INSERT INTO history (seq, op, splice, at) VALUES (?, ?, ?, ?)",
                         (self.head, op, json.dumps(forward.to_row()), time.time()))
        dropped += self._db.execute("DELETE FROM history WHERE seq <= ?",
                                    (self.head - self.history_limit,)).rowcount
        self._db.execute("DELETE FROM withdrawals WHERE seq <= ?", (self.head - self.history_limit,))
        self._write(new, forward.start)
        if dropped:
            self._collect_blocks()
        return {"ok": True, "rev": self.rev, "changed": True}

    def _step(self, back: bool) -> dict[str, Any]:
        seq = self.head if back else self.head + 1
        forward = self._entry(seq)
        if forward is None:
            what = "undo" if back else "redo"
            raise g.EditError(f"nothing_to_{what}", f"there is nothing to {what}")
        splice = forward.inverted() if back else forward
        self.head = seq - 1 if back else seq
        self._write(splice.apply(self.graph), splice.start)
        return {"ok": True, "rev": self.rev, "changed": True}

    def _write(self, new: g.Graph, start: int) -> None:
        """Rewrite the skills from position `start` on, bump the revision, keep the head."""
        self._db.execute("DELETE FROM skills WHERE position >= ?", (start,))
        self._db.executemany(
            "INSERT INTO skills (position, id, label, t_start, t_end, demo_id, data) VALUES (?,?,?,?,?,?,?)",
            [(i, s.id, s.label, s.t_start, s.t_end, s.demo_id, json.dumps(list(s.data)))
             for i, s in enumerate(new[start:], start)])
        self.rev += 1
        self._db.executemany("INSERT OR REPLACE INTO meta (name, value) VALUES (?, ?)",
                             [("rev", self.rev), ("head", self.head)])
        self.graph = new

    def _collect_blocks(self) -> None:
        """Delete sample blocks no skill of the graph or the history refers to any more."""
        used = {b for s in self.graph for b in s.data}
        for (text,) in self._db.execute("SELECT blocks FROM answers"):
            used.update(json.loads(text))
        for (text,) in self._db.execute("SELECT splice FROM history"):
            row = json.loads(text)
            used.update(b for side in ("removed", "inserted") for s in row[side] for b in s["data"])
        stored = [r[0] for r in self._db.execute("SELECT block FROM skill_data")]
        gone = [(b,) for b in stored if b not in used]
        self._db.executemany("DELETE FROM skill_data WHERE block=?", gone)
        if gone:
            log.info("dropped %d sample blocks no longer referenced", len(gone))


def read_blocks(db: sqlite3.Connection, blocks: Sequence[str], what: str) -> list[Recording]:
    """The stored sample blocks, in the order given; StoreError naming `what` if one is missing."""
    parts = []
    for block in blocks:
        row = db.execute("SELECT ft_t, ft, pose_t, pose, grip_t, grip, tool FROM skill_data WHERE block=?",
                         (block,)).fetchone()
        if row is None:
            raise StoreError(f"{what}: sample block {block} is missing")
        parts.append(smp.from_blobs(dict(zip(smp.COLUMNS, row[:6], strict=True)),
                                    json.loads(row[6]) if row[6] else None))
    return parts
