"""The viewer marks the segment each question (active learning) is about, and labels the mark with what
became of it when it is answered or withdrawn (the lane keeps what the store asked): the bridge alone (read
back from an .rrd), and the service against the real graph store over real Zenoh (a question listed at
start, then answered). Skills are numbered from 1, as a person reads them."""

from __future__ import annotations

from typing import Any

import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from services.viewer import core
from services.viewer.service import ViewerOptions, ViewerService
from shared import keys, schema
from shared.service import call
from shared.session import open_session
from tests.conftest import serving, wait_for
from tests.unit.test_viewer_core import Rrd, rgba, save

LANE = core.QUESTION_LANE


def stored(i: int, label: str, a: float, b: float) -> dict[str, Any]:
    return {"index": i, "id": f"s{i}", "label": label, "t_start": a, "t_end": b, "status": "final", "demo_id": "d1"}


GRAPH = {"rev": 3, "skills": [stored(0, "move", 0.0, 1.0), stored(1, "slide", 1.0, 2.0),
                              stored(2, "press", 2.0, 3.0), stored(3, "place", 3.0, 4.0)]}
LABEL_Q = {"id": "q1", "kind": "label", "skill_index": 1, "skill_id": "s1", "demo_id": "d1",
           "options": ["slide", "contour"], "scores": {"slide": 0.52, "contour": 0.45}, "state": "open",
           "text": "Was this Slide or Contour?", "label": "slide", "t_start": 1.0, "t_end": 2.0}
#: without times (another asker than the store): the span comes from the stored graph
MERGE_Q = {"id": "q2", "kind": "merge", "skill_index": 2, "skill_id": "s2", "demo_id": "d1",
           "options": ["merge", "keep"], "scores": {}, "state": "open", "text": "Merge the short Press?",
           "label": "press"}


def ask(bridge: core.ViewerBridge) -> None:
    bridge.handle(keys.GRAPH_CURRENT, GRAPH)
    bridge.handle(keys.GRAPH_QUESTIONS, LABEL_Q)
    bridge.handle(keys.GRAPH_QUESTIONS, MERGE_Q)
    bridge.handle(keys.GRAPH_QUESTIONS, {**MERGE_Q, "id": "q9", "state": "withdrawn"})  # never seen open


def test_open_questions_mark_their_segments_on_the_question_lane(tmp_path):
    rrd = save(tmp_path, lambda rec: ask(core.ViewerBridge(rec)))
    # the two adjacent segments, each marked with its question; nothing for the one never seen open
    assert rrd.states(LANE) == [(1.0, "q1"), (2.0, "q2"), (3.0, "")]
    config = rrd.static["/" + LANE]
    assert config["StateConfiguration:values"] == ["q1", "q2"]
    assert config["StateConfiguration:labels"] == ["skill 2 Slide ? Slide 52 % or Contour 45 %",
                                                   "skill 3 Press ? Merge the short Press?"]
    assert config["StateConfiguration:colors"] == [rgba(core.QUESTION_COLOURS["label"]),
                                                   rgba(core.QUESTION_COLOURS["merge"])]
    _, labels = rrd.column(core.GRAPH_NODES, "GraphNodes:labels")
    assert labels[-1] == ["1 Move", "2 Slide ?", "3 Press ?", "4 Place"]
    _, docs = rrd.column(core.GRAPH_TABLE, "TextDocument:text")
    assert "| 2 | 🟦 | Slide ❓ Slide 52 % or Contour 45 % | final |" in docs[-1][0]
    _, texts = rrd.column(core.EVENTS, "TextLog:text")
    assert [x[0] for x in texts] == ["question about skill 2 (Slide): ? Slide 52 % or Contour 45 %",
                                     "question about skill 3 (Press): ? Merge the short Press?"]


def test_answered_and_withdrawn_questions_keep_their_marks_with_the_outcome(tmp_path):
    def log(rec):
        bridge = core.ViewerBridge(rec)
        ask(bridge)
        bridge.handle(keys.GRAPH_QUESTIONS, {**LABEL_Q, "state": "answered", "choice": "contour"})
        bridge.handle(keys.GRAPH_QUESTIONS, {**MERGE_Q, "state": "withdrawn", "skill_index": -1})

    rrd = save(tmp_path, log)
    assert rrd.states(LANE) == [(1.0, "q1"), (2.0, "q2"), (3.0, "")]
    assert rrd.static["/" + LANE]["StateConfiguration:labels"] == [
        "skill 2 Slide ? Slide 52 % or Contour 45 % → Contour", "skill 3 Press ? Merge the short Press? withdrawn"]
    _, labels = rrd.column(core.GRAPH_NODES, "GraphNodes:labels")
    assert labels[-1] == ["1 Move", "2 Slide", "3 Press", "4 Place"]  # no "?": nothing open
    _, texts = rrd.column(core.EVENTS, "TextLog:text")
    assert [x[0] for x in texts][2:] == ["question about skill 2 (Slide) answered Contour",
                                         "question about skill 3 (Press) withdrawn"]


@pytest.mark.slow
def test_the_service_lists_open_questions_at_start_and_clears_answered_ones(zsettings, tmp_path):
    store = GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db"))
    path = tmp_path / "live.rrd"
    viewer = ViewerService(zsettings, ViewerOptions(viewer="none", save=str(path)))
    skills = [{"index": i, "id": f"d1-{i}", "label": label, "t_start": a, "t_end": b, "status": "final",
               "demo_id": "d1", **extra} for i, (label, a, b, extra) in enumerate([
                   ("move", 0.0, 2.0, {}), ("slide", 2.0, 5.0, {"scores": {"slide": 0.5, "contour": 0.42}}),
                   ("move", 5.0, 6.0, {})])]
    with serving(store), open_session(zsettings) as s:
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {"demo_id": "d1", "skills": skills}))
        wait_for(lambda: len(call(s, keys.GRAPH_QUESTIONS)["questions"]) == 1, 10)
        (q,) = call(s, keys.GRAPH_QUESTIONS)["questions"]
        with serving(viewer):  # started after the question was asked
            assert viewer.bridge.counters.get(keys.GRAPH_QUESTIONS) == 1, "listed at start"
            reply = call(s, keys.answer(q["id"]), {"choice": "contour"})
            assert reply["question"]["state"] == "answered"
            wait_for(lambda: viewer.bridge.counters.get(keys.GRAPH_QUESTIONS) == 2, 10)
    rrd = Rrd(path)
    marks = rrd.column(LANE, "StateChange:state")  # by time, then in the order logged
    assert [(t, s[0]) for t, s in zip(*marks, strict=True)] == [(2.0, q["id"]), (5.0, "")]
    assert rrd.static["/" + LANE]["StateConfiguration:labels"][0].endswith("→ Contour"), "marked with the answer"
    _, texts = rrd.column(core.EVENTS, "TextLog:text")
    assert "question about skill 2 (Slide) answered Contour" in [x[0] for x in texts]
