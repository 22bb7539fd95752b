"""The page on any screen (issue 22): at phone (390x844), tablet (820x1180) and desktop (1920x1080) sizes the
page is no wider than the screen and every button of the main menu, and the edit bar, lies fully on it and is
at least 44 px in each direction, in the menu, while recording and in edit mode. Real gui service, real store,
real headless browser. INTAP_GUI_SCREENSHOTS=DIR writes layout-<mode>-<w>x<h>.png there."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from shared import keys, schema
from tests.e2e.test_gui_page import CHROMIUM, SIZES, browser, off_screen, too_wide, wait_state  # noqa: F401
from tests.e2e.test_gui_run import cell  # noqa: F401

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")]


def check(page: Any, what: str, selectors: str) -> list[str]:
    problems = too_wide(page, what) + [f"{what}: {p}" for p in off_screen(page, selectors)]
    shots = os.environ.get("INTAP_GUI_SCREENSHOTS")
    if shots:
        Path(shots).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(shots) / f"layout-{what}.png"))
    return problems


def test_the_page_fits_phone_tablet_and_desktop_screens(cell, browser):  # noqa: F811
    gui, _, s = cell
    problems: list[str] = []
    for w, h in SIZES:
        page = browser.new_page(viewport={"width": w, "height": h}, has_touch=w < 1000)
        page.goto(gui.web.url)
        wait_state(page, "s.stored === 3")
        problems += check(page, f"menu-{w}x{h}", "#menu button")
        s.put(keys.TEACH_STATE, schema.encode(keys.TEACH_STATE, {"t": 1.0, "recording": True, "demo_id": "d-rec"}))
        wait_state(page, "s.recording")
        problems += check(page, f"recording-{w}x{h}", "#menu button, #panel-actions button")
        s.put(keys.TEACH_STATE, schema.encode(keys.TEACH_STATE, {"t": 2.0, "recording": False, "demo_id": "d-rec"}))
        wait_state(page, "!s.recording")
        page.click("#btn-edit")
        page.click(".node[data-index='1']")
        problems += check(page, f"edit-{w}x{h}", "#menu button, #editbar button")
        page.close()
    assert not problems, "\n".join(problems)


def test_teach_mode_is_one_tap_from_the_menu_with_a_task_there(cell, browser):  # noqa: F811
    """With a task stored, PLAY runs it; TEACH goes to teach mode (it was reachable only by the pedal or at
    the end of a run), where RECORD starts a demonstration that is added at the end, and MENU goes back."""
    gui, _, s = cell
    page = browser.new_page(viewport={"width": 390, "height": 844}, has_touch=True)
    page.goto(gui.web.url)
    wait_state(page, "s.stored === 3")
    assert page.inner_text("#mode-badge") == "MENU"
    page.click("#btn-teach")
    assert page.inner_text("#mode-badge") == "TEACHING"
    assert "Teach more: the new skills are added at the end." in page.inner_text("#panel")
    assert page.is_visible("#start-rec") and page.is_disabled("#btn-teach")
    page.click("#panel-actions >> text=MENU")
    assert page.inner_text("#mode-badge") == "MENU" and page.is_enabled("#btn-teach")
    page.close()


def test_a_relabel_that_changes_what_the_robot_does_is_confirmed_first(cell, browser):  # noqa: F811
    """Press -> Slide changes only the meaning (both push as taught): applied at once. Slide -> Move changes
    the motion (no more push): the page says what the robot will do instead and applies it only on CHANGE."""
    from shared.service import call

    gui, _, s = cell
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(gui.web.url)
    wait_state(page, "s.stored === 3")
    page.click("#btn-edit")
    page.click(".node[data-index='1']")
    page.click("#ed-relabel")
    page.click(".skill-choice[data-skill='slide']")
    wait_state(page, "s.nodes[1].label === 'slide'")
    assert page.is_hidden("#overlay"), "a change of meaning only: no question"
    page.click("#ed-relabel")
    page.click(".skill-choice[data-skill='move']")
    text = page.inner_text("#dialog")
    assert "This changes what the robot does" in text and "pushes as taught" in text, text
    page.click("#dialog-actions >> text=CANCEL")
    assert [x["label"] for x in call(s, keys.GRAPH_CURRENT)["skills"]][1] == "slide", "cancelled: unchanged"
    page.click("#ed-relabel")
    page.click(".skill-choice[data-skill='move']")
    page.click("#confirm-ok")
    wait_state(page, "s.nodes[1].label === 'move'")
    assert [x["label"] for x in call(s, keys.GRAPH_CURRENT)["skills"]] == ["move", "move", "move"]
    page.close()
