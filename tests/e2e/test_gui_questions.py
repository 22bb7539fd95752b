"""The robot's questions on the tablet page (active learning): a real headless browser, the real graph store
asking and answering them over real Zenoh, the gui service in between.

The demonstration's `graph/final` (put by the test, in place of the segmenter) has a Slide whose scores are
close to Contour's and a short Press right before a Place, so the store asks one label and one merge
question. The gui service starts after that: it lists the open questions from `graph/questions`. Set
INTAP_GUI_SCREENSHOTS=DIR to write docs/gui-question.png there.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from services.gui.service import GuiService
from services.gui.web import WebSettings
from shared import keys, schema
from shared.service import call
from shared.session import open_session
from tests.conftest import serving, wait_for
from tests.e2e.test_gui_page import CHROMIUM, browser, open_page, shot, wait_state  # noqa: F401

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")]
#: (label, t_start, t_end, segmenter scores) of the demonstration
PLAN = [("move", 0.0, 2.0, None), ("slide", 2.0, 5.0, {"slide": 0.52, "contour": 0.45, "press": 0.03}),
        ("move", 5.0, 6.0, None), ("press", 6.0, 6.8, {"press": 0.7, "slide": 0.2}), ("place", 6.8, 8.0, None),
        ("move", 8.0, 10.0, None)]


def final_msg() -> dict[str, Any]:
    skills = []
    for i, (label, a, b, scores) in enumerate(PLAN):
        s = {"index": i, "id": f"d1-{i}", "label": label, "t_start": a, "t_end": b, "status": "final",
             "demo_id": "d1"}
        skills.append(s if scores is None else {**s, "score": max(scores.values()), "scores": scores})
    return {"demo_id": "d1", "skills": skills}


def put_question(session: Any, q: dict[str, Any]) -> None:
    session.put(keys.GRAPH_QUESTIONS, schema.encode(keys.GRAPH_QUESTIONS, q))


def test_questions_beside_their_skills_answered_with_one_tap(zsettings, tmp_path, browser):  # noqa: F811
    store = GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db"))
    gui = GuiService(zsettings, WebSettings(port=0))
    with serving(store), open_session(zsettings) as s:
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, final_msg()))
        wait_for(lambda: len(call(s, keys.GRAPH_QUESTIONS)["questions"]) == 2, 10)
        asked = {q["kind"]: q for q in call(s, keys.GRAPH_QUESTIONS)["questions"]}
        assert (asked["label"]["skill_index"], asked["merge"]["skill_index"]) == (1, 3)

        with serving(gui):  # starts after the questions were asked: lists them
            page = open_page(browser, gui.web.url)  # 1280 x 800: a 10-inch tablet held sideways
            wait_state(page, "s.stored === 6 && s.questions.length === 2")
            # each question is drawn under the skill it concerns: the node is marked, the card holds the choices
            for q in asked.values():
                stop = page.locator(f".stop:has(.question[data-question='{q['id']}'])")
                assert stop.locator(f".node[data-index='{q['skill_index']}'].asked .badge").count() == 1, q
            card = page.locator(f".question[data-question='{asked['label']['id']}']")
            assert card.locator(".question-text").inner_text() == "Is this Slide or Contour?"
            assert [b.inner_text().replace("\n", " ") for b in card.locator(".choice").all()] == [
                "Slide 52 %", "Contour 45 %"]
            merge_card = page.locator(f".question[data-question='{asked['merge']['id']}']")
            assert asked["merge"]["text"] in merge_card.inner_text()
            assert [b.inner_text() for b in merge_card.locator(".choice").all()] == ["Merge", "Keep"]
            assert "The robot has 2 questions" in page.inner_text("#panel")
            for b in page.locator(".choice").all():  # large enough for a finger
                box = b.bounding_box()
                assert box["height"] >= 60 and box["width"] >= 150, box
            shot(page, "question")

            # one tap answers: the store relabels, the card goes, the page says so
            card.locator(".choice[data-choice='contour']").click()
            page.wait_for_selector(".toast:has-text('Skill 2 is now Contour.')")
            wait_state(page, "s.nodes[1].label === 'contour' && s.questions.length === 1")
            assert page.locator(".node[data-index='1'].asked").count() == 0
            assert [k["label"] for k in call(s, keys.GRAPH_CURRENT)["skills"]][1] == "contour"

            # a question the store does not know (e.g. from before it restarted): refused, in words; it goes
            stale = {**asked["label"], "id": "q-stale", "skill_index": 5, "skill_id": "gone",
                     "options": ["move", "user"], "scores": {"move": 0.5, "user": 0.4}}
            put_question(s, stale)
            page.click(".question[data-question='q-stale'] .choice[data-choice='user']")
            page.wait_for_selector(".toast.error:has-text('This question is not asked any more.')")
            wait_state(page, "s.questions.length === 1")

            # an answer that was not offered is refused by the page's service, and nothing changes
            rev = call(s, keys.GRAPH_CURRENT)["rev"]
            bad = {"op": "answer", "question": asked["merge"]["id"], "choice": "slide", "id": "k1"}
            page.evaluate("t => window.intap.sendRaw(t)", json.dumps(bad))
            page.wait_for_selector(".toast.error:has-text('not one of the answers offered')")
            assert call(s, keys.GRAPH_CURRENT)["rev"] == rev

            # MERGE: the short Press goes (one undoable edit); UNDO in the message brings it back
            merge_card.locator(".choice[data-choice='merge']").click()
            page.wait_for_selector(".toast:has-text('Skill 4 was merged.')")
            wait_state(page, "s.stored === 5 && s.questions.length === 0")
            assert "press" not in [k["label"] for k in call(s, keys.GRAPH_CURRENT)["skills"]]
            page.click(".toast:has-text('Skill 4 was merged.') >> text=UNDO")
            wait_state(page, "s.stored === 6 && s.nodes[3].label === 'press'")

            # a withdrawn question disappears
            put_question(s, {**stale, "id": "q-late"})
            wait_state(page, "s.questions.length === 1")
            put_question(s, {**stale, "id": "q-late", "state": "withdrawn"})
            wait_state(page, "s.questions.length === 0")
            assert page.locator(".question").count() == 0 and page.locator(".node.asked").count() == 0
            assert page.errors == []
            counters = call(s, keys.service_health("gui"))["counters"]
            assert counters["commands.answer"] == 2 and counters["refused.answer"] == 2
