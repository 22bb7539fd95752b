"""The page and the run (issue 16): each page is an operator, STOP never starts anything, what the run does
differently from the teaching and why it stopped are said on the page.

Real Zenoh router, real graph store, real gui service, a real headless browser (or a real websocket client);
in place of the executor a small stand-in service that records the `executor/run` and `executor/stop` queries
it gets (this is about what the page sends, not about the robot) and whose states the test publishes. Set
INTAP_GUI_SCREENSHOTS=DIR to write gui-run-error.png and gui-run-again.png there.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.graph_store.service import GraphStoreService, StoreSettings
from services.gui.service import GuiService
from services.gui.web import SILENT_PAGE_S, WebSettings
from shared import keys, schema
from shared.service import Service, call
from shared.session import open_session
from tests.conftest import serving, wait_for
from tests.e2e.test_gui_page import CHROMIUM, browser, open_page, operators, shot, skills_msg, wait_state  # noqa: F401

#: an executor's error as it says it: what was seen, and what to do
ERROR = ("the robot stopped answering: no robot/ft for 0.62 s (the last sample is 0.62 s old on the robot's "
         "clock); check the robot's connection and power, then start again")
CLAMPED = "skill 2 (Press): the demonstrated 200 N is held to the 48 N contact limit"
SLOWED = "skill 3 (Move): 2.1 m/s is held to the 1.7 m/s speed limit"


class StandInExecutor(Service):
    """Answers executor/run and executor/stop like the executor does, records them, moves nothing."""

    name = "executor"

    def __init__(self, settings: Any) -> None:
        super().__init__(settings)
        self.runs: list[dict[str, Any]] = []
        self.operator_alive: list[bool] = []  # per run: was its operator's token there when it came
        self.stops = 0

    def setup(self) -> None:
        self.queryable(keys.EXECUTOR_RUN, self._on_run)
        self.queryable(keys.EXECUTOR_STOP, self._on_stop)

    def _on_run(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        self.runs.append(dict(args))
        token = keys.operator_token(str(args.get("operator", "-")))
        self.operator_alive.append(any(r.ok is not None
                                       for r in self.session.liveliness().get(token, timeout=2.0)))
        return {"ok": True, "from_index": args.get("from_index", 0)}

    def _on_stop(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        self.stops += 1
        return {"ok": True, "was": "running"}


@pytest.fixture
def cell(zsettings, tmp_path) -> Iterator[tuple[GuiService, StandInExecutor, Any]]:
    """The store with a three-skill task, the stand-in executor and the gui; and a session of the test's."""
    executor = StandInExecutor(zsettings)
    gui = GuiService(zsettings, WebSettings(port=0))
    store = GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db"))
    with serving(store, executor, gui), open_session(zsettings) as s:
        s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {"demo_id": "d1", "skills": skills_msg(
            "d1", 0.0, 6.0, [("move", "final"), ("press", "final"), ("move", "final")])}))
        wait_for(lambda: gui.state.stored and gui.state.services["executor"], 10)
        yield gui, executor, s


def put_status(s: Any, state: str, skill_index: int = -1, **extra: Any) -> None:
    s.put(keys.EXECUTOR_STATUS, schema.encode(keys.EXECUTOR_STATUS,
                                              {"t": 1.0, "state": state, "skill_index": skill_index, **extra}))


def test_each_open_page_is_an_operator_and_play_binds_the_run_to_the_page_that_pressed_it(cell):
    from websockets.sync.client import connect

    gui, executor, s = cell
    events: queue.Queue[tuple[str, zenoh.SampleKind]] = queue.Queue()
    sub = s.liveliness().declare_subscriber(f"{keys.OPERATOR}/*", lambda smp: events.put(
        (str(smp.key_expr).rsplit("/", 1)[-1], smp.kind)))
    url, origin = gui.web.url.replace("http://", "ws://") + "ws", gui.web.url.rstrip("/")
    assert operators(s) == set(), "no page, no operator"

    def state(page: Any) -> dict[str, Any]:
        while True:
            msg = json.loads(page.recv(timeout=5))
            if msg["type"] == "state":
                return msg

    with connect(url, origin=origin) as first:
        assert state(first)["stored"] == 3
        (one, kind), = [events.get(timeout=5)]
        assert kind == zenoh.SampleKind.PUT and wait_for(lambda: operators(s) == {one}, 5)
        first.send(json.dumps({"op": "play", "rev": gui.state.rev, "from_index": 1, "req": 1}))
        while (reply := json.loads(first.recv(timeout=10)))["type"] == "state":
            pass
        assert reply == {"type": "reply", "req": 1, "op": "play", "from_index": 1}, reply
        assert executor.runs == [{"from_index": 1, "operator": one}], "the run names the page's operator"
        assert executor.operator_alive == [True], "whose token was there when the run was asked for"

        with connect(url, origin=origin) as second:
            (two, kind), = [events.get(timeout=5)]
            assert kind == zenoh.SampleKind.PUT and two != one and wait_for(lambda: operators(s) == {one, two}, 5)
            first.close()  # the tablet that pressed PLAY is closed: its operator goes, the other page's stays
            assert events.get(timeout=5) == (one, zenoh.SampleKind.DELETE)
            wait_for(lambda: operators(s) == {two}, 5)
            second.close()
            assert events.get(timeout=5) == (two, zenoh.SampleKind.DELETE)
            wait_for(lambda: operators(s) == set(), 5)
    assert call(s, keys.service_health("gui"))["operators"] == 0
    sub.undeclare()


@pytest.mark.slow
def test_a_page_gone_silent_loses_its_operator_when_it_misses_the_pings(cell):
    """A tablet that drops off the network closes no socket: it is a websocket that stops answering. Here a
    raw socket does the handshake, then reads nothing and answers no ping."""
    gui, _, s = cell
    host, port = "127.0.0.1", gui.web.port
    with socket.create_connection((host, port), timeout=5) as raw:
        raw.sendall((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nOrigin: http://{host}:{port}\r\n"
                     "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
                     f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}\r\n\r\n").encode())
        assert raw.recv(12) == b"HTTP/1.1 101", "admitted as a page"
        wait_for(lambda: len(operators(s)) == 1, 5)
        # the pings' bound, and a margin for a loaded machine
        wait_for(lambda: not operators(s), SILENT_PAGE_S + 5, "the silent page to be an operator no more")


@pytest.mark.slow
def test_a_page_that_answers_its_pings_stays_the_operator_while_the_page_server_is_starved(cell):
    """A loaded machine deschedules the page server for seconds (the cause of the page test's held runs under
    two CPU burners): the page answered every ping at once, its pongs wait in the socket, and a watchdog that
    counts the server's own stall as the page's silence drops the page, ending its operator token and holding
    the robot. Here the server's event loop is blocked twice, each time longer than the whole silence limit,
    while a live client answers every ping; the page must stay connected and its token alive throughout."""
    import threading
    import time

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    gui, _, s = cell
    gone: list[str] = []
    sub = s.liveliness().declare_subscriber(f"{keys.OPERATOR}/*", lambda smp: gone.append(str(smp.key_expr))
                                            if smp.kind == zenoh.SampleKind.DELETE else None)
    url, origin = gui.web.url.replace("http://", "ws://") + "ws", gui.web.url.rstrip("/")
    with connect(url, origin=origin) as page:
        closed: list[str] = []

        def read() -> None:  # the client answers pings while it reads
            try:
                while True:
                    page.recv()
            except ConnectionClosed as e:
                closed.append(repr(e))

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        wait_for(lambda: len(operators(s)) == 1, 5)
        for _ in range(2):
            time.sleep(1.5)  # a ping goes out and is answered at once
            gui.web._loop.call_soon_threadsafe(time.sleep, SILENT_PAGE_S + 1.0)
            time.sleep(SILENT_PAGE_S + 1.0 + 2.0)
        assert not closed, f"the page server dropped a page that answered every ping: {closed}"
        assert not gone and len(operators(s)) == 1, "the page's operator token went while it was connected"
    wait_for(lambda: not operators(s), 5, "the closed page's operator to go")
    sub.undeclare()


def main_button(page: Any) -> tuple[float, float]:
    box = page.locator("#btn-play").bounding_box()
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def settled(page: Any, gui: GuiService, marker: int) -> None:
    """Wait until the gui's worker has handled everything the page sent before now: a bad message goes after
    it through the same socket and the same queue, and it is counted once handled."""
    page.evaluate("t => window.intap.sendRaw(t)", "not a command")
    wait_for(lambda: gui.counters["rejected.ws"] == marker, 10)


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")
def test_a_tap_on_stop_never_starts_the_task_when_the_run_ends_under_the_finger(cell, browser):  # noqa: F811
    gui, executor, s = cell
    page = open_page(browser, gui.web.url)
    wait_state(page, "s.stored === 3 && s.services.executor")
    marker = 0
    for end in ({"state": "error", "skill_index": 1, "message": ERROR}, {"state": "done", "skill_index": 2}):
        put_status(s, "running", 1, label="press")
        page.wait_for_selector("#btn-play:has-text('STOP')")
        x, y = main_button(page)
        # the finger comes down on STOP; the run ends before it is lifted (the robot stopped answering, or the
        # last skill ended): the tap must not start the task again
        page.mouse.move(x, y)
        page.mouse.down()
        put_status(s, **end)
        wait_state(page, f"s.executor.state === '{end['state']}'")
        page.mouse.up()
        # and a second tap, aimed at the STOP that was there a moment ago, lands on the changed button
        page.mouse.click(x, y)
        guarded = page.evaluate("() => window.intap.mainButton?.guarded ?? null")  # still ignoring taps?
        marker += 1
        settled(page, gui, marker)
        assert executor.runs == [], f"a tap on STOP started the task after '{end['state']}' (guarded: {guarded})"
        assert guarded, "the taps came later than this test means: after the button's guard"
        assert "commands.play" not in gui.counters
    assert page.inner_text("#mode-badge") == "FINISHED"

    # PLAY once it shows PLAY (after the short guard) does run; after an error only once it is confirmed
    put_status(s, "error", 0, message=ERROR)
    wait_state(page, "s.executor.state === 'error'")
    assert page.inner_text("#mode-badge") == "ERROR"
    page.click("#btn-play[data-action='play']")  # waits until the button takes taps again
    assert ERROR[1:] in page.inner_text("#dialog") and "start from skill 1" in page.inner_text("#dialog")
    shot(page, "run-again")
    page.click("#dialog-actions >> text=CANCEL")
    marker += 1
    settled(page, gui, marker)
    assert executor.runs == []
    page.click("#btn-play[data-action='play']")
    page.click("#confirm-run")
    wait_for(lambda: len(executor.runs) == 1, 10)
    assert executor.runs[0]["from_index"] == 0 and executor.operator_alive == [True]
    # answered: the run is starting (its first status is still to come), so the button is STOP at once
    page.wait_for_selector("#btn-play[data-action='stop']:not([disabled])")
    assert page.inner_text("#mode-badge") == "STARTING"
    page.click("#btn-play")
    assert wait_for(lambda: executor.stops == 1, 10) and len(executor.runs) == 1
    assert page.errors == []


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")
def test_what_the_run_does_differently_and_why_it_stopped_are_on_the_page(cell, browser):  # noqa: F811
    gui, executor, s = cell
    page = open_page(browser, gui.web.url)
    wait_state(page, "s.stored === 3 && s.services.executor")
    assert page.locator("#warnings .run-warnings").count() == 0
    put_status(s, "learning", 1, label="press", warnings=[CLAMPED])
    put_status(s, "running", 1, label="press")
    put_status(s, "running", 2, label="move", warnings=[SLOWED])
    wait_state(page, "s.executor.skill_index === 2 && s.run_warnings.length === 2")
    note = page.locator("#warnings .run-warnings")
    assert note.is_visible()
    text = note.inner_text()
    assert "differently from what was taught" in text, text
    assert CLAMPED[1:] in text and SLOWED[1:] in text, "each warning, in full, during the run"
    assert page.inner_text("#mode-badge") == "RUNNING"

    # the run fails: the badge says so (not RUNNING), the panel says what was seen and what to do, in full;
    # the warnings stay after the run
    put_status(s, "error", 2, label="move", message=ERROR)
    wait_state(page, "s.executor.state === 'error'")
    assert page.inner_text("#mode-badge") == "ERROR"
    assert page.locator(".node[data-status='executing']").count() == 0
    assert "The robot stopped during skill 3" in page.inner_text("#panel")
    message = page.locator("#panel.error #run-message")
    assert message.is_visible() and message.inner_text() == ERROR[0].upper() + ERROR[1:]
    assert "The last run differed from what was taught" in note.inner_text()
    assert CLAMPED[1:] in note.inner_text()
    font = page.eval_on_selector("#run-message", "e => parseFloat(getComputedStyle(e).fontSize)")
    assert font >= 20, "readable at arm's length"
    shot(page, "run-error")
    # in the menu, and on a page opened after the run failed, the error stays in view
    page.click("#panel-actions >> text=MENU")
    assert f"The last run stopped: {ERROR[0].upper() + ERROR[1:]}" in page.inner_text("#warnings")
    late = open_page(browser, gui.web.url)
    wait_state(late, "s.executor.state === 'error'")
    assert late.inner_text("#mode-badge") == "MENU"
    assert f"The last run stopped: {ERROR[0].upper() + ERROR[1:]}" in late.inner_text("#warnings")
    late.close()

    # the next run starts without the last one's warnings
    put_status(s, "learning", 0, label="move")
    wait_state(page, "s.executor.state === 'learning' && s.run_warnings.length === 0")
    assert page.locator("#warnings .run-warnings").count() == 0
    assert page.inner_text("#mode-badge") == "STARTING"
    assert page.errors == []


def ws_replies(page: Any, wanted: int, timeout: float = 60.0) -> list[dict[str, Any]]:
    """The replies and errors (not the states) a page gets until `wanted` of them came."""
    import time

    out: list[dict[str, Any]] = []
    end = time.monotonic() + timeout
    while len(out) < wanted:
        msg = json.loads(page.recv(timeout=max(0.1, end - time.monotonic())))
        if msg["type"] != "state":
            out.append(msg)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("message", [
    lambda i: {"op": "nonsense", "req": i},  # refused by the check
    lambda i: {"op": "stop", "req": i},  # a valid command (nothing runs: the stand-in answers "was running")
])
def test_a_flood_of_messages_keeps_the_page_connected_and_every_answer_names_its_request(cell, message):
    """5 000 messages as fast as a page can send them: the worker's queue (1 000) fills, the connection stays
    open (it was closed with 1011 when the queue was full of refusals), and each message gets one answer that
    carries its `req`: a reply, a refusal, or "busy" (was without `req`, so the page could not tell which of its
    requests was not taken)."""
    from websockets.sync.client import connect

    gui, _, s = cell
    url, origin = gui.web.url.replace("http://", "ws://") + "ws", gui.web.url.rstrip("/")
    n = 5000
    with connect(url, origin=origin, max_queue=None) as page:
        for i in range(n):
            page.send(json.dumps(message(i)))
        answers = ws_replies(page, n, timeout=120)
        assert sorted(a.get("req") for a in answers) == list(range(n)), "an answer without its req"
        busy = [a for a in answers if a.get("busy")]
        assert all(a["type"] == "error" and "not taken" in a["message"] for a in busy)
        page.send(json.dumps({"op": "stop", "req": n}))
        (last,) = ws_replies(page, 1)
        assert (last["type"], last["req"], last["op"]) == ("reply", n, "stop"), last
        health = call(s, keys.service_health("gui"))
        assert health["pages"] == 1 and health["busy_refusals"] == len(busy)
    print(f"\n{n} messages: {len(busy)} answered busy, {n - len(busy)} handled; the page stayed connected")


def test_a_request_with_two_host_headers_is_refused_not_an_internal_error(cell):
    gui, _, _ = cell
    for header in ("Host", "Origin"):
        with socket.create_connection(("127.0.0.1", gui.web.port), timeout=5) as raw:
            extra = f"{header}: evil.example\r\n"
            raw.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{gui.web.port}\r\nOrigin: http://127.0.0.1\r\n"
                         f"{extra}\r\n").encode())
            head = raw.recv(4096).decode()
        assert head.startswith("HTTP/1.1 400"), head
        assert f"more than one {header} header" in head, head


@pytest.mark.slow
def test_the_page_reloads_the_graph_a_router_outage_hid_from_it(tmp_path):
    """Two routers (docs/topology.md): the store on A, the page's service on B. B is restarted; meanwhile the
    graph changes on A, and that graph/current publication reaches nobody on B. When the store is seen again,
    the page's service loads the graph anew (it kept the old one before: found with the three-router mesh)."""
    from shared.session import SessionSettings, router_settings
    from tests.conftest import free_port

    a, b = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    hub_a = open_session(router_settings([a]))
    hub_b = open_session(router_settings([b], connect=[a]))
    on_a = SessionSettings(mode="client", connect=[a], namespace="intap/test-outage")
    on_b = SessionSettings(mode="client", connect=[b], namespace="intap/test-outage")
    store = GraphStoreService(on_a, StoreSettings(db=tmp_path / "graph.db"))
    gui = GuiService(on_b, WebSettings(port=0))
    try:
        with serving(store, gui), open_session(on_a) as s:
            s.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {"demo_id": "d1", "skills": skills_msg(
                "d1", 0.0, 6.0, [("move", "final"), ("press", "final"), ("move", "final")])}))
            wait_for(lambda: gui.state.stored and len(gui.state.stored) == 3, 15)
            rev = gui.state.rev
            hub_b.close()
            wait_for(lambda: not gui.state.services["graph-store"], 15, "the page to see the store go")
            call(s, keys.edit("remove"), {"index": 2})  # published while B is down: lost for the page
            hub_b = open_session(router_settings([b], connect=[a]))
            wait_for(lambda: gui.state.rev is not None and gui.state.rev > rev, 30,
                     lambda: f"the page to show a rev after {rev} (it shows {gui.state.rev})")
            assert len(gui.state.stored) == 2
    finally:
        hub_b.close()
        hub_a.close()
