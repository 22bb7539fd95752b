"""The tablet page in a real headless browser (Debian's chromium, Playwright) against the running services.

Real parts: a Zenoh router, the simulated cell (`SimService`), the graph store (`GraphStoreService`, SQLite in
a temporary folder) and the gui service. Not there yet, so stood in for by the test: the segmenter service
(the test publishes `graph/preliminary` and `graph/final` over Zenoh itself) and the executor (a small
service below answers `executor/run`/`executor/stop` and publishes `executor/status`).
Set INTAP_GUI_SCREENSHOTS=DIR to write the mode screenshots (docs/gui-*.png) there.
"""

from __future__ import annotations

import os
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from services.gui.service import GuiService
from services.gui.web import WebSettings
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.service import Service, call
from shared.session import open_session
from shared.skills import STATUS_COLOURS

CHROMIUM = "/usr/bin/chromium"
pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed "
                                                                    "(apt-get install chromium)")
playwright_api = pytest.importorskip("playwright.sync_api", reason="Playwright for Python is not installed")
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run"]
SHOTS = os.environ.get("INTAP_GUI_SCREENSHOTS")
TOKEN = "operator-token-123"


def rgb(status: str) -> str:
    return "rgb({}, {}, {})".format(*STATUS_COLOURS[status])


class StandInExecutor(Service):
    """Stands in for the executor (not written yet): `executor/run` starts a pretend run, published as
    `executor/status` running at `from_index`; the test moves it on with `status()`."""

    name = "executor"

    def setup(self) -> None:
        self.runs: list[int] = []
        self.queryable(keys.EXECUTOR_RUN, self.run_query)
        self.queryable(keys.EXECUTOR_STOP, self.stop_query)

    def run_query(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        self.runs.append(int(args.get("from_index", 0)))
        self.status("running", self.runs[-1])
        return {"ok": True}

    def stop_query(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        self.status("idle", -1, "stopped on request")  # what the executor service says
        return {"ok": True}

    def status(self, state: str, index: int, message: str = "") -> None:
        self.publish(keys.EXECUTOR_STATUS, {"t": time.time(), "state": state, "skill_index": index,
                                            "message": message})


def start(svc: Service) -> threading.Thread:
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False})
    th.start()
    assert svc.wait_ready(20)
    return th


@pytest.fixture
def cell(zsettings, tmp_path) -> Iterator[dict[str, Any]]:
    """The running services; yields them by name."""
    svcs = {"sim": SimService(zsettings, speed=8.0),
            "store": GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")),
            "executor": StandInExecutor(zsettings),
            "gui": GuiService(zsettings, WebSettings(port=0))}
    threads = [start(s) for s in svcs.values()]
    try:
        yield svcs
    finally:
        for s in svcs.values():
            s.stop()
        for th in threads:
            th.join(15)
        assert not any(th.is_alive() for th in threads)


@pytest.fixture
def browser() -> Iterator[Any]:
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        try:
            yield b
        finally:
            b.close()


def open_page(browser: Any, url: str) -> Any:
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(url)
    return page


def wait_state(page: Any, js: str, timeout: float = 15_000) -> None:
    """Wait until `js` (an expression over `s`, the page's latest state) is true."""
    page.wait_for_function(f"() => {{ const s = window.intap.state; return s && ({js}); }}", timeout=timeout)


def node_colour(page: Any, index: int) -> str:
    return page.eval_on_selector(f".node[data-index='{index}']", "e => getComputedStyle(e).backgroundColor")


def shot(page: Any, name: str) -> None:
    if SHOTS:
        time.sleep(0.4)  # let colour transitions end
        page.evaluate("() => document.getElementById('toasts').replaceChildren()")  # transient messages
        page.screenshot(path=str(Path(SHOTS) / f"gui-{name}.png"))


def skills_msg(demo: str, t0: float, t1: float, plan: list[tuple[str, str]]) -> list[dict[str, Any]]:
    step = (t1 - t0) / len(plan)
    return [{"index": i, "id": f"{demo}-{i}", "label": label, "t_start": t0 + i * step, "t_end": t0 + (i + 1) * step,
             "status": status, "demo_id": demo} for i, (label, status) in enumerate(plan)]


def test_full_session_teach_edit_reload_execute_delete_undo(cell, browser, zsettings):
    gui: GuiService = cell["gui"]
    executor: StandInExecutor = cell["executor"]
    with open_session(zsettings) as s:
        states: list[dict[str, Any]] = []
        s.declare_subscriber(keys.TEACH_STATE, lambda smp: states.append(
            schema.decode(keys.TEACH_STATE, smp.payload.to_bytes())))
        page = open_page(browser, gui.web.url)
        wait_state(page, "s.rev === 0 && s.services.sim && s.services.executor")
        assert "No task yet" in page.inner_text("#panel")

        # PLAY on an empty graph: teach mode; there PLAY presses the teach pedal
        page.click("#btn-play")
        assert page.inner_text("#mode-badge") == "TEACHING"
        assert page.is_visible("#sim-scenario"), "in simulation the scenario picker is offered"
        page.click("#btn-play")
        wait_state(page, "s.recording")
        assert page.is_visible("#rec-badge")
        demo = page.evaluate("window.intap.state.demo_id")
        t0 = next(m["t"] for m in states if m["recording"])

        # the graph grows live, coloured by stage (the segmenter's messages, published by the test)
        def preliminary(rev: int, plan: list[tuple[str, str]], t1: float) -> None:
            s.put(keys.GRAPH_PRELIMINARY, schema.encode(keys.GRAPH_PRELIMINARY, {
                "demo_id": demo, "rev": rev, "skills": skills_msg(demo, t0, t1, plan)}))

        preliminary(1, [("move", "final"), ("press", "predicting")], t0 + 0.5)
        page.wait_for_selector(".node[data-index='1'][data-status='predicting']")
        assert node_colour(page, 1) == rgb("predicting")
        preliminary(2, [("move", "final"), ("pick", "final"), ("move", "final"), ("press", "preliminary")], t0 + 1.0)
        page.wait_for_selector(".node[data-index='3'][data-status='preliminary']")
        assert node_colour(page, 3) == rgb("preliminary") and node_colour(page, 0) == rgb("final")
        preliminary(3, [("move", "final"), ("pick", "final"), ("move", "final"), ("press", "final"),
                        ("press", "preliminary"), ("place", "predicting")], t0 + 1.5)
        page.wait_for_selector(".node[data-index='5'][data-status='predicting']")
        assert page.inner_text(".node[data-index='5'] .name") == "Place"
        shot(page, "teach")

        page.click("#btn-play")  # STOP REC: the pedal again
        wait_state(page, "!s.recording")
        t1 = next(m["t"] for m in reversed(states) if not m["recording"])
        plan = ["move", "pick", "move", "press", "press", "place", "move"]
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {
            "demo_id": demo, "skills": skills_msg(demo, t0, t1, [(p, "final") for p in plan])}))
        wait_state(page, "s.stored === 7 && s.demo === null")
        assert "Demonstration recorded" in page.inner_text("#panel")
        assert [node_colour(page, i) for i in range(7)] == [rgb("final")] * 7

        # relabel the surplus Press (before Place) as Place, then RELOAD merges the two Places
        page.click("#btn-edit")
        assert page.inner_text("#mode-badge") == "EDITING"
        page.click(".node[data-index='4']")
        shot(page, "edit")
        page.click("#ed-relabel")
        page.click(".skill-choice[data-skill='place']")
        wait_state(page, "s.nodes[4].label === 'place'")
        page.click("#ed-done")
        page.click("#btn-reload")
        wait_state(page, "s.stored === 6")
        page.wait_for_selector(".toast:has-text('1 repeated skill merged')")
        assert [n["label"] for n in call(s, keys.GRAPH_CURRENT)["skills"]] == \
            ["move", "pick", "move", "press", "place", "move"]

        # play from the second skill: it is marked red while executed
        page.click(".node[data-index='1']")
        page.click("#btn-play")
        page.wait_for_selector(".node[data-index='1'][data-status='executing']")
        assert executor.runs == [1]
        assert node_colour(page, 1) == rgb("executing") and node_colour(page, 0) == rgb("final")
        assert page.inner_text("#mode-badge") == "RUNNING" and "skill 2 of 6: Pick" in page.inner_text("#panel")
        executor.status("running", 2)
        page.wait_for_selector(".node[data-index='2'][data-status='executing']")
        shot(page, "execute")
        executor.status("done", 5)
        page.wait_for_selector("#panel:has-text('Finished')")
        assert page.locator(".node[data-status='executing']").count() == 0
        page.click("#panel-actions >> text=MENU")
        page.click(".node[data-index='2']")
        page.click("#btn-play")
        page.wait_for_selector(".node[data-index='2'][data-status='executing']")
        page.click("#stop-run")  # STOP: the executor says why it stands still
        page.wait_for_selector("#panel:has-text('stopped on request')")
        assert executor.runs == [1, 2] and page.locator(".node[data-status='executing']").count() == 0
        page.click("#panel-actions >> text=MENU")

        # delete from a skill (with the confirmation dialog), then undo
        page.click("#btn-edit")
        page.click(".node[data-index='3']")
        page.click("#ed-delete-from")
        assert "Delete from skill 4 to the end?" in page.inner_text("#dialog")
        shot(page, "confirm")
        page.click("#confirm-ok")
        wait_state(page, "s.stored === 3")
        page.click("#ed-undo")
        wait_state(page, "s.stored === 6")
        assert len(call(s, keys.GRAPH_CURRENT)["skills"]) == 6

        # EXIT saves: the task is there, and the page says so
        page.click("#btn-exit")
        page.wait_for_selector("#dialog:has-text('6 skills')")
        assert page.errors == []


def test_bad_messages_from_the_page_are_shown_counted_and_change_nothing(cell, browser, zsettings):
    gui: GuiService = cell["gui"]
    with open_session(zsettings) as s:
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {
            "demo_id": "d1", "skills": skills_msg("d1", 0.0, 3.0, [("move", "final"), ("press", "final")])}))
        page = open_page(browser, gui.web.url)
        wait_state(page, "s.stored === 2")
        rev = call(s, keys.GRAPH_CURRENT)["rev"]
        bad = ["not json", '{"op": "relabel", "index": 0, "label": "dance", "rev": 1, "id": "x"}',
               '{"op": "delete_from", "index": -1, "rev": 1, "id": "x"}', '{"op": "clear"}',
               '{"op": "relabel", "index": 0, "label": "press", "rev": 999, "id": "x"}']
        for text in bad:
            page.evaluate("t => window.intap.sendRaw(t)", text)
        page.wait_for_selector(".toast.error:has-text('bad request')")
        page.wait_for_selector(".toast.error:has-text('changed meanwhile')")
        health = call(s, keys.service_health("gui"))
        assert health["counters"]["rejected.ws"] == 4
        assert health["counters"]["refused.relabel"] == 1
        after = call(s, keys.GRAPH_CURRENT)
        assert after["rev"] == rev and [k["label"] for k in after["skills"]] == ["move", "press"]


def test_the_simulated_person_demonstrates_a_scenario_from_the_picker(cell, browser):
    page = open_page(browser, cell["gui"].web.url)
    wait_state(page, "s.services.sim && s.scenarios.length > 0")
    page.click("#btn-play")
    page.select_option("#sim-scenario", "stamping-incorrect")
    page.fill("#sim-seed", "3")
    page.dispatch_event("#sim-seed", "change")
    page.click("#sim-go")
    wait_state(page, "s.teaching && s.teaching.scenario === 'stamping-incorrect' && s.teaching.seed === 3")
    assert "simulated person is demonstrating" in page.inner_text("#panel")
    wait_state(page, "s.recording")
    page.wait_for_selector(".toast:has-text('finished the demonstration')", timeout=60_000)
    wait_state(page, "!s.recording && s.teaching === null && s.demo_id.startsWith('sim-stamping-incorrect-3')")


@pytest.fixture
def guarded_gui(zsettings) -> Iterator[GuiService]:
    """The gui alone, bound to loopback, with an operator token."""
    gui = GuiService(zsettings, WebSettings(port=0, token=TOKEN))
    th = start(gui)
    try:
        yield gui
    finally:
        gui.stop()
        th.join(10)


def http_status(url: str, headers: dict[str, str] | None = None) -> int:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def test_origin_host_and_token_are_checked(guarded_gui):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    base = guarded_gui.web.url
    ws = base.replace("http://", "ws://") + "ws"
    origin = base.rstrip("/")
    with connect(f"{ws}?token={TOKEN}", origin=origin) as c:
        assert '"type": "state"' in c.recv(timeout=5)
    for url, org, status in [(f"{ws}?token={TOKEN}", "http://evil.example", 403),
                             (f"{ws}?token={TOKEN}", None, 403),
                             (f"{ws}", origin, 401),
                             (f"{ws}?token=wrong-token-1", origin, 401)]:
        with pytest.raises(InvalidStatus) as e:
            connect(url, origin=org).close()
        assert e.value.response.status_code == status, (url, org)
    assert http_status(base) == 200 and http_status(base + "config.json") == 200
    assert http_status(base + "../service.py") == 404 and http_status(base + "static/app.js") == 404
    assert http_status(base, {"Host": "evil.example"}) == 403, "a DNS-rebound name is refused"
    assert http_status(f"{base}auth?token={TOKEN}") == 204 and http_status(f"{base}auth") == 401


def test_the_page_asks_for_the_token_and_keeps_it_out_of_the_address_bar(guarded_gui, browser):
    page = open_page(browser, guarded_gui.web.url)
    page.wait_for_selector("#dialog:has-text('Operator token needed')")
    page.fill("#token-input", TOKEN)
    page.click("#dialog-actions .primary")
    wait_state(page, "s.type === 'state'")
    page2 = open_page(browser, f"{guarded_gui.web.url}?token={TOKEN}")
    wait_state(page2, "s.type === 'state'")
    assert "token" not in page2.url
    assert page.errors == [] and page2.errors == []


def test_missing_services_are_said_in_words(guarded_gui, browser):
    page = open_page(browser, f"{guarded_gui.web.url}?token={TOKEN}")
    wait_state(page, "s.type === 'state' && !s.services['graph-store']")
    assert "The task store is not running" in page.inner_text("#warnings")
    assert "The task is not loaded." in page.inner_text("#panel")
    assert page.is_disabled("#btn-edit") and page.is_disabled("#btn-delete")
    page.click("#btn-reload")
    page.wait_for_selector(".toast.error:has-text('The task store is not running')")
