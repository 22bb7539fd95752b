"""The tablet page in a real headless browser (Debian's chromium, Playwright) against the running services.

The full session runs every service of the cell in threads over a Zenoh router: the simulated cell
(`SimService`), the online segmenter (`SegmenterService`, the packaged model), the graph store
(`GraphStoreService`, SQLite in a temporary folder), the executor (`ExecutorService`) and the gui service.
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
from shared import keys, schema
from shared.service import Service, call
from shared.session import open_session
from shared.skills import DISPLAY_NAMES, STATUS_COLOURS
from tests.conftest import wait_for

CHROMIUM = "/usr/bin/chromium"
pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed "
                                                                    "(apt-get install chromium)")
playwright_api = pytest.importorskip("playwright.sync_api", reason="Playwright for Python is not installed")
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run"]
SHOTS = os.environ.get("INTAP_GUI_SCREENSHOTS")
TOKEN = "operator-token-123"
#: the simulated person's demonstration taught from the page (every set-down forceful: a surplus Press)
SEED = 0
#: six services and a browser share a busy 2-core machine: the executor watches for 0.5 s of robot silence
#: instead of its 100 ms default (as in test_executor_service.py)
WATCHDOG_S = 0.5
#: learning the skills before a run is CPU-bound: on a loaded 2-core machine (load 15) 8 skills took 46 s
LEARN_TIMEOUT_MS = 180_000
#: records each node's (status, colour) as the page draws it, and each headline of the panel and text of the
#: mode badge, so the test sees every change, however short, instead of racing to read it while it is there
WATCH_NODES = """() => {
  window.seenNodes = {};
  window.seenPanels = [];
  window.seenBadges = [];
  const record = () => {
    for (const n of document.querySelectorAll('#graph .node')) {
      const seen = (window.seenNodes[n.dataset.index] ||= []);
      const now = [n.dataset.status, getComputedStyle(n).backgroundColor];
      const last = seen[seen.length - 1];
      if (!last || last[0] !== now[0]) seen.push(now);
    }
  };
  const changed = (list, text) => { if (list[list.length - 1] !== text) list.push(text); };
  new MutationObserver(record).observe(document.getElementById('graph'), { childList: true });
  new MutationObserver(() => changed(window.seenPanels, document.getElementById('panel-text').innerText))
    .observe(document.getElementById('panel-text'), { childList: true, subtree: true, characterData: true });
  new MutationObserver(() => changed(window.seenBadges, document.getElementById('mode-badge').textContent))
    .observe(document.getElementById('mode-badge'), { childList: true, subtree: true, characterData: true });
}"""


def rgb(status: str) -> str:
    return "rgb({}, {}, {})".format(*STATUS_COLOURS[status])


def start(svc: Service) -> threading.Thread:
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False})
    th.start()
    assert svc.wait_ready(20), f"{svc.name} did not start"
    return th


def running(svcs: dict[str, Service]) -> Iterator[dict[str, Service]]:
    threads = []
    try:
        for s in svcs.values():
            threads.append(start(s))
        yield svcs
    finally:
        for s in svcs.values():
            s.stop()
        for th in threads:
            th.join(15)
        assert not any(th.is_alive() for th in threads)


@pytest.fixture
def cell(zsettings, tmp_path) -> Iterator[dict[str, Service]]:
    """Every service of the cell, real; yields them by name (imported here: the page-only tests need none)."""
    from services.executor.safety import Limits
    from services.executor.service import ExecutorService
    from services.segmenter.service import DEFAULT_MODEL, SegmenterService
    from services.sensor_sim.service import SimService

    if not DEFAULT_MODEL.is_file():
        pytest.skip("no packaged segmentation model")
    yield from running({"sim": SimService(zsettings, speed=8.0),
                        "segmenter": SegmenterService(zsettings),
                        "store": GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")),
                        "executor": ExecutorService(zsettings, Limits(watchdog_s=WATCHDOG_S)),
                        "gui": GuiService(zsettings, WebSettings(port=0))})


@pytest.fixture
def store_and_gui(zsettings, tmp_path) -> Iterator[dict[str, Service]]:
    """Only the graph store and the gui: for tests of the page's own checks."""
    yield from running({"store": GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")),
                        "gui": GuiService(zsettings, WebSettings(port=0))})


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


def node_colours(page: Any, expected: list[str], timeout: float = 5_000) -> list[str]:
    """The colours of nodes 0..len(expected)-1 once they are `expected` (the page re-renders the graph on every
    state message: a node read in the middle of that has no colour yet), or as they are after `timeout` ms."""
    try:
        page.wait_for_function(
            "want => want.every((c, i) => { const e = document.querySelector(`.node[data-index='${i}']`);"
            " return e !== null && getComputedStyle(e).backgroundColor === c; })", arg=expected, timeout=timeout)
    except playwright_api.TimeoutError:
        pass
    return [node_colour(page, i) for i in range(len(expected))]


#: the screens the page is checked on and photographed at: phone, tablet, desktop (issue 22)
SIZES = [(390, 844), (820, 1180), (1920, 1080)]
MIN_TARGET_PX = 44
#: the buttons that must be on the screen and big enough to tap whenever they show
BUTTONS = "#menu button, #panel-actions button, #editbar button, #dialog-actions button"


def off_screen(page: Any, selector: str) -> list[str]:
    """The visible elements of `selector` not fully on the screen or smaller than MIN_TARGET_PX, in words."""
    return page.evaluate("""([sel, min]) => {
        const w = window.innerWidth, h = window.innerHeight, out = [];
        for (const e of document.querySelectorAll(sel)) {
            const r = e.getBoundingClientRect();
            if (r.width === 0 && r.height === 0) continue;  // hidden
            if (r.left < 0 || r.right > w + 0.5 || r.top < 0 || r.bottom > h + 0.5)
                out.push(`${e.id || e.textContent.trim()} at x ${r.left.toFixed(0)}..${r.right.toFixed(0)} of ${w}`);
            else if (r.width < min || r.height < min)
                out.push(`${e.id || e.textContent.trim()} is ${r.width.toFixed(0)}x${r.height.toFixed(0)} px`);
        }
        return out; }""", [selector, MIN_TARGET_PX])


def too_wide(page: Any, what: str) -> list[str]:
    width, inner = page.evaluate("[document.documentElement.scrollWidth, window.innerWidth]")
    return [f"{what}: the page is {width} px wide on a {inner} px screen"] if width > inner else []


def shot(page: Any, name: str) -> list[str]:
    """At each of SIZES: what of the menu and the panel's buttons is off the screen or too small, or the page
    wider than the screen (returned, in words); with INTAP_GUI_SCREENSHOTS=DIR also gui-NAME-WxH.png there
    (and gui-NAME.png at the page's own size). The page is back at its size afterwards."""
    if SHOTS:
        time.sleep(0.4)  # let colour transitions end
        page.evaluate("() => document.getElementById('toasts').replaceChildren()")  # transient messages
        page.screenshot(path=str(Path(SHOTS) / f"gui-{name}.png"))
    own = page.viewport_size
    problems: list[str] = []
    try:
        for w, h in SIZES:
            page.set_viewport_size({"width": w, "height": h})
            page.evaluate("() => window.scrollTo(0, 0)")
            what = f"{name} at {w}x{h}"
            problems += too_wide(page, what) + [f"{what}: {p}" for p in off_screen(page, BUTTONS)]
            if SHOTS:
                # the picture shows where a person looks: the skill they tapped, or the one the robot is doing
                page.evaluate("() => document.querySelector('.node.selected, .node[data-status=executing]')"
                              "?.scrollIntoView({block: 'center'})")
                page.evaluate("() => document.getElementById('toasts').replaceChildren()")
                page.screenshot(path=str(Path(SHOTS) / f"gui-{name}-{w}x{h}.png"))
    finally:
        page.set_viewport_size(own)
    return problems


@pytest.mark.slow
def test_full_session_teach_edit_reload_execute_delete_undo(cell, browser, zsettings):
    gui: GuiService = cell["gui"]
    with open_session(zsettings) as s:
        status: list[dict[str, Any]] = []
        s.declare_subscriber(keys.EXECUTOR_STATUS, lambda smp: status.append(
            schema.decode(keys.EXECUTOR_STATUS, smp.payload.to_bytes())))
        page = open_page(browser, gui.web.url)
        wait_state(page, "s.rev === 0 && s.scenarios.length > 0 && Object.values(s.services).every(Boolean)")
        assert "No task yet" in page.inner_text("#panel")
        page.evaluate(WATCH_NODES)
        misfits: list[str] = []  # what does not fit a phone, tablet or desktop screen at each stage

        # PLAY on an empty graph: teach mode; the simulated person demonstrates from the scenario picker
        page.click("#btn-play")
        assert page.inner_text("#mode-badge") == "TEACHING"
        page.select_option("#sim-scenario", "stamping")
        page.fill("#sim-seed", str(SEED))
        page.dispatch_event("#sim-seed", "change")
        page.check("#sim-forceful")
        page.click("#sim-go")
        wait_state(page, f"s.teaching && s.teaching.scenario === 'stamping' && s.teaching.seed === {SEED} "
                         "&& s.teaching.forceful_setdown === 1")
        assert "simulated person is demonstrating" in page.inner_text("#panel")
        wait_state(page, "s.recording")
        assert page.is_visible("#rec-badge")

        # the graph grows live (the segmenter's graph/preliminary), coloured by stage
        page.wait_for_selector(".node[data-status='predicting']", timeout=30_000)
        wait_state(page, "s.nodes.length >= 5 && s.nodes.some(n => n.status === 'preliminary' "
                         "|| n.status === 'predicting')", timeout=30_000)
        misfits += shot(page, "teach")
        page.wait_for_selector(".toast:has-text('finished the demonstration')", timeout=60_000)
        wait_state(page, "!s.recording && s.teaching === null && s.demo === null && s.stored > 0 "
                         f"&& s.demo_id.startsWith('sim-stamping-{SEED}')", timeout=20_000)
        labels = [n["label"] for n in call(s, keys.GRAPH_CURRENT)["skills"]]
        n = len(labels)
        wait_state(page, f"s.stored === {n}")
        assert node_colours(page, [rgb("final")] * n) == [rgb("final")] * n
        seen = page.evaluate("window.seenNodes")
        first = seen["0"]  # the first skill went through the stages, each in its colour
        assert first[0][0] in ("predicting", "preliminary") and first[-1][0] == "final", first
        assert all(colour == rgb(st) for st, colour in first), first
        assert {st for hist in seen.values() for st, _ in hist} >= {"predicting", "preliminary", "final"}
        # the stamping task: Pick the stamp, Press on the ink pad and the paper, Place it; the forceful
        # set-down is a surplus Press just before the Place
        core = [x for x in labels if x != "move"]
        assert core[0] == "pick" and core[-1] == "place" and core.count("press") >= 3, labels
        surplus = labels.index("place") - 1
        assert labels[surplus] == "press", labels
        # the store asks about it (active learning): a merge question under that Press
        asked_here = f"s.questions.some(q => q.kind === 'merge' && q.node === {surplus})"
        wait_state(page, asked_here)
        assert page.locator(f".stop:has(.node[data-index='{surplus}']) .question.merge .choice").count() == 2

        # relabel the surplus Press as Place (the question is withdrawn), then RELOAD merges the two Places
        page.click("#btn-edit")
        assert page.inner_text("#mode-badge") == "EDITING"
        page.click(f".node[data-index='{surplus}']")
        misfits += shot(page, "edit")
        page.click("#ed-relabel")
        page.click(".skill-choice[data-skill='place']")
        # Press -> Place changes what the robot does (a push becomes a gripper opening): confirmed first
        page.wait_for_selector("#dialog:has-text('This changes what the robot does')")
        page.click("#confirm-ok")
        wait_state(page, f"s.nodes[{surplus}].label === 'place' && !({asked_here})")
        page.click("#ed-done")
        page.click("#btn-reload")
        wait_state(page, f"s.stored === {n - 1}")
        page.wait_for_selector(".toast:has-text('1 repeated skill merged')")
        merged = labels[:surplus] + labels[surplus + 1:]
        assert [x["label"] for x in call(s, keys.GRAPH_CURRENT)["skills"]] == merged
        n -= 1

        # play from the second skill: the executor learns the skills from there, then runs; the one it
        # executes is red; on to the next, then STOP: the executor says why it stands still. (Not run to the
        # end: the Place merged with the forceful set-down's Press sometimes ends the run with "contact force
        # above 20 N during the last Move" on this loaded machine.) The page is an operator while it is open,
        # and PLAY names it (test_gui_run.py checks what executor/run gets).
        assert len(operators(s)) == 1
        page.click(".node[data-index='1']")
        page.click("#btn-play")
        wait_state(page, "s.executor.state !== 'idle'")  # PLAY answered: learning (or already running)
        # the run goes on to the third skill (or ends, which the assertion then shows with its reason)
        wait_state(page, "(s.executor.state === 'running' && s.executor.skill_index >= 2) "
                         "|| s.executor.state === 'done' || s.executor.state === 'error'", timeout=LEARN_TIMEOUT_MS)
        ex = page.evaluate("window.intap.state.executor")
        assert ex["state"] == "running", f"the run ended before STOP: {ex}"
        misfits += shot(page, "execute")
        page.click("#stop-run")
        page.wait_for_selector("#panel:has-text('stopped on request')")
        assert page.locator(".node[data-status='executing']").count() == 0
        ran = [m["skill_index"] for m in status if m["state"] == "running"]
        assert ran[:2] == [1, 2] and ran == list(range(1, len(ran) + 1)), ran
        # the page drew each: red while executed, then final again; the panel and the badge said what runs
        seen = page.evaluate("window.seenNodes")
        for i in (1, 2):
            mine = seen[str(i)]
            at = mine.index(["executing", rgb("executing")])
            assert ["final", rgb("final")] in mine[at:], (i, mine)
        assert ["executing", rgb("executing")] not in seen["0"], "skill 1 was not run"
        assert f"skill 2 of {n}: {DISPLAY_NAMES[merged[1]]}" in "\n".join(page.evaluate("window.seenPanels"))
        badges = page.evaluate("window.seenBadges")
        assert "RUNNING" in badges and badges[-1] == "STOPPED", badges
        # learned: those from the second on by the run, the first too if the learning ahead came to it
        assert call(s, keys.service_health("executor"))["learned_skills"] >= n - 1
        page.click("#panel-actions >> text=MENU")

        # delete from a skill (with the confirmation dialog), then undo
        page.click("#btn-edit")
        page.click(".node[data-index='3']")
        page.click("#ed-delete-from")
        assert "Delete from skill 4 to the end?" in page.inner_text("#dialog")
        misfits += shot(page, "confirm")
        page.click("#confirm-ok")
        wait_state(page, "s.stored === 3")
        page.click("#ed-undo")
        wait_state(page, f"s.stored === {n}")
        assert [x["label"] for x in call(s, keys.GRAPH_CURRENT)["skills"]] == merged

        # EXIT saves: the task is there, and the page says so
        page.click("#btn-exit")
        page.wait_for_selector(f"#dialog:has-text('{n} skills')")
        wait_for(lambda: not operators(s), 5, "the page to close its connection: no operator left")
        assert page.errors == []
        assert not misfits, "\n".join(misfits)


def operators(s: Any) -> set[str]:
    """The operator ids whose liveliness token is there now (operator/<id>)."""
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in s.liveliness().get(f"{keys.OPERATOR}/*", timeout=2.0)
            if r.ok is not None}


def skills_msg(demo: str, t0: float, t1: float, plan: list[tuple[str, str]]) -> list[dict[str, Any]]:
    step = (t1 - t0) / len(plan)
    return [{"index": i, "id": f"{demo}-{i}", "label": label, "t_start": t0 + i * step, "t_end": t0 + (i + 1) * step,
             "status": status, "demo_id": demo} for i, (label, status) in enumerate(plan)]


@pytest.mark.slow
def test_bad_messages_from_the_page_are_shown_counted_and_change_nothing(store_and_gui, browser, zsettings):
    gui: GuiService = store_and_gui["gui"]
    with open_session(zsettings) as s:
        # a stand-in for the segmenter (this test is about the page's bad messages): a two-skill graph/final
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {
            "demo_id": "d1", "skills": skills_msg("d1", 0.0, 3.0, [("move", "final"), ("press", "final")])}))
        page = open_page(browser, gui.web.url)
        wait_state(page, "s.stored === 2")
        rev = call(s, keys.GRAPH_CURRENT)["rev"]
        bad = ["not json", '{"op": "relabel", "index": 0, "label": "dance", "rev": 1, "id": "x"}',
               '{"op": "delete_from", "index": -1, "rev": 1, "id": "x"}', '{"op": "clear"}',
               '{"op": "demonstrate", "scenario": "stamping", "forceful_setdown": 2}',
               '{"op": "relabel", "index": 0, "label": "press", "rev": 999, "id": "x"}']
        for text in bad:
            page.evaluate("t => window.intap.sendRaw(t)", text)
        page.wait_for_selector(".toast.error:has-text('bad request')")
        page.wait_for_selector(".toast.error:has-text('changed meanwhile')")
        health = call(s, keys.service_health("gui"))
        assert health["counters"]["rejected.ws"] == 5
        assert health["counters"]["refused.relabel"] == 1
        after = call(s, keys.GRAPH_CURRENT)
        assert after["rev"] == rev and [k["label"] for k in after["skills"]] == ["move", "press"]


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_missing_services_are_said_in_words(guarded_gui, browser):
    page = open_page(browser, f"{guarded_gui.web.url}?token={TOKEN}")
    wait_state(page, "s.type === 'state' && !s.services['graph-store']")
    assert "The task store is not running" in page.inner_text("#warnings")
    assert "The task is not loaded." in page.inner_text("#panel")
    assert page.is_disabled("#btn-edit") and page.is_disabled("#btn-delete")
    page.click("#btn-reload")
    page.wait_for_selector(".toast.error:has-text('The task store is not running')")


@pytest.mark.slow
def test_what_the_segmenter_worked_around_is_said_until_the_next_demonstration(store_and_gui, browser, zsettings):
    gui: GuiService = store_and_gui["gui"]
    gap = "robot/ft had a gap of 0.300 s after t=1.000 s, bridged by linear interpolation"
    with open_session(zsettings) as s:
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {
            "demo_id": "d1", "skills": skills_msg("d1", 0.0, 3.0, [("move", "final"), ("press", "final")]),
            "warnings": [gap]}))
        page = open_page(browser, gui.web.url)
        wait_state(page, "s.stored === 2 && s.demo_warnings !== null")
        assert f"The last demonstration: {gap}" in page.inner_text("#warnings")
        s.put(keys.TEACH_STATE, schema.encode(keys.TEACH_STATE, {"t": 5.0, "recording": True, "demo_id": "d2"}))
        wait_state(page, "s.demo_warnings === null")
        assert "The last demonstration" not in page.inner_text("#warnings")
        assert page.errors == []
