"""The page's parameter panel (issue 21): in edit mode a selected skill's PARAMETERS shows what shapes its
execution; SAVE sets the changed ones in the store (graph/edit/set, undoable), and a value the store refuses is
said with the reason. Real gui service, real store, real headless browser. INTAP_GUI_SCREENSHOTS=DIR writes
gui-parameters-<W>x<H>.png there."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from shared import keys
from shared.service import call
from tests.conftest import wait_for
from tests.e2e.test_gui_page import CHROMIUM, browser, off_screen, too_wide, wait_state  # noqa: F401
from tests.e2e.test_gui_run import cell  # noqa: F401

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")]


def stored_params(s) -> list[dict]:
    return [x.get("params", {}) for x in call(s, keys.GRAPH_CURRENT)["skills"]]


@pytest.mark.parametrize("size", [(1280, 800), (390, 844)])
def test_a_skills_parameters_are_set_on_the_page_and_a_refusal_says_why(cell, browser, size):  # noqa: F811
    gui, _, s = cell
    w, h = size
    page = browser.new_page(viewport={"width": w, "height": h}, has_touch=w < 1000)
    page.goto(gui.web.url)
    wait_state(page, "s.stored === 3")
    page.click("#btn-edit")
    page.click(".node[data-index='1']")  # the Press
    page.click("#ed-params")
    text = page.inner_text("#dialog")
    assert "Parameters of skill 2" in text and "force" in text and "direction" in text and "0.5..40 N" in text
    assert not too_wide(page, "parameters") and not off_screen(page, "#dialog-actions button")
    page.fill("#param-force", "15")
    page.fill("#param-direction", "0, 0, -1")
    shots = os.environ.get("INTAP_GUI_SCREENSHOTS")
    if shots:
        page.screenshot(path=str(Path(shots) / f"gui-parameters-{w}x{h}.png"))
    page.click("#params-save")
    wait_for(lambda: stored_params(s)[1] == {"direction": [0.0, 0.0, -1.0], "force": 15.0}, 10,
             lambda: f"the saved parameters in the store (it holds {stored_params(s)})")
    wait_state(page, "s.nodes[1].params.force === 15")
    # out of range: the store refuses, the page says why, nothing changes
    page.click("#ed-params")
    assert page.input_value("#param-force") == "15", "the panel shows what is set"
    page.fill("#param-force", "100")
    page.click("#params-save")
    page.wait_for_selector(".toast:has-text('outside 0.5..40 N')")
    assert stored_params(s)[1]["force"] == 15.0
    # emptied: the parameter is taken away, the skill runs as taught again; UNDO brings it back
    page.click("#ed-params")
    page.fill("#param-force", "")
    page.click("#params-save")
    wait_for(lambda: "force" not in stored_params(s)[1], 10)
    page.click("#ed-undo")
    wait_for(lambda: stored_params(s)[1].get("force") == 15.0, 10)
    page.close()
