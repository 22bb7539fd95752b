"""The page during a User Interaction hand-over (issue 21): while the executor waits for the person, the panel says
so and shows CONTINUE (a touch target of 44 px at least), which sends `executor/continue` as the page's operator;
the page is back to RUNNING when the run goes on. Set INTAP_GUI_SCREENSHOTS=DIR to write gui-handover.png there.

Real Zenoh router, real graph store, real gui service, a real headless browser; in place of the executor a
stand-in that records the queries it gets and whose states the test publishes (tests/e2e/test_gui_run.py).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from services.gui import core
from services.gui.service import GuiService
from services.gui.web import WebSettings
from shared import keys, schema
from shared.session import open_session
from tests.conftest import serving, wait_for
from tests.e2e.test_gui_page import CHROMIUM, browser, open_page, shot, skills_msg, wait_state  # noqa: F401
from tests.e2e.test_gui_run import StandInExecutor, put_status

WAITING = ("skill 2 (User Interaction): the robot holds softly; guide it by hand, then press the teach pedal or "
           "CONTINUE on the page (within 60 s)")


class HandOverExecutor(StandInExecutor):
    """The stand-in executor, answering executor/continue too (recorded, with whether its operator was there)."""

    def __init__(self, settings: Any) -> None:
        super().__init__(settings)
        self.continues: list[dict[str, Any]] = []
        self.continue_operator_alive: list[bool] = []

    def setup(self) -> None:
        super().setup()
        self.queryable(keys.EXECUTOR_CONTINUE, self._on_continue, acts=True)

    def _on_continue(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        self.continues.append(dict(args))
        token = keys.operator_token(str(args["operator"]))
        self.continue_operator_alive.append(any(r.ok is not None
                                                for r in self.session.liveliness().get(token, timeout=2.0)))
        return {"ok": True, "skill_index": 1}


@pytest.fixture
def cell(zsettings, tmp_path) -> Iterator[tuple[GuiService, HandOverExecutor, Any]]:
    executor = HandOverExecutor(zsettings)
    gui = GuiService(zsettings, WebSettings(port=0))
    store = GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db"))
    with serving(store, executor, gui), open_session(zsettings) as s:
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {"demo_id": "d1", "skills": skills_msg(
            "d1", 0.0, 6.0, [("move", "final"), ("user", "final"), ("move", "final")])}))
        wait_for(lambda: gui.state.stored and gui.state.services["executor"], 10)
        yield gui, executor, s


def test_continue_is_offered_only_while_the_robot_waits_for_the_person():
    state = core.GuiState()
    state.on_current({"rev": 1, "skills": skills_msg("d1", 0.0, 6.0, [("move", "final"), ("user", "final"),
                                                                      ("move", "final")])})
    cmd = core.parse_command('{"op": "continue", "req": 3}')
    for st in ("idle", "running", "learning", "done", "error"):
        state.on_executor({"state": st, "skill_index": 1})
        with pytest.raises(core.CommandError, match="not waiting for you"):
            core.check_command(state, cmd)
    state.on_executor({"state": "waiting", "skill_index": 1, "label": "user", "message": WAITING})
    core.check_command(state, cmd)
    assert state.run_active, "a hand-over is part of the run: STOP stays, PLAY is refused"
    assert [n["status"] for n in state.nodes()] == ["final", "executing", "final"]
    with pytest.raises(core.CommandError, match="unknown field"):
        core.parse_command('{"op": "continue", "operator": "someone"}')


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")
def test_the_page_shows_the_hand_over_and_continue_sends_the_command(cell, browser):  # noqa: F811
    gui, executor, s = cell
    page = open_page(browser, gui.web.url)
    wait_state(page, "s.stored === 3 && s.services.executor")
    assert page.locator("#continue-run").count() == 0
    put_status(s, "running", 0, label="move")
    wait_state(page, "s.executor.state === 'running'")
    assert page.locator("#continue-run").count() == 0, "no CONTINUE while the robot moves"
    put_status(s, "waiting", 1, label="user", message=WAITING)
    page.wait_for_selector("#continue-run")
    assert page.inner_text("#mode-badge") == "YOUR TURN"
    panel = page.inner_text("#panel")
    assert "Your turn: skill 2 of 3, User Interaction." in panel, panel
    assert "Skill 2 (User Interaction): the robot holds softly" in panel and "CONTINUE" in panel
    assert page.get_attribute("#panel", "class") == "waiting"
    box = page.locator("#continue-run").bounding_box()
    assert box["width"] >= 44 and box["height"] >= 44, f"CONTINUE is a {box['width']}x{box['height']} px target"
    assert page.locator("#stop-run").is_visible(), "STOP stays beside it"
    assert page.get_attribute("#btn-play", "data-action") == "stop"
    assert page.get_attribute(".node[data-index='1']", "data-status") == "executing"
    problems = shot(page, "handover")
    assert problems == [], problems
    page.click("#continue-run")
    wait_for(lambda: len(executor.continues) == 1, 10)
    operator = executor.continues[0]["operator"]
    assert executor.continues == [{"operator": operator}] and operator.startswith(gui._operator_prefix), \
        "sent as this page's operator, with nothing else"
    assert executor.continue_operator_alive == [True], "whose token was there when CONTINUE came"
    page.wait_for_selector(".toast:has-text('The robot goes on.')")
    put_status(s, "running", 2, label="move")
    wait_state(page, "s.executor.state === 'running' && s.executor.skill_index === 2")
    page.wait_for_selector("#continue-run", state="detached")
    assert page.inner_text("#mode-badge") == "RUNNING"
    assert gui.counters["commands.continue"] == 1 and executor.stops == 0 and executor.runs == []
    assert page.errors == []
