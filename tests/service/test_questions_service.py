"""Active-learning questions over a real Zenoh router and SQLite: asked on graph/final, published on graph/questions,
answered on graph/answer/<id> (error replies for bad answers), graph/labelled, persistence, `intap ask`, and the
live cell -> segmenter -> store teaching loop with a forceful set-down."""

from __future__ import annotations

import json
import time
from typing import Any

import pytest

from cli.main import main as intap
from services.graph_store import ask
from services.graph_store.answers import load_examples
from services.graph_store.service import GraphStoreService, StoreSettings
from services.segmenter.service import DEFAULT_MODEL, SegmenterService
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.service import RemoteError, call, subscribe_valid
from shared.session import open_session
from tests.conftest import serving, wait_for
from tests.service.test_graph_store_service import running

pytestmark = pytest.mark.slow

AMBIGUOUS = {"slide": 0.44, "contour": 0.41, "press": 0.1, "peg_in_hole": 0.05}


def put(session, key: str, msg: dict[str, Any]) -> None:
    session.put(key, schema.encode(key, msg))


def teach(session, demo: str, spans: list[tuple[str, float, float, dict | None]], rate: float = 50.0) -> None:
    """One demonstration as the cell and the segmenter publish it: teach/state, the robot streams over the
    spans' time, teach/state again, then graph/final with the spans (and their scores)."""
    t0, t1 = spans[0][1], spans[-1][2]
    put(session, keys.TEACH_STATE, {"t": t0, "recording": True, "demo_id": demo})
    time.sleep(0.1)
    for i in range(int((t1 - t0) * rate) + 1):
        t = t0 + i / rate
        put(session, keys.ROBOT_FT, {"t": t, "f": [float(i), 0, 1], "tau": [0, 0, 0]})
        put(session, keys.ROBOT_POSE, {"t": t, "p": [t, 0, 0], "q": [1, 0, 0, 0]})
        put(session, keys.ROBOT_GRIPPER, {"t": t, "width": 0.0, "status": 1})
    put(session, keys.TEACH_STATE, {"t": t1, "recording": False, "demo_id": demo})
    skills = []
    for i, (label, a, b, scores) in enumerate(spans):
        s = {"index": i, "id": f"{demo}-{i}", "label": label, "t_start": a, "t_end": b, "status": "final",
             "demo_id": demo}
        if scores:
            s |= {"scores": scores, "score": max(scores.values())}
        skills.append(s)
    put(session, keys.GRAPH_FINAL, {"demo_id": demo, "skills": skills})


def collect(session, key: str) -> tuple[list[dict[str, Any]], Any]:
    got: list[dict[str, Any]] = []
    return got, subscribe_valid(session, key, got.append)


def labels(session) -> list[str]:
    return [s["label"] for s in call(session, keys.GRAPH_CURRENT)["skills"]]


def test_an_ambiguous_slide_yields_a_label_question_and_its_answer_is_stored(zsettings, client, tmp_path):
    db = tmp_path / "graph.db"
    with running(zsettings, db):
        published, sub_q = collect(client, keys.GRAPH_QUESTIONS)
        labelled, sub_l = collect(client, keys.GRAPH_LABELLED)
        time.sleep(0.3)
        teach(client, "d1", [("move", 1.0, 3.0, None), ("slide", 3.0, 5.0, AMBIGUOUS), ("move", 5.0, 6.0, None)])
        wait_for(lambda: len(published) == 1, 5)
        q = published[0]
        assert (q["kind"], q["skill_index"], q["state"], q["demo_id"]) == ("label", 1, "open", "d1")
        assert q["options"] == ["slide", "contour"] and q["scores"] == {"slide": 0.44, "contour": 0.41}
        assert q["skill_id"] == call(client, keys.GRAPH_CURRENT)["skills"][1]["id"]
        assert "Slide or Contour" in q["text"]
        assert ask.open_questions(client) == [q]  # the queryable, for late joiners

        reply = ask.answer(client, q["id"], "contour")
        assert reply["ok"] and reply["changed"] and reply["question"]["state"] == "answered"
        assert labels(client) == ["move", "contour", "move"]
        wait_for(lambda: len(published) == 2 and len(labelled) == 1, 5)
        assert (published[1]["state"], published[1]["choice"]) == ("answered", "contour")
        assert labelled[0] == {"question_id": q["id"], "demo_id": "d1", "skill_id": q["skill_id"],
                               "label": "contour", "t_start": 3.0, "t_end": 5.0, "kind": "label", "choice": "contour"}
        assert ask.open_questions(client) == []
        # read while the store runs: the answer as a labelled example with the demonstration's samples
        (ex,) = load_examples(db)
        assert (ex.demo_id, ex.label, ex.t_start, ex.t_end) == ("d1", "contour", 3.0, 5.0)
        assert ex.recording.ft_t[0] == 1.0 and ex.recording.ft_t[-1] == pytest.approx(6.0)
        assert len(ex.recording.ft_t) == 251
        edit = call(client, keys.edit("undo"), {})  # the answer's relabel is one undoable edit
        assert edit["ok"] and labels(client) == ["move", "slide", "move"]
        sub_q.undeclare()
        sub_l.undeclare()


def test_bad_answers_get_error_replies_counted_and_change_nothing(zsettings, client, tmp_path):
    with running(zsettings, tmp_path / "graph.db"):
        teach(client, "d1", [("move", 1.0, 3.0, None), ("press", 3.0, 3.8, None), ("place", 3.8, 4.3, None),
                             ("move", 4.3, 6.0, None)])
        wait_for(lambda: len(ask.open_questions(client)) == 1, 5)
        (q,) = ask.open_questions(client)
        assert q["kind"] == "merge" and q["text"] == "Was the short Press before Place meant? Merge it into Move?"
        before = call(client, keys.GRAPH_CURRENT)
        tried = [("0123abcd", {"choice": "merge"}, "unknown_question"),
                 (q["id"], {"choice": "slide"}, "bad_choice"),
                 (q["id"], {}, "bad_request"),
                 (q["id"], {"choice": "merge", "extra": 1}, "bad_request")]
        for qid, args, code in tried:
            with pytest.raises(RemoteError) as e:
                call(client, keys.answer(qid), args)
            assert e.value.code == code, (qid, args, e.value.message)
        with pytest.raises(RemoteError, match="'contour' is not an option of question .*; options: merge, keep"):
            call(client, keys.answer(q["id"]), {"choice": "contour"})
        assert call(client, keys.GRAPH_CURRENT) == before and ask.open_questions(client) == [q]
        counters = call(client, keys.service_health("graph-store"))["counters"]
        assert counters["refused.unknown_question"] == 1 and counters["refused.bad_choice"] == 2
        assert counters["refused.bad_request"] == 2
        # answered: "merge" merges as one edit, one undo restores; a different second answer is refused
        reply = ask.answer(client, q["id"], "merge")
        assert labels(client) == ["move", "place", "move"] and reply["rev"] == before["rev"] + 1
        with pytest.raises(RemoteError) as e:
            ask.answer(client, q["id"], "keep")
        assert e.value.code == "already_answered"
        assert ask.answer(client, q["id"], "merge")["changed"] is False  # the same answer again: a repeat
        call(client, keys.edit("undo"), {})
        assert labels(client) == ["move", "press", "place", "move"]
        assert call(client, keys.service_health("graph-store"))["open_questions"] == 0


def test_open_questions_survive_a_store_restart_and_an_edit_withdraws_one(zsettings, client, tmp_path):
    db = tmp_path / "graph.db"
    with running(zsettings, db):
        teach(client, "d1", [("move", 1.0, 3.0, None), ("slide", 3.0, 5.0, AMBIGUOUS), ("move", 5.0, 6.0, None),
                             ("press", 6.0, 6.9, None), ("place", 6.9, 7.4, None)])
        wait_for(lambda: len(ask.open_questions(client)) == 2, 5)
        before = ask.open_questions(client)
    with running(zsettings, db):
        wait_for(lambda: _questions_or_none(client) is not None, 20)
        assert ask.open_questions(client) == before
        published, sub = collect(client, keys.GRAPH_QUESTIONS)
        time.sleep(0.3)
        call(client, keys.edit("relabel"), {"index": 1, "label": "contour"})  # answered by editing instead
        wait_for(lambda: len(published) == 1, 5)
        assert (published[0]["id"], published[0]["state"]) == (before[0]["id"], "withdrawn")
        assert [x["kind"] for x in ask.open_questions(client)] == ["merge"]
        with pytest.raises(RemoteError) as e:
            ask.answer(client, before[0]["id"], "slide")
        assert e.value.code == "withdrawn"
        call(client, keys.edit("undo"), {})  # the edit undone: its question is asked again
        wait_for(lambda: len(published) == 2, 5)
        assert (published[1]["id"], published[1]["state"]) == (before[0]["id"], "open")
        assert ask.open_questions(client) == [before[1], before[0]]
        sub.undeclare()


def _questions_or_none(session) -> list[dict[str, Any]] | None:
    try:
        return ask.open_questions(session, timeout=0.5)
    except RemoteError:
        return None


def test_cli_ask_lists_and_answers(zsettings, client, tmp_path, capsys):
    z = ["--connect", zsettings.connect[0], "--namespace", zsettings.namespace]
    with running(zsettings, tmp_path / "graph.db"):
        assert intap(["ask", *z]) == 0
        assert capsys.readouterr().out.strip() == "no open questions"
        teach(client, "d1", [("move", 1.0, 3.0, None), ("slide", 3.0, 5.0, AMBIGUOUS), ("move", 5.0, 6.0, None)])
        assert intap(["ask", "--wait", "10", *z]) == 0
        table = capsys.readouterr().out
        q = ask.open_questions(client)[0]
        assert q["id"][:8] in table and "slide 0.44 | contour 0.41" in table and "Slide or Contour" in table
        assert intap(["ask", "--json", *z]) == 0
        assert json.loads(capsys.readouterr().out) == {"questions": [q]}
        assert intap(["ask", q["id"][:6], "Peg-in-hole", *z]) == 2
        err = capsys.readouterr().err
        assert err.startswith("intap: ask: ") and "'peg_in_hole' is not an option" in err and err.count("\n") == 1
        assert intap(["ask", "feedbeef", "merge", *z]) == 2
        assert "there is no question 'feedbeef'" in capsys.readouterr().err
        assert intap(["ask", q["id"][:6], *z]) == 2
        assert "give the CHOICE" in capsys.readouterr().err
        assert intap(["ask", q["id"][:6], "Contour", *z]) == 0  # a display name and a unique start of the id
        assert capsys.readouterr().out.startswith(f"question {q['id'][:8]} answered 'contour'; graph rev 2")
        assert labels(client) == ["move", "contour", "move"]
        assert intap(["ask", "--wait", "0.5", *z]) == 2
        assert "no open question within 0.5 s" in capsys.readouterr().err


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")
def test_live_forceful_set_down_yields_one_merge_question_and_answering_merges(zsettings, tmp_path):
    with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")), SegmenterService(zsettings),
                 SimService(zsettings, speed=8.0)), open_session(zsettings) as s:
        published, sub = collect(s, keys.GRAPH_QUESTIONS)
        time.sleep(0.5)
        reply = call(s, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 7, "forceful_setdown": 1.0}, timeout=180)
        q = ask.wait_question(s, "merge", reply["demo_id"], timeout=30)
        graph = call(s, keys.GRAPH_CURRENT)
        before = [x["label"] for x in graph["skills"]]
        merges = [x for x in ask.open_questions(s) if x["kind"] == "merge"]
        assert merges == [q], merges
        i = q["skill_index"]
        assert before[i:i + 2] == ["press", "place"] and graph["skills"][i]["id"] == q["skill_id"]
        assert q["t_end"] - q["t_start"] < 1.5
        (answered,) = ask.answer_open(s, "merge", "merge", reply["demo_id"])  # as the demo does
        assert answered["question"]["id"] == q["id"]
        after = [x["label"] for x in call(s, keys.GRAPH_CURRENT)["skills"]]
        assert after == before[:i] + before[i + 1:] and answered["rev"] == graph["rev"] + 1
        wait_for(lambda: any(x["state"] == "answered" for x in published), 5)
        assert [x["kind"] for x in published if x["state"] == "open"].count("merge") == 1
        call(s, keys.edit("undo"), {})
        assert [x["label"] for x in call(s, keys.GRAPH_CURRENT)["skills"]] == before
        sub.undeclare()
