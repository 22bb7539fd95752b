"""Client side of the active-learning questions over Zenoh: list the open ones, wait for one, answer one.

Used by `intap ask` and the demo (which answers the merge question of its forceful set-down instead of
editing the graph itself).
"""

from __future__ import annotations

import time
import uuid
from typing import Any

import zenoh

from shared import keys
from shared.service import RemoteError, call

#: attempts of one answer (same idempotency key) when no reply came
ATTEMPTS = 3


def open_questions(session: zenoh.Session, timeout: float = 5.0) -> list[dict[str, Any]]:
    """The open questions (`graph/questions` payloads), in the order asked; RemoteError if no store replies."""
    return list(call(session, keys.GRAPH_QUESTIONS, {}, timeout=timeout)["questions"])


def wait_question(session: zenoh.Session, kind: str | None = None, demo_id: str | None = None,
                  timeout: float = 30.0, poll_s: float = 0.2) -> dict[str, Any]:
    """The first open question of this kind (and demonstration), waiting up to `timeout` seconds for one
    (TimeoutError). Polls the queryable, so a question asked before the call is found too."""
    end = time.monotonic() + timeout
    while True:
        try:
            for q in open_questions(session, timeout=max(0.5, min(5.0, end - time.monotonic()))):
                if (kind is None or q["kind"] == kind) and (demo_id is None or q["demo_id"] == demo_id):
                    return q
        except RemoteError as e:
            if e.code not in ("no_reply", "timeout"):
                raise
        if time.monotonic() > end:
            what = " ".join(x for x in (kind, "question") if x) + (f" about demonstration {demo_id}" if demo_id else "")
            raise TimeoutError(f"no open {what} within {timeout:g} s")
        time.sleep(poll_s)


def answer(session: zenoh.Session, question_id: str, choice: str, timeout: float = 5.0,
           key: str | None = None) -> dict[str, Any]:
    """Answer a question: the reply `{ok, rev, changed, question}`. Retried with the same idempotency key
    when no reply came; an error reply raises RemoteError (unknown_question, bad_choice, already_answered,
    withdrawn, bad_request)."""
    args = {"choice": choice, "id": key or uuid.uuid4().hex}
    attempt = 1
    while True:
        try:
            return call(session, keys.answer(question_id), args, timeout=timeout)
        except RemoteError as e:
            if e.code not in ("no_reply", "timeout") or attempt == ATTEMPTS:
                raise
        attempt += 1
        time.sleep(0.2)


def answer_open(session: zenoh.Session, kind: str, choice: str, demo_id: str | None = None,
                timeout: float = 5.0) -> list[dict[str, Any]]:
    """Answer every open question of this kind (and demonstration) with `choice`, e.g. the demo merging its
    surplus Presses: ("merge", "merge", demo_id). Lists anew after each answer (an answer may withdraw
    another question); returns the replies in order."""
    replies: list[dict[str, Any]] = []
    while True:
        todo = [q for q in open_questions(session, timeout) if q["kind"] == kind
                and (demo_id is None or q["demo_id"] == demo_id)]
        if not todo:
            return replies
        replies.append(answer(session, todo[0]["id"], choice, timeout))
