"""The answers to active-learning questions as labelled examples, read from a graph store's database.

Each answer the store took (`graph/answer/<id>`) is one example: the confirmed label of a span of one
demonstration, and that whole demonstration's samples as the store held them when the answer came (the
blocks of all its skills, joined in time order). `intap train --answers DB` learns from them. The database
is opened read-only, so this works while the store runs.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from services.graph_store import samples as smp
from services.graph_store.store import StoreError, read_blocks
from shared.recording import Recording


@dataclass(frozen=True)
class LabelledExample:
    """One answer: the span [t_start, t_end] of demonstration `demo_id` is the skill `label`."""

    demo_id: str
    label: str
    t_start: float
    t_end: float
    recording: Recording  # the demonstration's samples (meta: demo_id, question_id, kind, choice)


def load_examples(db: Path) -> list[LabelledExample]:
    """Every stored answer as a labelled example, in the order answered. Raises StoreError if `db` is not
    a graph store's database."""
    db = Path(db)
    if not db.is_file():
        raise StoreError(f"{db}: no such graph store database")
    try:
        conn = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.DatabaseError as e:
        raise StoreError(f"cannot open {db} read-only: {e}") from None
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "skill_data" not in tables:
            raise StoreError(f"{db} is not a graph store database")
        if "answers" not in tables:
            return []  # a store from before questions existed
        rows = conn.execute("SELECT question_id, demo_id, label, t_start, t_end, kind, choice, blocks FROM answers "
                            "ORDER BY at, rowid").fetchall()
        joined: dict[str, Recording] = {}
        examples = []
        for qid, demo, label, t0, t1, kind, choice, blocks in rows:
            if blocks not in joined:
                parts = read_blocks(conn, json.loads(blocks), f"{db}: the answer to question {qid}")
                parts.sort(key=lambda p: min((float(getattr(p, t)[0]) for t, _ in smp.STREAMS
                                              if len(getattr(p, t))), default=0.0))
                joined[blocks] = smp.join_samples(parts)
            rec = joined[blocks]
            meta = {"demo_id": demo, "question_id": qid, "kind": kind, "choice": choice}
            examples.append(LabelledExample(demo, label, float(t0), float(t1),
                                            Recording(rec.ft_t, rec.ft, rec.pose_t, rec.pose, rec.grip_t,
                                                      rec.grip, tools=list(rec.tools), meta=meta)))
        return examples
    except sqlite3.DatabaseError as e:
        raise StoreError(f"cannot read the answers in {db}: {e}") from None
    finally:
        conn.close()
